//! Times as people read them: RFC 3339 in UTC, to the second
//! (`2026-12-24T20:04:58Z`), for events, pages and `status`. Stored times
//! are Unix milliseconds; this is the one place that formats them.

use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

use crate::model::ids::Millis;

/// `ms` (Unix milliseconds) as RFC 3339 in UTC, to the second; the
/// milliseconds themselves if they are past the year 9999.
pub fn iso(ms: Millis) -> String {
    i64::try_from(ms / 1000)
        .ok()
        .and_then(|s| OffsetDateTime::from_unix_timestamp(s).ok())
        .and_then(|t| t.format(&Rfc3339).ok())
        .unwrap_or_else(|| format!("{ms} ms after 1970"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_read_as_rfc_3339_in_utc() {
        assert_eq!(iso(0), "1970-01-01T00:00:00Z");
        // 2026-12-16 07:58:12 UTC is 1_797_407_892 s after the epoch.
        assert_eq!(iso(1_797_407_892_000), "2026-12-16T07:58:12Z");
        assert_eq!(iso(1_798_104_234_099), "2026-12-24T09:23:54Z");
        assert_eq!(iso(951_782_400_000), "2000-02-29T00:00:00Z", "a leap day");
        assert_eq!(iso(u64::MAX), format!("{} ms after 1970", u64::MAX));
    }
}
