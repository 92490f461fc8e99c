//! Who reaches the HTTP routes, against a real `serve`: host names other
//! than loopback's, IP literals and `--allowed-host` are refused (DNS
//! rebinding), pages and API alike, while `/healthz` and gRPC are not
//! checked; every login is its own session, ended by logging out, and
//! wrong tokens meet a backoff by peer address. Raw HTTP/1.1 over TCP,
//! some of it from a second loopback address (127.0.0.2).

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

use crate::util::{tmp, wait_until, Coordinator, COORDINATOR};

/// One HTTP/1.1 request from `source` to `port`: the code, head and body.
fn send(source: &str, port: u16, request: &str) -> (u16, String, String) {
    let sock = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::STREAM, None).unwrap();
    sock.bind(&format!("{source}:0").parse::<SocketAddr>().unwrap().into()).unwrap();
    sock.connect(&SocketAddr::from(([127, 0, 0, 1], port)).into()).unwrap();
    let mut s: TcpStream = sock.into();
    s.write_all(request.as_bytes()).unwrap();
    let mut raw = String::new();
    s.read_to_string(&mut raw).unwrap();
    let (head, body) = raw.split_once("\r\n\r\n").unwrap();
    (head.split_whitespace().nth(1).unwrap().parse().unwrap(), head.to_owned(), body.to_owned())
}

fn get(port: u16, host: &str, path: &str, extra: &str) -> (u16, String, String) {
    send("127.0.0.1", port, &format!("GET {path} HTTP/1.1\r\nHost: {host}\r\n{extra}Connection: close\r\n\r\n"))
}

fn post(source: &str, port: u16, host: &str, path: &str, extra: &str, body: &str) -> (u16, String, String) {
    let req = format!(
        "POST {path} HTTP/1.1\r\nHost: {host}\r\n{extra}Content-Type: application/x-www-form-urlencoded\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    send(source, port, &req)
}

/// The value of header `name` in `head`, lower-cased name.
fn header<'a>(head: &'a str, name: &str) -> Option<&'a str> {
    head.lines().find_map(|l| l.split_once(':').filter(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v.trim()))
}

fn submit(c: &Coordinator, dir: &std::path::Path, extra: &[&str]) -> String {
    let file = dir.join("sweep.toml");
    std::fs::write(
        &file,
        "name = \"gate\"\nw_j = [0.0]\nseeds = 1\ntrain_steps = 100\ntest_steps = 100\ncheckpoint_every = 100\n",
    )
    .unwrap();
    let o = c.cli(&[&["submit", file.to_str().unwrap()], extra].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap().split_whitespace().nth(1).unwrap().to_owned()
}

#[test]
fn a_rebound_host_name_is_refused_on_pages_and_api_and_listed_names_are_not() {
    let tmp_dir = tmp("rebind");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &["--allowed-host", "coord.example.org"]);
    let id = submit(&c, dir, &[]);
    let evil = format!("rebind.evil.example:{}", c.port);

    let (code, _, page) = get(c.port, "127.0.0.1", "/", "");
    assert_eq!(code, 200, "{page}");
    let csrf = page.split("data-csrf=\"").nth(1).and_then(|t| t.split('"').next()).unwrap().to_owned();
    for path in ["/", &format!("/sweeps/{id}"), "/api/v1/sweeps", "/metrics", "/events"] {
        let (code, _, body) = get(c.port, &evil, path, "");
        assert_eq!(code, 421, "{path}: {body}");
        assert!(body.contains("rebind.evil.example") && body.contains("--allowed-host"), "{path}: {body}");
        assert!(!body.contains(&csrf), "{path}: no CSRF token for a rebound name");
    }
    // The rebinding page's own form, with its Host and Origin: refused,
    // and the sweep goes on.
    let origin = format!("Origin: http://{evil}\r\n");
    let (code, _, body) =
        post("127.0.0.1", c.port, &evil, &format!("/sweeps/{id}/cancel"), &origin, &format!("csrf={csrf}"));
    assert_eq!(code, 421, "{body}");
    let status = c.status();
    assert_eq!(status["sweeps"][0]["cancelled"], false, "{status}");

    for host in ["localhost", "[::1]:1", "127.0.0.1", "coord.example.org", "COORD.example.org:443"] {
        let (code, _, body) = get(c.port, host, "/api/v1/sweeps", "");
        assert_eq!(code, 200, "{host}: {body}");
    }
    assert_eq!(get(c.port, &evil, "/healthz", "").0, 200, "probes are not checked");
    // gRPC is not checked: the CLI above spoke it to 127.0.0.1, and speaks
    // it under any name.
    let o = std::process::Command::new(COORDINATOR)
        .args(["status", "--coordinator", &format!("http://localhost:{}", c.port)])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // An entry that is no name is refused before anything is served.
    let o = std::process::Command::new(COORDINATOR)
        .args(["serve", "--listen", "127.0.0.1:0", "--allowed-host", "https://host:80", "--data"])
        .arg(dir.join("other"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--allowed-host \"https://host:80\""), "{err}");
    assert!(!dir.join("other").exists(), "nothing stored");
}

#[test]
fn each_login_is_a_session_that_logout_ends_and_wrong_tokens_back_off_by_peer() {
    let tmp_dir = tmp("logins");
    let dir = tmp_dir.path();
    let token_file = dir.join("token");
    std::fs::write(&token_file, "s3cret\n").unwrap();
    let c = Coordinator::start(&dir.join("data"), 0, &["--token-file", token_file.to_str().unwrap()]);
    let login = |source: &str, token: &str| post(source, c.port, "127.0.0.1", "/login", "", &format!("token={token}"));
    let cookie_of = |head: &str| header(head, "set-cookie").unwrap().split(';').next().unwrap().to_owned();

    // Two logins, two sessions, each with its own CSRF token.
    let (code, head_a, _) = login("127.0.0.1", "s3cret");
    assert_eq!(code, 303, "{head_a}");
    let (_, head_b, _) = login("127.0.0.1", "s3cret");
    let (a, b) = (cookie_of(&head_a), cookie_of(&head_b));
    assert_ne!(a, b, "every login gets its own cookie");
    assert!(!a.contains("s3cret") && header(&head_a, "set-cookie").unwrap().contains("Max-Age="), "{head_a}");
    let page = |cookie: &str| get(c.port, "127.0.0.1", "/", &format!("Cookie: {cookie}\r\n"));
    let csrf_of = |body: &str| body.split("data-csrf=\"").nth(1).and_then(|t| t.split('"').next()).unwrap().to_owned();
    let (code, _, body_a) = page(&a);
    assert_eq!(code, 200, "{body_a}");
    let (_, _, body_b) = page(&b);
    assert_ne!(csrf_of(&body_a), csrf_of(&body_b));

    // Logging out ends that session on the server: the copied cookie no
    // longer admits, and the other session lives on.
    let bad_csrf = post("127.0.0.1", c.port, "127.0.0.1", "/logout", &format!("Cookie: {a}\r\n"), "csrf=x").0;
    assert_eq!(bad_csrf, 403, "logout needs the session's CSRF token");
    assert_eq!(
        post(
            "127.0.0.1",
            c.port,
            "127.0.0.1",
            "/logout",
            &format!("Cookie: {a}\r\n"),
            &format!("csrf={}", csrf_of(&body_b))
        )
        .0,
        403,
        "another session's CSRF token is not this one's"
    );
    let (code, head, _) = post(
        "127.0.0.1",
        c.port,
        "127.0.0.1",
        "/logout",
        &format!("Cookie: {a}\r\n"),
        &format!("csrf={}", csrf_of(&body_a)),
    );
    assert_eq!(code, 303, "{head}");
    let (code, head, _) = page(&a);
    assert_eq!((code, header(&head, "location")), (303, Some("/login")), "the old cookie is refused after logout");
    assert_eq!(page(&b).0, 200);

    // A wrong token from 127.0.0.2: its next try, even with the right
    // token, waits; 127.0.0.1 does not.
    let (code, _, body) = login("127.0.0.2", "guess");
    assert_eq!(code, 401, "{body}");
    let (code, head, body) = login("127.0.0.2", "s3cret");
    assert_eq!(code, 429, "{body}");
    let retry: u64 = header(&head, "retry-after").unwrap().parse().unwrap();
    assert!((1..=60).contains(&retry), "{head}");
    assert!(body.contains("Too many wrong tokens"), "{body}");
    assert_eq!(login("127.0.0.1", "s3cret").0, 303, "another peer is not held back");
    // A burst of guesses is checked once, then refused unchecked.
    let codes: Vec<u16> = (0..50).map(|_| login("127.0.0.2", "guess").0).collect();
    assert!(codes.iter().filter(|&&c| c == 401).count() <= 3, "checked at most a few times: {codes:?}");
    wait_until("the backoff to pass", Duration::from_secs(90), || {
        let (code, head, _) = login("127.0.0.2", "s3cret");
        assert!(code == 429 || code == 303, "{head}");
        code == 303
    });
}
