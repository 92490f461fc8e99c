//! Set-up both binaries share, so that they read their environment alike.

/// Sends `tracing` output to stderr (coloured on a terminal), filtered by
/// `RUST_LOG` when it is set and not blank, else by `default`.
pub fn init_logging(default: &str) {
    let filter = match std::env::var("RUST_LOG") {
        Ok(s) if !s.trim().is_empty() => tracing_subscriber::EnvFilter::new(s),
        _ => tracing_subscriber::EnvFilter::new(default),
    };
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(filter)
        .init();
}
