//! Typed identifiers, so a job id can never be passed where a sweep id is
//! expected. All are plain strings on the wire and in the store.

use std::fmt;

use serde::{Deserialize, Serialize};

macro_rules! string_id {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
        #[serde(transparent)]
        pub struct $name(pub String);

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                // `pad`, so that table columns (`{:<20}`) apply.
                f.pad(&self.0)
            }
        }

        impl From<&str> for $name {
            fn from(s: &str) -> Self {
                Self(s.to_owned())
            }
        }
    };
}

string_id!(
    /// A sweep: a hash of its canonical content, so resubmitting the same
    /// sweep finds the same id.
    SweepId
);
string_id!(
    /// A job: `<sweep>-<index>`, index in grid order.
    JobId
);
string_id!(
    /// A registered worker.
    WorkerId
);

/// The number of a job's lease: 1 for the first, and up by one for every
/// new lease. Reports carry it, so a superseded attempt is recognised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Attempt(pub u32);

impl fmt::Display for Attempt {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(&self.0, f)
    }
}

/// Longest id a client may name (sweep ids are 12 hex digits, job ids
/// that and `-` and 4 or more digits).
pub const MAX_ID: usize = 64;

/// Whether a client's `id` may be an id at all: short, and of letters,
/// digits and `-` only. Checked before any lookup.
pub fn plausible_id(id: &str) -> bool {
    !id.is_empty() && id.len() <= MAX_ID && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
}

impl JobId {
    /// The id of job `index` of `sweep`.
    pub fn of(sweep: &SweepId, index: usize) -> Self {
        Self(format!("{sweep}-{index:04}"))
    }
}
