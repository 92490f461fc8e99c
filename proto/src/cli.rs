//! Set-up both binaries share, so that they read their environment alike.

/// Sends `tracing` output to stderr (coloured on a terminal), filtered by
/// `RUST_LOG` when it is set and not blank, else by `default`. A failed
/// write is dropped: a server whose log reader went away (a closed pipe)
/// keeps serving.
pub fn init_logging(default: &str) {
    let filter = match std::env::var("RUST_LOG") {
        Ok(s) if !s.trim().is_empty() => tracing_subscriber::EnvFilter::new(s),
        _ => tracing_subscriber::EnvFilter::new(default),
    };
    tracing_subscriber::fmt()
        .with_writer(|| LossyStderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(filter)
        .init();
}

/// stderr that reports every write as done. tracing-subscriber reports a
/// failed write with `eprintln!`, which panics when stderr itself failed.
struct LossyStderr;

impl std::io::Write for LossyStderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let _ = std::io::stderr().write_all(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        let _ = std::io::stderr().flush();
        Ok(())
    }
}

/// A duration as the command lines write it: `1500ms`, `15s`, `2m`, or a
/// bare number of seconds.
pub fn parse_duration(s: &str) -> Result<std::time::Duration, String> {
    let (num, unit) = s.find(|c: char| !c.is_ascii_digit()).map_or((s, "s"), |i| s.split_at(i));
    let n: u64 = num.parse().map_err(|_| format!("`{s}` is not a duration like 15s or 500ms"))?;
    let secs = |k: u64| n.checked_mul(k).map(std::time::Duration::from_secs).ok_or(format!("`{s}` is too long"));
    match unit {
        "ms" => Ok(std::time::Duration::from_millis(n)),
        "s" => secs(1),
        "m" => secs(60),
        _ => Err(format!("`{s}`: unit must be ms, s or m")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn durations_by_hand() {
        assert_eq!(parse_duration("1500ms"), Ok(Duration::from_millis(1500)));
        assert_eq!(parse_duration("15s"), Ok(Duration::from_secs(15)));
        assert_eq!(parse_duration("2m"), Ok(Duration::from_secs(120)));
        assert_eq!(parse_duration("7"), Ok(Duration::from_secs(7)));
        assert!(parse_duration("2h").unwrap_err().contains("unit"));
        assert!(parse_duration("x").unwrap_err().contains("not a duration"));
        assert!(parse_duration("99999999999999999999m").is_err());
        assert!(parse_duration("18446744073709551615m").unwrap_err().contains("too long"));
    }
}
