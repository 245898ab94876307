//! The dashboard during `swabctl demo --http`: real SA-KLQR swabs on paced simulated cells. The live stream
//! carries each swab's telemetry while it runs (a task's first sample comes before its result), the JSON
//! API answers, the page names the cells and rounds, and nothing answers without an operator's login. Then
//! a headless Chromium (Debian's `chromium` + `chromium-driver`, driven over WebDriver) logs in, sees the
//! cells and the round, watches the live swab view update during a round it dispatched from the page, and
//! cancels that round from the page; the audit trail names the operator. The browser part is skipped, loudly,
//! when chromium is missing, unless SWAB_REQUIRE_CHROMIUM is set (.ci/run sets it).

use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use swab_coordinator::Store;
use swabctl::demo::{run, DemoOptions};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;
use tokio::sync::watch;

const TOKEN: &str = "0123456789abcdef0123456789abcdef-test-token";
const STEP: Duration = Duration::from_secs(20);

async fn within<F: std::future::Future>(limit: Duration, what: &str, f: F) -> F::Output {
    tokio::time::timeout(limit, f).await.unwrap_or_else(|_| panic!("timed out after {limit:?}: {what}"))
}

/// One HTTP/1.1 exchange on its own connection: status and body.
async fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: Option<&Value>,
) -> (u16, String) {
    within(STEP, path, async {
        let mut s = TcpStream::connect(addr).await.expect("connect");
        // HTTP/1.1 with the connection closed after the answer: chromedriver answers HTTP/1.0 requests
        // with an empty body.
        let mut req = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
        if let Some(t) = token {
            req += &format!("Authorization: Bearer {t}\r\n");
        }
        let body = body.map(|b| b.to_string()).unwrap_or_default();
        if !body.is_empty() {
            req += &format!("Content-Type: application/json\r\nContent-Length: {}\r\n", body.len());
        }
        req += "\r\n";
        req += &body;
        s.write_all(req.as_bytes()).await.expect("send");
        // Read to the end of the body: to its Content-Length when it has one (chromedriver keeps the
        // connection open after its answer, whatever `Connection: close` says), else to the close.
        let mut out = Vec::new();
        let mut buf = [0u8; 16 * 1024];
        loop {
            let n = s.read(&mut buf).await.expect("read");
            if n == 0 {
                break;
            }
            out.extend_from_slice(&buf[..n]);
            if let Some(end) = out.windows(4).position(|w| w == b"\r\n\r\n") {
                let head = String::from_utf8_lossy(&out[..end]).to_ascii_lowercase();
                let length = head
                    .lines()
                    .find_map(|l| l.strip_prefix("content-length:"))
                    .and_then(|v| v.trim().parse::<usize>().ok());
                if length.is_some_and(|len| out.len() >= end + 4 + len) {
                    break;
                }
            }
        }
        let text = String::from_utf8_lossy(&out).to_string();
        let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
        let code = head.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
        let chunked = head.lines().any(|l| {
            let l = l.to_ascii_lowercase();
            l.starts_with("transfer-encoding:") && l.contains("chunked")
        });
        (code, if chunked { dechunk(body) } else { body.to_string() })
    })
    .await
}

/// The body of a chunked HTTP/1.1 answer (RFC 9112, 7.1), its chunks joined.
fn dechunk(mut rest: &str) -> String {
    let mut out = String::new();
    while let Some((size, after)) = rest.split_once("\r\n") {
        let n = usize::from_str_radix(size.split(';').next().unwrap_or("").trim(), 16).unwrap_or(0);
        if n == 0 || after.len() < n {
            break;
        }
        out.push_str(&after[..n]);
        rest = after[n..].strip_prefix("\r\n").unwrap_or(&after[n..]);
    }
    out
}

async fn api(addr: SocketAddr, path: &str) -> Value {
    let (code, body) = http(addr, "GET", path, Some(TOKEN), None).await;
    assert_eq!(code, 200, "{path}: {body}");
    let v: Value = serde_json::from_str(&body).unwrap_or_else(|e| panic!("{path} is not JSON ({e}): {body}"));
    assert_eq!(v["status"], "ok", "{path}: {v}");
    v["body"].clone()
}

/// The live stream's events as (kind, JSON), read until `done` says so or `limit` passes.
async fn follow(
    addr: SocketAddr,
    limit: Duration,
    mut done: impl FnMut(&[(String, Value)]) -> bool,
) -> Vec<(String, Value)> {
    let mut s = within(STEP, "connect", TcpStream::connect(addr)).await.expect("connect");
    let req = format!("GET /api/events HTTP/1.0\r\nHost: {addr}\r\nAuthorization: Bearer {TOKEN}\r\n\r\n");
    within(STEP, "send", s.write_all(req.as_bytes())).await.expect("send");
    let mut lines = BufReader::new(s).lines();
    let (mut events, mut kind) = (Vec::new(), String::new());
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        let Some(line) = within(STEP, "the live stream", lines.next_line()).await.expect("read") else {
            break;
        };
        if let Some(k) = line.strip_prefix("event: ").or_else(|| line.strip_prefix("event:")) {
            kind = k.trim().to_string();
        } else if let Some(d) = line.strip_prefix("data: ").or_else(|| line.strip_prefix("data:")) {
            events.push((kind.clone(), serde_json::from_str(d.trim()).expect("event data is JSON")));
            if done(&events) {
                break;
            }
        }
    }
    events
}

async fn wait_api(
    addr: SocketAddr,
    what: &str,
    limit: Duration,
    mut ok: impl FnMut(&Value) -> bool,
    path: &str,
) -> Value {
    let t0 = Instant::now();
    loop {
        let v = api(addr, path).await;
        if ok(&v) {
            return v;
        }
        assert!(t0.elapsed() < limit, "timed out after {limit:?} waiting for {what}: {v}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_dashboard_streams_telemetry_during_swabs_and_a_browser_dispatches_and_cancels() {
    let dir = tempfile::tempdir().unwrap();
    let addr: SocketAddr = format!("127.0.0.1:{}", swab_test_support::free_port()).parse().unwrap();
    let (hold_tx, hold) = watch::channel(false);
    let opts = DemoOptions {
        plants: 1,
        agents: 2,
        sites_per_plant: 4,
        rounds: 1,
        dir: dir.path().join("demo"),
        json: true,
        http: Some(addr),
        http_token: Some(TOKEN.into()),
        hold: Some(hold),
        // Five times real time: each swab runs for several seconds of wall clock.
        pace: 5.0,
        batch_round: 0,
        ..DemoOptions::default()
    };
    let demo = tokio::spawn(run(opts));

    // The dashboard comes up once the models are identified; nothing answers without a login.
    let t0 = Instant::now();
    loop {
        if let Ok(Ok(_)) = tokio::time::timeout(Duration::from_secs(1), TcpStream::connect(addr)).await {
            break;
        }
        assert!(!demo.is_finished(), "the demo ended before serving the dashboard: {:?}", demo.await);
        assert!(t0.elapsed() < Duration::from_secs(300), "no dashboard on {addr} after 300 s");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    for token in [None, Some("not-a-token")] {
        let (code, body) = http(addr, "GET", "/api/status", token, None).await;
        assert_eq!(code, 401, "{token:?}: {body}");
        let (code, _) = http(addr, "GET", "/", token, None).await;
        assert_eq!(code, 303, "the page sends a stranger to the login");
    }

    // The live stream while the round runs: follow it until two results are in.
    let events =
        follow(addr, Duration::from_secs(240), |ev| ev.iter().filter(|(k, _)| k == "result").count() >= 2)
            .await;
    let results: Vec<(usize, &Value)> =
        events.iter().enumerate().filter(|(_, (k, _))| k == "result").map(|(i, (_, v))| (i, v)).collect();
    assert!(results.len() >= 2, "two results in the stream, got {} events", events.len());
    let now_ms =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() as u64;
    for (at, result) in &results {
        let task = result["task_id"].as_str().unwrap();
        let samples: Vec<&Value> = events[..*at]
            .iter()
            .filter(|(k, v)| k == "telemetry" && v["task"]["task_id"] == task)
            .map(|(_, v)| v)
            .collect();
        assert!(samples.len() >= 10, "task {task}: {} telemetry samples before its result", samples.len());
        let s = samples[0];
        assert_eq!((&s["plant"], &s["cell"]), (&result["plant"], &result["cell"]), "{s}");
        let wall = s["wall_ms"].as_u64().unwrap();
        assert!(wall <= now_ms && now_ms - wall < 300_000, "wall clock {wall} against now {now_ms}");
        // Sequence numbers rise one by one unless a sample was lost (the stream may start mid-swab).
        let seqs: Vec<u64> = samples.iter().map(|v| v["seq"].as_u64().unwrap()).collect();
        assert!(seqs.windows(2).all(|w| w[1] > w[0]), "{seqs:?}");
        assert!(samples.iter().any(|v| v["pad_n"].as_array().is_some_and(|p| p.len() == 256)), "a pad frame");
        assert!(samples.iter().any(|v| v["phase"] == "track" && v["force_ref_n"].as_f64().unwrap() > 0.0));
    }

    // The JSON API and the page.
    let status = api(addr, "/api/status").await;
    let cells: Vec<String> =
        status["cells"].as_array().unwrap().iter().map(|c| c["cell"].as_str().unwrap().to_string()).collect();
    assert_eq!(cells.len(), 2, "{status}");
    let rounds = api(addr, "/api/rounds").await;
    assert!(rounds["rounds"].as_array().unwrap().iter().any(|r| r["round_id"] == "demo-round-1"), "{rounds}");
    let round = api(addr, "/api/rounds/demo-round-1").await;
    assert_eq!(round["tasks"].as_array().unwrap().len(), 4, "{round}");
    let sites = api(addr, "/api/sites").await;
    assert_eq!(sites.as_array().unwrap().len(), 4, "{sites}");
    let sample_id = round["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .find_map(|t| t["result"]["report"]["sample_id"].as_str())
        .unwrap()
        .to_string();
    assert!(!api(addr, &format!("/api/samples/{sample_id}")).await.as_array().unwrap().is_empty());
    let (code, page) = http(addr, "GET", "/", Some(TOKEN), None).await;
    assert_eq!(code, 200);
    for name in cells.iter().map(String::as_str).chain(["demo-round-1"]) {
        assert!(page.contains(name), "the page names {name}");
    }
    let (code, body) = http(addr, "GET", "/api/rounds/no%20such", Some(TOKEN), None).await;
    assert_eq!(code, 400, "a bad round id is refused: {body}");

    browser(addr, &dir.path().join("demo/coordinator.db")).await;

    let _ = hold_tx.send(true);
    within(Duration::from_secs(120), "the demo's end", demo).await.unwrap().expect("the demo ran");
}

/// A WebDriver session on chromedriver.
struct Browser {
    driver: SocketAddr,
    session: String,
}

impl Browser {
    async fn try_call(&self, method: &str, path: &str, body: Value) -> (u16, Value) {
        let path = format!("/session/{}{path}", self.session);
        let (code, text) = http(self.driver, method, &path, None, (method == "POST").then_some(&body)).await;
        let v: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}: {text}"));
        (code, v)
    }
    async fn call(&self, method: &str, path: &str, body: Value) -> Value {
        let (code, v) = self.try_call(method, path, body).await;
        assert_eq!(code, 200, "{method} {path}: {v}");
        v["value"].clone()
    }
    /// Runs `act` on the element `css` selects, selecting it again when the page re-rendered it in between
    /// (the live views redraw their tables).
    async fn on_element(&self, css: &str, act: &str, body: Value) -> Value {
        for _ in 0..20 {
            let id = self.find(css).await;
            let (code, v) = self.try_call("POST", &format!("/element/{id}/{act}"), body.clone()).await;
            if code == 200 {
                return v["value"].clone();
            }
            assert_eq!(v["value"]["error"], "stale element reference", "{act} on {css}: {v}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("{css} went stale 20 times in a row");
    }
    async fn find(&self, css: &str) -> String {
        let v = self.call("POST", "/element", json!({"using": "css selector", "value": css})).await;
        v.as_object().and_then(|o| o.values().next()).and_then(Value::as_str).expect("element id").to_string()
    }
    async fn text(&self, css: &str) -> String {
        for _ in 0..20 {
            let id = self.find(css).await;
            let (code, v) = self.try_call("GET", &format!("/element/{id}/text"), Value::Null).await;
            if code == 200 {
                return v["value"].as_str().unwrap_or("").to_string();
            }
            assert_eq!(v["value"]["error"], "stale element reference", "text of {css}: {v}");
        }
        panic!("{css} went stale 20 times in a row");
    }
    async fn click(&self, css: &str) {
        self.on_element(css, "click", json!({})).await;
    }
    async fn fill(&self, css: &str, text: &str) {
        self.on_element(css, "clear", json!({})).await;
        self.on_element(css, "value", json!({"text": text})).await;
    }
    async fn wait_text(&self, css: &str, what: &str, limit: Duration, ok: impl Fn(&str) -> bool) -> String {
        let t0 = Instant::now();
        loop {
            let t = self.text(css).await;
            if ok(&t) {
                return t;
            }
            assert!(t0.elapsed() < limit, "timed out after {limit:?} waiting for {what}; {css} shows {t:?}");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
}

fn installed(cmd: &str) -> bool {
    std::process::Command::new(cmd).arg("--version").output().is_ok_and(|o| o.status.success())
}

async fn browser(addr: SocketAddr, db: &Path) {
    let chromium = ["chromium", "chromium-browser"].into_iter().find(|c| installed(c));
    let (Some(chromium), true) = (chromium, installed("chromedriver")) else {
        if std::env::var_os("SWAB_REQUIRE_CHROMIUM").is_some() {
            panic!("SWAB_REQUIRE_CHROMIUM is set but chromium or chromedriver is not installed");
        }
        let _ = std::io::Write::write_all(
            &mut std::io::stderr(),
            b"\n!!! SKIPPED: chromium or chromedriver is not installed; the dashboard's browser test did NOT run.\n\
              !!! Install them: apt-get install -y chromium chromium-driver (or run .ci/run, which does).\n\n",
        );
        return;
    };
    let port = swab_test_support::free_port();
    let driver = Driver(
        std::process::Command::new("chromedriver")
            .arg(format!("--port={port}"))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("start chromedriver"),
    );
    let driver_addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let t0 = Instant::now();
    while TcpStream::connect(driver_addr).await.is_err() {
        assert!(t0.elapsed() < STEP, "chromedriver did not listen on {driver_addr}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let binary = std::process::Command::new("which").arg(chromium).output().unwrap();
    let binary = String::from_utf8_lossy(&binary.stdout).trim().to_string();
    let caps = json!({"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": {
        "binary": binary, "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"]}}}});
    let (code, text) = http(driver_addr, "POST", "/session", None, Some(&caps)).await;
    let v: Value = serde_json::from_str(&text).expect("session JSON");
    assert_eq!(code, 200, "new session: {v}");
    let b = Browser { driver: driver_addr, session: v["value"]["sessionId"].as_str().unwrap().to_string() };

    // Log in, see the cells and the round.
    b.call("POST", "/url", json!({"url": format!("http://{addr}/")})).await;
    b.fill("#token", TOKEN).await;
    b.click("#login").await;
    b.wait_text("#fleet", "the cells", STEP, |t| t.contains("cell-1") && t.contains("cell-2")).await;
    b.wait_text("#rounds", "the round", STEP, |t| t.contains("demo-round-1")).await;

    // Dispatch from the page; the live swab view follows the swabs of that round.
    b.fill("#dispatch-round-id", "dash-1").await;
    b.click("#dispatch-submit").await;
    b.wait_text("#message", "the dispatch", STEP, |t| t.contains("round dash-1 dispatched: 4 swabs")).await;
    b.wait_text("#live-task", "a swab of dash-1 in the live view", Duration::from_secs(60), |t| {
        t.contains("dash-1")
    })
    .await;
    let count = |t: &str| t.trim().parse::<u64>().unwrap_or(0);
    let first = count(&b.text("#live-count").await);
    let t_first = b.text("#live-t").await;
    b.wait_text("#live-count", "the live view to update", STEP, |t| count(t) >= first + 10).await;
    assert_ne!(b.text("#live-t").await, t_first, "the swab's time moves on in the live view");
    let pad = b.text("#pad-scale").await;
    assert!(pad.starts_with("to "), "the pad heat map is drawn with its scale: {pad:?}");

    // Cancel it from the page: its swabs not yet started are withdrawn.
    b.fill("#cancel-reason", "wrong zone, from the browser").await;
    b.click("button.cancel[data-round='dash-1']").await;
    b.wait_text("#message", "the cancel", STEP, |t| t.contains("round dash-1 cancelled")).await;
    let r = wait_api(
        addr,
        "dash-1 cancelled",
        STEP,
        |v| !v["round"]["cancelled"].is_null(),
        "/api/rounds/dash-1",
    )
    .await;
    assert_eq!(r["round"]["cancelled"]["reason"], "wrong zone, from the browser", "{r}");
    assert!(r["round"]["states"]["cancelled"].as_u64().unwrap_or(0) >= 1, "tasks withdrawn: {r}");
    let audit = Store::open(db).unwrap().audit(50).unwrap();
    for action in ["round dispatch", "round cancel"] {
        assert!(
            audit.iter().any(|(_, op, a, d)| op == "demo-manager" && a == action && d.contains("dash-1")),
            "{action} by demo-manager in the audit: {audit:?}"
        );
    }
    b.call("DELETE", "", Value::Null).await;
    drop(driver);
}

/// chromedriver, stopped when dropped (a failed assertion included).
struct Driver(std::process::Child);

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
