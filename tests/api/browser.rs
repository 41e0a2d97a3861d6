//! The attacks of a real browser: headless Chromium (Debian's `chromium` and
//! `chromium-driver`, installed by `scripts/install-debian-deps.sh`), driven over WebDriver,
//! on a page of another loopback origin that tries to move the arm and read the WebSocket;
//! a DNS-rebound name; and the control page itself, which must keep working, with and
//! without a token.

use std::io::{BufRead, BufReader, Write};
use std::net::TcpListener;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::support::*;

/// One browser at a time: the machines are small.
pub static ONE_BROWSER: Mutex<()> = Mutex::new(());

/// A Chromium session over chromedriver.
pub struct Browser {
    driver: Child,
    base: String,
    session: String,
    http: ureq::Agent,
    _profile: tempfile::TempDir,
}

fn which(name: &str) -> Option<String> {
    std::env::var_os("PATH")?
        .to_str()?
        .split(':')
        .map(|d| format!("{d}/{name}"))
        .find(|p| std::path::Path::new(p).is_file())
}

impl Browser {
    /// Starts chromedriver and a headless Chromium with `extra_args`.
    pub fn start(extra_args: &[&str]) -> Browser {
        Browser::start_with(extra_args, None)
    }

    /// As [`Browser::start`], saving downloads into `downloads` when given.
    pub fn start_with(extra_args: &[&str], downloads: Option<&std::path::Path>) -> Browser {
        let driver_bin = which("chromedriver").expect(
            "chromedriver is not installed: run `make deps` (scripts/install-debian-deps.sh installs chromium-driver)",
        );
        let chromium = std::env::var("CHROMIUM_BIN")
            .ok()
            .or_else(|| which("chromium"))
            .expect("chromium is not installed: run `make deps` (scripts/install-debian-deps.sh installs chromium)");
        let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let driver = Command::new(driver_bin)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let base = format!("http://127.0.0.1:{port}");
        let http: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(90)))
            .build()
            .into();
        let start = Instant::now();
        while http.get(&format!("{base}/status")).call().is_err() {
            assert!(start.elapsed() < Duration::from_secs(20), "chromedriver did not come up");
            std::thread::sleep(Duration::from_millis(50));
        }
        let profile = tempfile::tempdir().unwrap();
        let mut args: Vec<String> = [
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--no-proxy-server",
            // Plain http to loopback and test names, as a home network has it.
            "--disable-features=HttpsUpgrades,HttpsFirstBalancedModeAutoEnable",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        args.push(format!("--user-data-dir={}", profile.path().display()));
        args.extend(extra_args.iter().map(|s| s.to_string()));
        let mut options = json!({ "binary": chromium, "args": args });
        if let Some(d) = downloads {
            options["prefs"] = json!({
                "download.default_directory": d.display().to_string(),
                "download.prompt_for_download": false,
            });
        }
        let caps = json!({ "capabilities": { "alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": options,
            "goog:loggingPrefs": { "browser": "ALL" },
        }}});
        let mut b = Browser { driver, base, session: String::new(), http, _profile: profile };
        let v = b.call("POST", "/session", caps);
        b.session = v["sessionId"].as_str().unwrap_or_else(|| panic!("no session: {v}")).to_string();
        b.call("POST", &format!("/session/{}/timeouts", b.session), json!({ "script": 30000, "pageLoad": 30000 }));
        b
    }

    pub fn call(&self, method: &str, path: &str, body: Value) -> Value {
        let url = format!("{}{path}", self.base);
        let resp = match method {
            "POST" => self.http.post(&url).send_json(&body),
            "DELETE" => self.http.delete(&url).call(),
            _ => self.http.get(&url).call(),
        };
        let mut resp = resp.unwrap_or_else(|e| panic!("webdriver {method} {path}: {e}"));
        let v: Value = resp.body_mut().read_json().unwrap();
        if resp.status().as_u16() >= 400 {
            panic!("webdriver {method} {path} answered {}: {v}", resp.status());
        }
        v["value"].clone()
    }

    pub fn goto(&self, url: &str) {
        self.call("POST", &format!("/session/{}/url", self.session), json!({ "url": url }));
    }

    /// Runs `script` in the page; it ends by calling `done(value)`; `args` are `args`.
    pub fn run(&self, script: &str, args: Value) -> Value {
        let wrapped = format!("const done = arguments[arguments.length - 1]; const args = arguments[0]; {script}");
        self.call(
            "POST",
            &format!("/session/{}/execute/async", self.session),
            json!({ "script": wrapped, "args": [args] }),
        )
    }

    /// Evaluates `expr` every 100 ms until it is truthy; panics after `limit`. An `expr`
    /// that throws (an element not there yet, the page between two renderings) is not
    /// truthy yet; the last error is in the timeout's message.
    pub fn wait_for(&self, what: &str, expr: &str, limit: Duration) -> Value {
        let start = Instant::now();
        let mut last_error = String::new();
        loop {
            let v = self.run(
                &format!("let v; try {{ v = ({expr}); }} catch (e) {{ v = {{ thrown: String(e) }}; }} done(v);"),
                Value::Null,
            );
            match v.get("thrown").and_then(Value::as_str) {
                Some(e) => last_error = e.to_string(),
                None if v.as_bool() != Some(false) && !v.is_null() => return v,
                None => {}
            }
            if start.elapsed() > limit {
                let page = self.run("done(document.body ? document.body.innerText.slice(0, 2000) : '');", Value::Null);
                panic!(
                    "timed out after {limit:?} waiting for {what} ({expr}; last error: {last_error}); the page shows:\n{}",
                    page.as_str().unwrap_or("")
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Browser {
    /// The session's path prefix.
    fn at(&self, rest: &str) -> String {
        format!("/session/{}{rest}", self.session)
    }

    /// The browser's console messages since the last call, as `LEVEL source: text`.
    pub fn console(&self) -> Vec<String> {
        let v = self.call("POST", &self.at("/se/log"), json!({ "type": "browser" }));
        v.as_array()
            .map(|a| {
                a.iter()
                    .map(|e| format!("{} {}", e["level"].as_str().unwrap_or("?"), e["message"].as_str().unwrap_or("")))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// The console's errors since the last call.
    pub fn console_errors(&self) -> Vec<String> {
        self.console().into_iter().filter(|l| l.starts_with("SEVERE")).collect()
    }

    /// Makes the page's viewport `width` × `height` CSS pixels (a phone's is mobile).
    pub fn viewport(&self, width: u32, height: u32) {
        self.call(
            "POST",
            &self.at("/goog/cdp/execute"),
            json!({ "cmd": "Emulation.setDeviceMetricsOverride",
                    "params": { "width": width, "height": height, "deviceScaleFactor": 1, "mobile": width < 600 } }),
        );
    }

    /// Runs a Chrome DevTools Protocol command (chromedriver's `goog/cdp/execute`).
    pub fn cdp(&self, cmd: &str, params: Value) -> Value {
        self.call("POST", &self.at("/goog/cdp/execute"), json!({ "cmd": cmd, "params": params }))
    }

    /// Emulates the system's colour scheme (`"light"` or `"dark"`) for `prefers-color-scheme`.
    pub fn color_scheme(&self, scheme: &str) {
        self.cdp(
            "Emulation.setEmulatedMedia",
            json!({ "features": [{ "name": "prefers-color-scheme", "value": scheme }] }),
        );
    }

    /// Presses and releases `key` (a character, or a WebDriver key such as "\u{E00C}",
    /// Escape) where the focus is, as a keyboard would.
    pub fn key(&self, key: &str) {
        self.call(
            "POST",
            &self.at("/actions"),
            json!({ "actions": [{ "type": "key", "id": "keyboard", "actions": [
                { "type": "keyDown", "value": key }, { "type": "keyUp", "value": key } ] }] }),
        );
    }

    /// Clicks at `x`, `y` CSS pixels of the viewport with `pointer` ("mouse", or "touch" for
    /// a tap), with the pointer's own events.
    pub fn click_at(&self, x: f64, y: f64, pointer: &str) {
        self.call(
            "POST",
            &self.at("/actions"),
            json!({ "actions": [{ "type": "pointer", "id": pointer, "parameters": { "pointerType": pointer }, "actions": [
                { "type": "pointerMove", "x": x.round() as i64, "y": y.round() as i64, "origin": "viewport" },
                { "type": "pointerDown", "button": 0 }, { "type": "pointerUp", "button": 0 } ] }] }),
        );
    }

    /// A PNG of the viewport.
    pub fn screenshot(&self) -> Vec<u8> {
        use base64::Engine;
        let v = self.call("GET", &self.at("/screenshot"), Value::Null);
        base64::engine::general_purpose::STANDARD.decode(v.as_str().expect("a base64 screenshot")).unwrap()
    }

    /// The element `css` selects (panics when there is none).
    pub fn element(&self, css: &str) -> String {
        let v = self.call("POST", &self.at("/element"), json!({ "using": "css selector", "value": css }));
        v.as_object()
            .and_then(|o| o.values().next())
            .and_then(Value::as_str)
            .unwrap_or_else(|| panic!("no element {css}: {v}"))
            .to_string()
    }

    /// Clicks the element `css` selects, as a person would (WebDriver's pointer), once it
    /// is scrolled to the middle of the viewport (where a sticky header does not cover it).
    pub fn click(&self, css: &str) {
        let e = self.element(css);
        self.run(
            "const e = document.querySelector(args); if (e) e.scrollIntoView({ block: 'center', inline: 'nearest' }); done(true);",
            json!(css),
        );
        self.call("POST", &self.at(&format!("/element/{e}/click")), json!({}));
    }

    /// Types `text` into the element `css` selects, key by key ("\u{E007}" is Enter).
    pub fn type_into(&self, css: &str, text: &str) {
        let e = self.element(css);
        self.call("POST", &self.at(&format!("/element/{e}/value")), json!({ "text": text }));
    }

    /// Empties the input `css` selects.
    pub fn clear(&self, css: &str) {
        let e = self.element(css);
        self.call("POST", &self.at(&format!("/element/{e}/clear")), json!({}));
    }

    /// The text of the element `css` selects, as the page shows it.
    pub fn text(&self, css: &str) -> String {
        let v = self.run("done((e => e ? e.textContent : null)(document.querySelector(args)));", json!(css));
        v.as_str().unwrap_or_else(|| panic!("no element {css}")).to_string()
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        if !self.session.is_empty() {
            let url = format!("{}/session/{}", self.base, self.session);
            let _ = self.http.delete(&url).call();
        }
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

/// A web server of another origin (`http://127.0.0.2:<port>`) that serves one empty page.
fn attacker_site() -> String {
    let listener = TcpListener::bind("127.0.0.2:0").expect("127.0.0.2 is loopback on Linux");
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        for s in listener.incoming() {
            let Ok(mut s) = s else { continue };
            let mut line = String::new();
            let mut r = BufReader::new(s.try_clone().unwrap());
            while r.read_line(&mut line).is_ok_and(|n| n > 2) {
                line.clear();
            }
            let page = "<!doctype html><title>cat pictures</title><p>nothing to see here";
            let _ = write!(
                s,
                "HTTP/1.1 200 OK\r\ncontent-type: text/html\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{page}",
                page.len()
            );
        }
    });
    format!("http://{addr}")
}

/// What an attacker's page tries: untyped and text bodies by `fetch` in no-cors mode and by
/// `sendBeacon`, a form post, and the WebSocket. Reports what the page could see.
const ATTACK: &str = r#"
const [api, ws_url] = args;
const look = JSON.stringify({ instruction: "look at the clock" });
const out = {};
const attempt = async (name, f) => { try { await f(); out[name] = "sent"; } catch (e) { out[name] = "threw " + e; } };
(async () => {
  await attempt("fetch_blob", () => fetch(api + "/look", { method: "POST", mode: "no-cors", body: new Blob([look]) }));
  await attempt("fetch_text", () => fetch(api + "/look", { method: "POST", mode: "no-cors", body: look }));
  await attempt("fetch_pose", () => fetch(api + "/pose", { method: "POST", mode: "no-cors", body: new Blob([JSON.stringify({ joints: [40, 0, 0, 0] })]) }));
  await attempt("fetch_stop", () => fetch(api + "/stop", { method: "POST", mode: "no-cors" }));
  out.beacon_blob = navigator.sendBeacon(api + "/look", new Blob([look]));
  out.beacon_text = navigator.sendBeacon(api + "/look", look);
  const frame = document.createElement("iframe"); frame.name = "sink"; document.body.appendChild(frame);
  const form = document.createElement("form");
  form.method = "POST"; form.action = api + "/look"; form.enctype = "text/plain"; form.target = "sink";
  const field = document.createElement("input"); field.name = '{"instruction":"look at the clock","x":"'; field.value = '"}';
  form.appendChild(field); document.body.appendChild(form); form.submit();
  out.ws = await new Promise((resolve) => {
    const s = new WebSocket(ws_url); let opened = false, messages = 0;
    s.onopen = () => { opened = true; };
    s.onmessage = () => { messages++; };
    s.onclose = () => resolve({ opened, messages });
    setTimeout(() => { s.close(); resolve({ opened, messages, still_open: true }); }, 5000);
  });
  done(out);
})();
"#;

/// Waits until the daemon has answered `n` requests to `route` with `status` (so the
/// attack did reach it), then returns.
fn wait_refused(app: &App, method: &str, route: &str, status: u16, n: f64) {
    let series = format!("gaze_http_requests_total{{method=\"{method}\",route=\"{route}\",status=\"{status}\"}}");
    app.wait_until(&format!("{n} × {status} on {method} {route}"), Duration::from_secs(20), || {
        app.metric(&series) >= n
    });
}

fn attack_from_another_origin(app: &App) {
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let site = attacker_site();
    let b = Browser::start(&[]);
    b.goto(&format!("{site}/"));
    let out = b.run(ATTACK, json!([format!("{}/api/v1", app.base), format!("ws://{}/api/v1/ws", app.addr)]));
    // The requests were made, the page learned nothing and the socket never opened.
    assert_eq!(out["fetch_blob"], "sent", "{out}");
    assert_eq!(out["beacon_blob"], true, "{out}");
    assert_eq!(out["ws"]["opened"], false, "a foreign page opened the WebSocket: {out}");
    assert_eq!(out["ws"]["messages"], 0, "{out}");
    // Blob and text fetches, two beacons and the form on /look; one each on /pose, /stop, /ws.
    wait_refused(app, "POST", "/api/v1/look", 403, 5.0);
    wait_refused(app, "POST", "/api/v1/pose", 403, 1.0);
    wait_refused(app, "POST", "/api/v1/stop", 403, 1.0);
    wait_refused(app, "GET", "/api/v1/ws", 403, 1.0);
    assert!(!app.arm_commanded(), "a page of another origin moved the arm");
    assert_eq!(app.metric("gaze_looks_total"), 0.0);
    assert_eq!(app.core.ws_clients.load(std::sync::atomic::Ordering::SeqCst), 0);
}

#[test]
fn a_page_of_another_origin_cannot_move_the_arm_or_read_the_websocket() {
    attack_from_another_origin(&spawn_app());
}

#[test]
fn nor_with_a_token_configured() {
    // The token guards the motions already; the WebSocket (a read) is what the Origin
    // check adds.
    let mut opts = Options::default();
    opts.cfg.server.token = Some("s3cret-token".into());
    attack_from_another_origin(&spawn_with(opts));
}

#[test]
fn a_rebound_name_reaches_nothing() {
    let app = spawn_app();
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    // The attacker's name, resolving to the daemon: its page is now "same-origin" with it.
    let b = Browser::start(&["--host-resolver-rules=MAP rebind.test 127.0.0.1"]);
    let origin = format!("http://rebind.test:{}", app.addr.port());
    b.goto(&format!("{origin}/"));
    let out = b.run(
        r#"
        (async () => {
          const look = await fetch("/api/v1/look", { method: "POST", headers: { "content-type": "application/json" },
                                                     body: JSON.stringify({ instruction: "look at the clock" }) });
          const state = await fetch("/api/v1/state");
          const ws = await new Promise((resolve) => {
            const s = new WebSocket("ws://" + location.host + "/api/v1/ws");
            s.onopen = () => resolve("opened"); s.onclose = () => resolve("refused");
          });
          done({ look: look.status, state: state.status, body: await state.json(), ws, title: document.body.innerText });
        })();
        "#,
        Value::Null,
    );
    assert_eq!(out["look"], 421, "{out}");
    assert_eq!(out["state"], 421, "{out}");
    assert_eq!(out["body"]["error"]["code"], "host_not_allowed", "{out}");
    assert_eq!(out["ws"], "refused", "{out}");
    assert!(out["title"].as_str().unwrap().contains("host_not_allowed"), "not even the page: {out}");
    assert!(!app.arm_commanded());
}

/// Uses the control page as a person would: logs in where there is a token, looks, watches
/// the state arrive on the WebSocket, sees the thumbnail and the live stream.
fn use_the_control_page(app: &App, token: Option<&str>) {
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let b = Browser::start(&[]);
    b.goto(&format!("{}/", app.base));
    if let Some(t) = token {
        b.wait_for("the page to ask for the token", "document.getElementById('login').open", Duration::from_secs(20));
        b.type_into("#login-token", &format!("{t}\u{E007}"));
        b.wait_for("the login to close", "!document.getElementById('login').open", Duration::from_secs(20));
    }
    b.wait_for(
        "the WebSocket",
        "document.getElementById('st-daemon').dataset.socket === 'open'",
        Duration::from_secs(20),
    );
    b.wait_for(
        "state over the WebSocket",
        "document.getElementById('st-arm').textContent.includes('online')",
        Duration::from_secs(20),
    );
    b.type_into("#instruction", "find the mug\u{E007}");
    let result = b.wait_for(
        "the look's result",
        "(r => !r.hidden ? r.textContent : (e => e.hidden ? false : 'error: ' + e.textContent)(document.getElementById('ask-error')))(document.getElementById('result'))",
        Duration::from_secs(30),
    );
    assert!(result.as_str().unwrap().contains("find the mug"), "the look failed in the page: {result}");
    b.wait_for(
        "the thumbnail",
        "(i => i.complete && i.naturalWidth > 0)(document.getElementById('result-img'))",
        Duration::from_secs(20),
    );
    b.wait_for("the live stream", "document.getElementById('live').naturalWidth > 0", Duration::from_secs(20));
    assert!(app.arm_commanded(), "the page's look moved the arm");
    // Replies that are not a VLM look render as what they are (they broke the page before:
    // "Cannot read properties of undefined (reading 'length')").
    let found = |what: &str, expect: &str| {
        let js = format!(
            "(f => f.includes({expect:?}) ? f : (e => e.hidden ? false : 'error: ' + e.textContent)\
             (document.getElementById('ask-error')))(document.getElementById('r-found').textContent)"
        );
        let got = b.wait_for(what, &js, Duration::from_secs(30));
        assert!(!got.as_str().unwrap_or("").starts_with("error"), "{what}: {got}");
    };
    b.clear("#instruction");
    b.type_into("#instruction", "save this view as door\u{E007}");
    found("the preset saved", "saved");
    b.clear("#instruction");
    b.type_into("#instruction", "a little more to the left\u{E007}");
    found("the relative move", "turned");
}

#[test]
fn the_control_page_keeps_working() {
    use_the_control_page(&spawn_app(), None);
}

#[test]
fn the_control_page_keeps_working_with_protected_reads() {
    // A token protects the reads too (no `public_reads`).
    let mut opts = Options::default();
    opts.cfg.server.token = Some("a+b/c==token".into());
    let app = spawn_with(opts);
    use_the_control_page(&app, Some("a+b/c==token"));
    // Everything the page read went with the token (the browser's own /favicon.ico, an
    // unknown route, is the only 401).
    let t =
        String::from_utf8(app.get_with("/api/v1/metrics", &[("authorization", "Bearer a+b/c==token")]).body).unwrap();
    assert!(
        !t.lines().any(|l| l.starts_with("gaze_http_requests_total")
            && l.contains("status=\"401\"")
            && !l.contains("unmatched")),
        "{t}"
    );
}
