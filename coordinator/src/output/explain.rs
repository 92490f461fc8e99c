//! Errors for people: an error's chain of causes on one line, each said
//! once, and a hint for the mistakes a new user makes most (nothing
//! listening at the URL, a private CA not given). A coordinator's own
//! message comes as it wrote it (`rpc::client::ClientError::Rpc`).

use std::error::Error;

/// What went wrong, as the client that made the call tells it
/// (`rpc::client::fault`, which knows the transport's errors).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// Nothing listened at the address.
    Refused,
    /// The server's certificate was not trusted, or TLS failed otherwise.
    Tls,
    /// Anything else: no hint.
    Other,
}

/// What to try, for the mistakes we know.
fn hint(fault: Fault) -> Option<&'static str> {
    match fault {
        Fault::Refused => {
            Some("nothing is listening there: start `coordinator serve`, or check --coordinator (or COORDINATOR_URL)")
        }
        Fault::Tls => Some(
            "the coordinator's certificate was not trusted: pass --tls-ca FILE with the CA that signed it \
             (or use an http:// URL for a coordinator without TLS)",
        ),
        Fault::Other => None,
    }
}

/// `err` and its causes, `: `-separated, skipping a cause whose text the
/// one before already says (transport errors repeat their source), then a
/// hint for `fault` on a line of its own.
pub fn describe(err: &(dyn Error + 'static), fault: Fault) -> String {
    let mut chain = vec![err];
    let mut cur = err;
    while let Some(next) = cur.source() {
        chain.push(next);
        cur = next;
    }
    let mut out = String::new();
    let mut last = String::new();
    for e in &chain {
        let t = e.to_string();
        if t.is_empty() || last.contains(&t) {
            continue;
        }
        if !out.is_empty() {
            out += ": ";
        }
        out += &t;
        last = t;
    }
    if let Some(h) = hint(fault) {
        out += "\nhint: ";
        out += h;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("{0}")]
    struct Link(String, #[source] Option<Box<dyn Error + Send + Sync>>);

    #[test]
    fn each_cause_is_said_once_and_a_refused_connection_gets_a_hint() {
        let io = std::io::Error::new(std::io::ErrorKind::ConnectionRefused, "Connection refused (os error 111)");
        let e = Link(
            "connecting to http://127.0.0.1:1".into(),
            Some(Box::new(Link(
                "tcp connect error".into(),
                Some(Box::new(Link("tcp connect error".into(), Some(Box::new(io))))),
            ))),
        );
        assert_eq!(
            describe(&e, Fault::Refused),
            "connecting to http://127.0.0.1:1: tcp connect error: Connection refused (os error 111)\n\
             hint: nothing is listening there: start `coordinator serve`, or check --coordinator (or COORDINATOR_URL)"
        );
    }

    #[test]
    fn a_message_over_several_lines_stays_so_and_needs_no_hint() {
        let msg = "sweep file: w_j[1]\n  |\n6 | w_j = [0.0, -0.015]\n  |        ^ must be >= 0";
        let e = anyhow::Error::new(Link(msg.into(), None)).context("submitting sweep.toml");
        assert_eq!(describe(e.as_ref(), Fault::Other), format!("submitting sweep.toml: {msg}"));
    }
}
