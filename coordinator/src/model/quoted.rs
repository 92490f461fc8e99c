//! Input quoted back in messages, bounded. A refusal names what was
//! wrong, but a message that quotes a 24 kB line or a 30 kB key whole is
//! worse than none: it does not fit the gRPC header that carries it
//! (clients then see "h2 protocol error" instead), and nobody reads it.
//! [`toml_error`] renders a parse error as the `toml` crate does, with
//! its line cut to a window around the column; [`bounded`] is the cap
//! every message meets before it leaves the process.

/// Most bytes of a message sent to a client (our choice): a few lines of
/// text, and under a sixth of the 16 KiB header list that HTTP/2 peers
/// accept by default even when percent-encoding triples every byte.
pub const MAX_MESSAGE_BYTES: usize = 2048;
/// Characters of the line shown before and after the column of an error.
const BEFORE: usize = 40;
const AFTER: usize = 20;
/// Longest `quoted` piece of a message kept whole, in characters.
const MAX_QUOTE_CHARS: usize = 64;

/// `msg` cut to [`MAX_MESSAGE_BYTES`] at a character boundary, saying how
/// much was left out.
pub fn bounded(msg: String) -> String {
    if msg.len() <= MAX_MESSAGE_BYTES {
        return msg;
    }
    let mut end = MAX_MESSAGE_BYTES - 40;
    while !msg.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}… ({} more bytes)", &msg[..end], msg.len() - end)
}

/// `s` whole if it is short, else its first characters and its length.
pub fn brief(s: &str) -> String {
    let n = s.chars().count();
    if n <= MAX_QUOTE_CHARS {
        return s.to_owned();
    }
    let head: String = s.chars().take(MAX_QUOTE_CHARS - 16).collect();
    format!("{head}… ({n} characters)")
}

/// Every `backquoted` piece of `msg` longer than [`MAX_QUOTE_CHARS`]
/// shortened, saying its length: `toml` quotes unknown keys whole.
fn shorten_quotes(msg: &str) -> String {
    let mut out = String::with_capacity(msg.len().min(MAX_MESSAGE_BYTES));
    for (i, piece) in msg.split('`').enumerate() {
        if i > 0 {
            out.push('`');
        }
        if i % 2 == 1 && piece.chars().count() > MAX_QUOTE_CHARS {
            out.push_str(&brief(piece));
        } else {
            out.push_str(piece);
        }
    }
    out
}

/// A TOML parse error of `text`, as `toml` renders it (the line, its
/// number, a caret under the column, the message), with the line cut to
/// a window around the column and long quotes shortened.
pub fn toml_error(e: &toml::de::Error, text: &str) -> String {
    let msg = shorten_quotes(e.message().trim_end());
    let Some(span) = e.span() else { return bounded(format!("TOML parse error: {msg}")) };
    let mut at = span.start.min(text.len());
    while !text.is_char_boundary(at) {
        at -= 1;
    }
    let line_start = text[..at].rfind('\n').map_or(0, |i| i + 1);
    let line_end = text[at..].find(['\n', '\r']).map_or(text.len(), |i| at + i);
    let (line_no, column) = (text[..at].matches('\n').count() + 1, text[line_start..at].chars().count() + 1);
    let (before, after) = (&text[line_start..at], &text[at..line_end]);
    let cut_before = before.chars().count() > BEFORE;
    let shown_before: String = before.chars().skip(before.chars().count().saturating_sub(BEFORE)).collect();
    let shown_after: String = after.chars().take(AFTER).collect();
    let cut_after = after.chars().count() > AFTER;
    let shown =
        format!("{}{shown_before}{shown_after}{}", if cut_before { "…" } else { "" }, if cut_after { "…" } else { "" });
    // Tabs and other controls would shift the caret or the terminal.
    let shown: String = shown.chars().map(|c| if c.is_control() { ' ' } else { c }).collect();
    let caret = " ".repeat(shown_before.chars().count() + usize::from(cut_before));
    let gutter = " ".repeat(line_no.to_string().len());
    bounded(format!(
        "TOML parse error at line {line_no}, column {column}\n{gutter} |\n{line_no} | {shown}\n{gutter} | {caret}^\n{msg}"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn error_of(text: &str) -> String {
        toml_error(&toml::from_str::<toml::Table>(text).unwrap_err(), text)
    }

    #[test]
    fn a_short_line_is_shown_as_toml_shows_it() {
        let text = "a = 1\nb = [1, 2, x]\n";
        let e = error_of(text);
        assert!(
            e.starts_with("TOML parse error at line 2, column 12\n  |\n2 | b = [1, 2, x]\n  |            ^\n"),
            "{e}"
        );
    }

    #[test]
    fn a_long_line_is_cut_to_a_window_around_the_column() {
        let list = vec!["0.001"; 4000].join(",");
        let text = format!("name = \"x\"\nw_j = [{list}, 0.0x1]\n");
        let e = error_of(&text);
        assert!(e.len() < 400, "{} bytes: {e}", e.len());
        let col = text.lines().nth(1).unwrap().find("0.0x1").unwrap();
        assert!(e.starts_with("TOML parse error at line 2, column "), "{e}");
        let shown = e.lines().nth(2).unwrap();
        let caret = e.lines().nth(3).unwrap();
        assert!(shown.starts_with("2 | …") && shown.ends_with("0.0x1]"), "{e}");
        // The caret sits under the character the error names.
        let under = shown.chars().nth(caret.chars().count() - 1).unwrap();
        assert!("0.0x1 ,".contains(under), "{under:?} in {e}");
        assert!(col > 20_000);
    }

    #[test]
    fn long_keys_in_the_message_are_shortened() {
        let msg = format!("unknown field `{}`, expected one of `name`, `w_j`", "k".repeat(30_000));
        let short = shorten_quotes(&msg);
        assert!(short.len() < 150, "{short}");
        assert!(short.contains("… (30000 characters)`, expected one of `name`, `w_j`"), "{short}");
    }

    #[test]
    fn deep_nesting_is_an_error_of_a_few_lines() {
        let e = error_of(&format!("w_j = {}\n", "[".repeat(200_000)));
        assert!(e.len() < 400 && e.contains("line 1"), "{e}");
    }

    #[test]
    fn any_message_is_capped_at_a_character_boundary() {
        assert_eq!(bounded("short".into()), "short");
        let long = "é".repeat(5000);
        let b = bounded(long.clone());
        assert!(b.len() <= MAX_MESSAGE_BYTES && b.ends_with("more bytes)"), "{}", b.len());
        assert!(long.starts_with(b.split('…').next().unwrap()));
    }
}
