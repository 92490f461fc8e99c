//! The dashboard in a real browser: Debian's chromium, headless, driven
//! through chromedriver (WebDriver, with fantoccini), against a real
//! coordinator with a token and a real worker on loopback. It checks the
//! login (refused without the token, a wrong one, then the right one), that
//! an XSS-named sweep shows as text, that every run is listed, that
//! progress moves without a reload, that the finished sweep's Pareto plot
//! has one IQM point per `w_j`, that a row click opens the run with its
//! training curve, and that a form without the CSRF token is refused.
//!
//! Without chromedriver the test says so and passes, except under CI=true,
//! where `.ci/run` installs it and its absence fails.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{json, Value};

use crate::util::{tmp, under_ci, wait_until, worker_bin, Coordinator, Pauses};

const CHROMEDRIVER: &str = "/usr/bin/chromedriver";
const XSS: &str = "<script>alert(1)</script>";

/// chromedriver on an ephemeral port, and a headless session in it.
struct Browser {
    driver: Child,
    client: Client,
}

impl Browser {
    async fn start(profile: &Path) -> Self {
        let mut driver = Command::new(CHROMEDRIVER)
            .arg("--port=0")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let out = BufReader::new(driver.stdout.take().unwrap());
        let port = out
            .lines()
            .map_while(Result::ok)
            .find_map(|l| l.split("started successfully on port ").nth(1).map(|p| p.trim_end_matches('.').to_owned()))
            .expect("chromedriver announces its port");
        let args = [
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--window-size=1400,1000",
        ];
        let mut args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        args.push(format!("--user-data-dir={}", profile.display()));
        let caps = json!({"goog:chromeOptions": {"args": args, "binary": "/usr/bin/chromium"}});
        let mut builder = ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new());
        builder.capabilities(caps.as_object().unwrap().clone());
        let client = builder.connect(&format!("http://127.0.0.1:{port}")).await.expect("a WebDriver session");
        Self { driver, client }
    }

    async fn js(&self, script: &str) -> Value {
        self.client.execute(script, vec![]).await.unwrap()
    }

    /// Polls `script` until it returns true, or panics after `limit`.
    async fn until(&self, what: &str, limit: Duration, script: &str) {
        let start = Instant::now();
        while self.js(script).await != json!(true) {
            assert!(start.elapsed() < limit, "timed out after {limit:?} waiting for {what}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    async fn path(&self) -> String {
        self.client.current_url().await.unwrap().path().to_owned()
    }

    async fn log_in(&self, token: &str) {
        self.client.find(Locator::Id("token")).await.unwrap().send_keys(token).await.unwrap();
        self.client.find(Locator::Css("form.login button")).await.unwrap().click().await.unwrap();
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

/// A raw HTTP/1.1 POST: the status code.
fn post(port: u16, path: &str, cookie: &str, body: &str) -> u16 {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(
        s,
        "POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nCookie: {cookie}\r\nContent-Type: application/x-www-form-urlencoded\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut raw = String::new();
    s.read_to_string(&mut raw).unwrap();
    raw.split_whitespace().nth(1).unwrap().parse().unwrap()
}

#[test]
fn the_dashboard_logs_in_updates_live_and_opens_runs_in_a_real_browser() {
    if !Path::new(CHROMEDRIVER).exists() {
        assert!(!under_ci(), "CI needs {CHROMEDRIVER}: .ci/run installs chromium-driver");
        eprintln!("skipped: no {CHROMEDRIVER} (apt-get install chromium chromium-driver)");
        return;
    }
    let tmp_dir = tmp("dashboard");
    let dir = tmp_dir.path();
    std::fs::write(dir.join("token"), "s3cret\n").unwrap();
    let token_file = dir.join("token");
    let c =
        Coordinator::start(&dir.join("data"), 0, &["--token-file", token_file.to_str().unwrap(), "--lease-ttl", "3s"]);
    let sweep = dir.join("sweep.toml");
    let name = format!("{XSS} demo");
    let text = format!(
        "name = {name:?}\nw_j = [0.0, 0.015]\ntrain_steps = 6000\ntest_steps = 1000\ncheckpoint_every = 2000\n\
         [adaptive]\nmin_seeds = 2\nmax_seeds = 3\nci_width = {{ collision_rate = 1.0 }}\nmax_runs = 6\n"
    );
    std::fs::write(&sweep, text).unwrap();
    let o = c.cli(&["submit", sweep.to_str().unwrap(), "--token-file", token_file.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let id = String::from_utf8(o.stdout).unwrap().split_whitespace().nth(1).unwrap().to_owned();
    let base = format!("http://127.0.0.1:{}", c.port);

    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let b = Browser::start(&dir.join("profile")).await;
        let long = Duration::from_secs(120);

        // Refused without the token, and with a wrong one.
        b.client.goto(&format!("{base}/sweeps/{id}")).await.unwrap();
        assert_eq!(b.path().await, "/login", "a page without the session cookie sends the browser to log in");
        b.log_in("guess").await;
        b.until("the refusal", long, r#"return document.querySelector("p.error") !== null"#).await;
        assert_eq!(b.path().await, "/login");
        // Right after a wrong token, even the right one waits out the
        // backoff, and the page says so. Once a login from this address
        // gets through again, the browser's does too.
        b.log_in("s3cret").await;
        b.until("the backoff's note", long, r#"return document.querySelector("p.error")?.textContent.includes("try again in") === true"#).await;
        wait_until("the backoff to pass", long, || post(c.port, "/login", "", "token=s3cret") == 303);
        b.log_in("s3cret").await;
        b.until("the sweeps page", long, r#"return document.querySelector("h1")?.textContent === "Sweeps""#).await;

        // The XSS-named sweep is text, and no script but the dashboard's ran.
        let link = b.client.find(Locator::Css(&format!("a[href='/sweeps/{id}']"))).await.unwrap();
        assert_eq!(link.text().await.unwrap(), name);
        assert_eq!(b.js("return document.scripts.length").await, json!(1));
        assert!(b.client.get_alert_text().await.is_err(), "no alert opened");

        // The sweep page: every run listed; progress moves without a reload.
        link.click().await.unwrap();
        b.until("the run table", long, "return document.querySelectorAll('table.runs tbody tr').length === 4").await;
        b.js("window.notReloaded = true; return true").await;
        // A refresh while nothing changed keeps the figures shown: the same
        // element, which the coordinator did not send again.
        b.js("window.fig = document.querySelector('#figures'); document.querySelector('main h1').dataset.old = '1'; return true").await;
        b.until("a refresh", long, "return document.querySelector('main h1').dataset.old === undefined").await;
        let kept = "const f = document.querySelectorAll('#figures'); return f.length === 1 && f[0] === window.fig && f[0].dataset.keep === undefined && f[0].querySelector('p.empty') !== null";
        assert_eq!(b.js(kept).await, json!(true), "the figures were kept in place");
        // Before any result: a placeholder, not empty panels; the adaptive
        // standing, each weight with its seeds and target; runs that may
        // still come.
        assert_eq!(b.js("return document.querySelectorAll('.panels figure').length").await, json!(0));
        assert_eq!(b.js("return document.querySelector('#figures p.empty') !== null").await, json!(true));
        assert_eq!(b.js("return document.querySelectorAll('#adaptive table.standing tbody tr').length").await, json!(2));
        let summary = b.js("return document.querySelector('p.summary').textContent").await;
        assert!(summary.as_str().unwrap().contains("at most 6"), "{summary}");
        // A queued run's page links to no data it does not have yet.
        let first = c.run_ids(&id, &["--token-file", token_file.to_str().unwrap()]).remove(0);
        b.client.goto(&format!("{base}/runs/{first}")).await.unwrap();
        b.until("the queued run's page", long, "return document.querySelector('p.links') !== null").await;
        assert_eq!(b.js("return document.querySelectorAll('a[href*=\"/api/v1/runs/\"]').length").await, json!(0));
        // Cancel asks first; "no" leaves the sweep as it was.
        b.client.goto(&format!("{base}/sweeps/{id}")).await.unwrap();
        b.until("the cancel link", long, "return document.querySelector('a.button') !== null").await;
        b.client.find(Locator::Css("a.button")).await.unwrap().click().await.unwrap();
        b.until("the confirmation", long, "return document.querySelector('button.danger') !== null").await;
        assert_eq!(b.path().await, format!("/sweeps/{id}/cancel"));
        b.client.find(Locator::LinkText("No, back to the sweep")).await.unwrap().click().await.unwrap();
        b.until("the sweep again", long, "return document.querySelectorAll('table.runs tbody tr').length === 4").await;
        assert_eq!(b.js("return document.querySelector('p.summary').textContent.includes('cancelled')").await, json!(false));
        assert_eq!(b.js("return document.querySelector('link[rel=icon]').getAttribute('href')").await, json!("/static/favicon.svg"));
        b.js("window.notReloaded = true; return true").await;
        // The worker holds its first job at its first progress report, so
        // that the page shows a run in progress however fast it trains.
        let pauses = Pauses::new(dir);
        let mut worker = Command::new(worker_bin())
            .args(["join", "--coordinator", &c.url, "--token-file", token_file.to_str().unwrap()])
            .args(["--work-dir", dir.join("work").to_str().unwrap()])
            .envs(pauses.env("every"))
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let progress = "return Array.from(document.querySelectorAll('table.runs progress')).map(p => +p.value).reduce((a, v) => a + v, 0)";
        let before = b.js(progress).await;
        b.until("progress without a reload", long, &format!("{{ const p = (() => {{ {progress} }})(); return window.notReloaded === true && p > {before}; }}")).await;
        pauses.release_all();

        // Once finished: one IQM point per w_j, and the page stops polling.
        b.until("the finished sweep", long, "return document.querySelector('main').dataset.live === '0' && window.notReloaded === true").await;
        assert_eq!(b.js("return document.querySelectorAll('svg circle.iqm').length").await, json!(2));
        assert_eq!(b.js("return document.querySelectorAll('#figures[data-keep]').length").await, json!(0));
        let tip = b.js("return document.querySelector('svg circle.iqm title').textContent").await;
        assert!(tip.as_str().unwrap().starts_with("w_j "), "{tip}");
        if let Ok(dir) = std::env::var("CARGO_TARGET_TMPDIR") {
            let _ = std::fs::write(Path::new(&dir).join("dashboard-sweep.png"), b.client.screenshot().await.unwrap());
        }

        // A click on a row opens its run, with its training curve.
        let cell = b.client.find(Locator::Css("table.runs tbody tr:first-child td:nth-child(2)")).await.unwrap();
        cell.click().await.unwrap();
        b.until("the run page", long, "return document.querySelector('svg[aria-label=\"training curve\"] path.moving-average') !== null").await;
        assert_eq!(b.path().await, format!("/runs/{first}"));
        assert_eq!(b.js("return document.querySelectorAll('a[href$=\"records.csv\"]').length").await, json!(1));

        // The run table filters and sorts on the server: seed 2 of each
        // weight, the larger w_j first, each with its collision rate and a
        // sparkline of its training return.
        b.client.goto(&format!("{base}/sweeps/{id}?seed=2&sort=w_j&desc=1")).await.unwrap();
        b.until("the filtered table", long, "return document.querySelectorAll('table.runs tbody tr').length === 2").await;
        let w = "return Array.from(document.querySelectorAll('table.runs tbody tr')).map(r => r.children[1].textContent)";
        assert_eq!(b.js(w).await, json!(["0.015", "0"]));
        assert_eq!(b.js("return document.querySelectorAll('table.runs svg.spark').length").await, json!(2));
        assert_eq!(b.js("return document.querySelector('#f-sort').value").await, json!("w_j"));
        let pager = b.js("return document.querySelector('p.pager').textContent").await;
        assert_eq!(pager, json!("runs 1–2 of 2 that match (4 in all)"));

        // The training curves: a panel per w_j, a line per finished run,
        // each weight's mean over its seeds. Smoothing and the x axis
        // change by the form, which keeps the table's view.
        let o = c.cli(&["status", "--json", "--token-file", token_file.to_str().unwrap()]);
        let status: Value = serde_json::from_slice(&o.stdout).unwrap();
        let done = status["counts"]["succeeded"].as_u64().unwrap();
        assert_eq!(b.js("return document.querySelectorAll('svg path.curve').length").await, json!(done));
        let captions = "return Array.from(document.querySelectorAll('.curves-filter ~ .panels figcaption')).map(f => f.textContent)";
        let captions = b.js(captions).await;
        assert_eq!(captions.as_array().map(Vec::len), Some(2), "{captions}");
        assert!(captions[0].as_str().unwrap().starts_with("w_j = 0 · "), "{captions}");
        b.js("document.querySelector('#c-smooth').value = '0.9'; document.querySelector('#c-axis').value = 'wall'; document.querySelector('form.curves-filter button').click(); return true").await;
        b.until("the redrawn curves", long, "return location.search.includes('smooth=0.9') && location.search.includes('axis=wall') && document.querySelector('#c-smooth')?.value === '0.9'").await;
        assert_eq!(b.js("return document.querySelectorAll('table.runs tbody tr').length").await, json!(2), "seed=2 kept");
        let label = "return Array.from(document.querySelectorAll('.curves-filter ~ .panels text.axis')).some(t => t.textContent === 'wall time (minutes)')";
        assert_eq!(b.js(label).await, json!(true));
        assert_eq!(b.js("return document.querySelectorAll('svg path.curve').length").await, json!(done));
        let pager = "return Array.from(document.querySelectorAll('form.runs-filter input[type=hidden]')).map(i => i.name + '=' + i.value)";
        assert_eq!(b.js(pager).await, json!(["smooth=0.9", "axis=wall"]), "the table's form keeps the curves' view");

        // Forms need the session and the CSRF token.
        let cookie = b.client.get_named_cookie("mergesweep_session").await.unwrap();
        assert!(cookie.http_only().unwrap_or(false), "the session cookie is HttpOnly");
        let session = format!("mergesweep_session={}", cookie.value());
        assert_eq!(post(c.port, &format!("/sweeps/{id}/cancel"), "", "csrf=x"), 403, "no session");
        assert_eq!(post(c.port, &format!("/sweeps/{id}/cancel"), &session, "csrf=x"), 403, "a wrong CSRF token");
        let csrf = b.js("return document.querySelector('main').dataset.csrf").await;
        let ok = post(c.port, &format!("/sweeps/{id}/cancel"), &session, &format!("csrf={}", csrf.as_str().unwrap()));
        assert_eq!(ok, 303, "with both, the action runs and redirects to the sweep");
        // A view the table cannot show is refused, naming the field.
        b.client.goto(&format!("{base}/sweeps/{id}?sort=colour")).await.unwrap();
        b.until("the refusal", long, "return document.querySelector('h1')?.textContent.startsWith('400') === true").await;
        let why = b.js("return document.querySelector('main p').textContent").await;
        assert!(why.as_str().unwrap().starts_with("`sort`: \"colour\" is none of"), "{why}");
        b.client.goto(&format!("{base}/sweeps/{id}?smooth=2")).await.unwrap();
        b.until("the refusal", long, "return document.querySelector('h1')?.textContent.startsWith('400') === true").await;
        let why = b.js("return document.querySelector('main p').textContent").await;
        assert!(why.as_str().unwrap().starts_with("`smooth`: \"2\" is none of"), "{why}");
        b.client.clone().close().await.unwrap();
        let _ = worker.kill();
        let _ = worker.wait();
    });
}
