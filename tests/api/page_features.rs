//! The control page's features of issue 33, in a real browser (headless Chromium over
//! WebDriver, `browser.rs`), used as a person would (typing, clicking, tapping) and checked
//! against the daemon's state over the API: what the caption says after a restart and in
//! privacy mode, the privacy switch, a miss in the gallery, the login dialog against Esc,
//! one look per submit, the status during an outage, presets, watches, patrols, the events
//! feed, the room and the retraining state, the arrows, a tap on the picture, the Stop key,
//! fullscreen, the first-run guide, and on a phone (390×844) tap targets and contrast in
//! both themes. Screenshots of both sizes and both themes go to
//! `target/tmp/page-screenshots/` (`docs/img/page-{laptop,phone}-{dark,light}.png` are
//! copies of them).
//!
//! The daemon serves the page from `web/` (`server.web_dir`, the same files it compiles
//! in); `GAZE_TEST_WEB_DIR` points it at another folder (to check that a test fails with
//! an older page).

use std::path::PathBuf;
use std::time::Duration;

use serde_json::{json, Value};

use crate::browser::{Browser, ONE_BROWSER};
// Each test takes ONE_BROWSER before it starts its daemon: on the waiting lane's eight
// threads, daemons started early would render their cameras while waiting for the browser
// and take the cores from the computing lane.
use crate::support::*;

const ENTER: &str = "\u{E007}";
const ESCAPE: &str = "\u{E00C}";
/// Generous: the suite shares two cores with compilers and other tests.
const LONG: Duration = Duration::from_secs(60);

fn web_dir() -> PathBuf {
    std::env::var_os("GAZE_TEST_WEB_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/web")))
}

/// The test daemon's options, serving the page from `web/`.
fn options() -> Options {
    let mut o = Options::default();
    o.cfg.server.web_dir = Some(web_dir());
    o
}

fn screenshots() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("page-screenshots");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn open_page(app: &App, width: u32, height: u32) -> Browser {
    let b = Browser::start(&[]);
    b.viewport(width, height);
    b.goto(&format!("{}/", app.base));
    wait_connected(&b);
    b
}

/// Waits until the page is connected and shows the arm's reading.
fn wait_connected(b: &Browser) {
    b.wait_for("the WebSocket to open", "document.getElementById('st-daemon').dataset.socket === 'open'", LONG);
    b.wait_for("a joint reading", "document.getElementById('j1').textContent.endsWith('°')", LONG);
}

/// `document.getElementById(id)` in a script.
fn by_id(id: &str) -> String {
    format!("document.getElementById('{id}')")
}

fn shown(b: &Browser, id: &str) -> bool {
    b.run(&format!("done(!{}.hidden);", by_id(id)), Value::Null) == true
}

/// Types an instruction into the box and waits for its result (or its error).
fn ask(b: &Browser, instruction: &str) {
    b.clear("#instruction");
    b.type_into("#instruction", &format!("{instruction}{ENTER}"));
    b.wait_for(
        &format!("the result of {instruction:?}"),
        &format!(
            "{r}.textContent === {instruction:?} || !{e}.hidden",
            r = by_id("r-instruction"),
            e = by_id("ask-error")
        ),
        LONG,
    );
    assert!(!shown(b, "ask-error"), "{instruction:?} failed: {}", b.text("#ask-error"));
}

fn wait_idle(app: &App) {
    app.wait_until("the arm to rest", LONG, || {
        !app.core.arm.snapshot().moving && app.core.motion.waiting() == 0 && !app.core.motion.busy()
    });
}

fn no_console_errors(b: &Browser, when: &str) {
    let errors: Vec<String> =
        b.console_errors().into_iter().filter(|e| !e.contains("the server responded with a status of 4")).collect();
    assert!(errors.is_empty(), "console errors {when}: {errors:#?}");
}

// ------------------------------------------------------------------ broken items 2–7

#[test]
fn the_caption_goes_once_a_restart_homed_the_arm() {
    let models = tempfile::tempdir().unwrap();
    let opts = || {
        let mut o = options();
        o.cfg.model.dir = models.path().join("models");
        o
    };
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(opts());
    let addr = app.addr;
    let b = open_page(&app, 1280, 800);
    ask(&b, "find the mug");
    b.wait_for("the caption", &format!("!{}.hidden", by_id("overlay")), LONG);
    assert!(b.text("#ov-instruction").starts_with("find the mug"));

    app.stop().unwrap();
    b.wait_for("the banner", &format!("!{}.hidden", by_id("banner")), LONG);
    let mut o = opts();
    o.cfg.server.bind = addr.to_string();
    let app = spawn_with(o);
    b.wait_for("the banner to go", &format!("{}.hidden", by_id("banner")), LONG);
    wait_connected(&b);
    // The daemon kept the look, but the arm starts at home: the picture shows something else.
    let looks = app.get("/api/v1/looks").json();
    assert_eq!(looks["looks"][0]["instruction"], "find the mug", "{looks}");
    let commanded = app.core.arm.snapshot().commanded;
    assert_ne!(commanded.map(|c| json!(c)), Some(looks["looks"][0]["joints"]["commanded"].clone()));
    b.wait_for("the caption to go", &format!("{}.hidden", by_id("overlay")), LONG);
    // A new look brings it back.
    ask(&b, "find the clock");
    b.wait_for("the new caption", &format!("!{}.hidden", by_id("overlay")), LONG);
    assert!(b.text("#ov-instruction").starts_with("find the clock"));
}

#[test]
fn privacy_mode_is_shown_and_switched_on_the_page() {
    let mut opts = options();
    // Hours that never begin during the test (a minute's window twelve hours away).
    let (now, _) = gaze::service::views::local_time();
    let (start, end) = ((now + 720) % 1440, (now + 721) % 1440);
    let window = format!("{:02}:{:02}-{:02}:{:02}", start / 60, start % 60, end / 60, end % 60);
    opts.cfg.service.privacy_hours = vec![window.clone()];
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(opts);
    assert_eq!(app.get("/api/v1/privacy").json()["hours"], json!([window]));
    let b = open_page(&app, 1280, 800);
    ask(&b, "find the mug");
    b.wait_for("the caption", &format!("!{}.hidden", by_id("overlay")), LONG);
    assert_eq!(b.text("#st-camera"), "camera online");

    // Switched on elsewhere (a script, a chat, Home Assistant): the page says so.
    assert_eq!(app.post("/api/v1/privacy", &json!({ "on": true })).status, 200);
    b.wait_for(
        "the camera badge to stop saying online",
        &format!("!{}.textContent.includes('online')", by_id("st-camera")),
        LONG,
    );
    assert!(!b.run(&format!("done({}.classList.contains('ok'));", by_id("st-camera")), Value::Null).as_bool().unwrap());
    b.wait_for("the note over the picture", &format!("{}.dataset.kind === 'privacy'", by_id("live-note")), LONG);
    assert!(b.text("#live-note").contains("Privacy mode is on"), "{}", b.text("#live-note"));
    b.wait_for("the caption to go", &format!("{}.hidden", by_id("overlay")), LONG);
    assert_eq!(b.text("#st-privacy"), "privacy on");
    assert_eq!(b.run(&format!("done({}.getAttribute('aria-checked'));", by_id("privacy-toggle")), Value::Null), "true");

    // A look is refused in the daemon's words, with the switch beside them.
    let api = app.post("/api/v1/look", &json!({ "instruction": "find the clock" }));
    assert_eq!((api.status, api.code().as_str()), (423, "privacy_mode"));
    b.clear("#instruction");
    b.type_into("#instruction", &format!("find the clock{ENTER}"));
    b.wait_for("the refusal", &format!("!{}.hidden", by_id("ask-error")), LONG);
    assert_eq!(b.text("#ask-error"), api.json()["error"]["message"].as_str().unwrap());
    assert_eq!(b.run(&format!("done({}.dataset.code);", by_id("ask-error")), Value::Null), "privacy_mode");
    assert!(shown(&b, "ask-fix"));
    b.click("#ask-privacy-off");
    app.wait_until("privacy off", LONG, || app.get("/api/v1/privacy").json()["on"] == false);
    b.wait_for("the camera badge", &format!("{}.textContent === 'camera online'", by_id("st-camera")), LONG);
    b.wait_for("the note to go", &format!("{}.hidden", by_id("live-note")), LONG);
    assert!(!shown(&b, "ask-fix"));

    // And the switch itself, both ways.
    b.click("#privacy-toggle");
    app.wait_until("privacy on from the page", LONG, || app.get("/api/v1/privacy").json()["on"] == true);
    b.wait_for("the switch on", &format!("{}.getAttribute('aria-checked') === 'true'", by_id("privacy-toggle")), LONG);
    let since = app.get("/api/v1/privacy").json()["since"].as_f64().unwrap();
    assert!(since > 0.0);
    b.wait_for("the state's time", &format!("{}.textContent.startsWith('since ')", by_id("privacy-state")), LONG);
    assert_eq!(b.text("#privacy-hours"), format!("Privacy hours: {window} (the daemon's local time)"));
    b.click("#privacy-toggle");
    app.wait_until("privacy off from the page", LONG, || app.get("/api/v1/privacy").json()["on"] == false);
    b.wait_for(
        "the switch off",
        &format!("{}.getAttribute('aria-checked') === 'false'", by_id("privacy-toggle")),
        LONG,
    );
    no_console_errors(&b, "switching privacy mode");
}

#[test]
fn a_miss_in_the_gallery_is_marked_in_full() {
    let app = spawn_with(options());
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 200);
    // The double confirms every view; SPNPB reports misses. A miss as the daemon keeps it:
    // the look's own record, not found, with a long instruction.
    let hit = app.get("/api/v1/looks").json()["looks"][0].clone();
    let mut miss: gaze::service::motion::looks::LookRecord = serde_json::from_value(hit.clone()).unwrap();
    miss.id += 1;
    miss.found = false;
    miss.confidence = 0.12;
    miss.instruction = "find the tissue box behind the headphones on the far side of the desk".into();
    miss.snapshot_url = format!("/api/v1/looks/{}/snapshot.jpg", miss.id);
    let jpeg = app.get(hit["snapshot_url"].as_str().unwrap()).body;
    app.core.looks.record(miss.clone(), jpeg.into());
    assert_eq!(app.get("/api/v1/looks").json()["looks"][0]["found"], false);

    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let b = Browser::start(&[]);
    for (w, h) in [(390, 844), (1280, 800)] {
        b.viewport(w, h);
        b.goto(&format!("{}/", app.base));
        wait_connected(&b);
        b.wait_for("the gallery", "document.querySelectorAll('#gallery .card').length === 2", LONG);
        let marks = b.run(
            r#"done([...document.querySelectorAll('#gallery .card')].map(c => {
                 const cr = c.getBoundingClientRect();
                 const m = [...c.querySelectorAll('*')].find(e => e.children.length === 0 && e.textContent.trim() === 'not seen');
                 if (!m) return { look: c.dataset.look, mark: null };
                 const r = m.getBoundingClientRect(), s = getComputedStyle(m);
                 return { look: c.dataset.look, mark: {
                   whole: m.scrollWidth <= m.clientWidth + 0.5 || s.display === 'inline',
                   inside: r.left >= cr.left - 0.5 && r.right <= cr.right + 0.5 && r.top >= cr.top - 0.5 && r.bottom <= cr.bottom + 0.5,
                   visible: r.width > 0 && r.height > 0 && s.visibility === 'visible' && s.display !== 'none',
                 } };
               }));"#,
            Value::Null,
        );
        let marks = marks.as_array().unwrap();
        let of = |id: u64| {
            marks.iter().find(|m| m["look"].as_str() == Some(id.to_string().as_str())).unwrap()["mark"].clone()
        };
        assert_eq!(of(hit["id"].as_u64().unwrap()), Value::Null, "a hit marked as a miss at {w}×{h}: {marks:?}");
        let m = of(miss.id);
        assert_eq!(
            m,
            json!({ "whole": true, "inside": true, "visible": true }),
            "the miss's mark at {w}×{h} is not shown in full: {marks:?}"
        );
    }
}

#[test]
fn esc_leaves_the_login_dialog_open() {
    let mut opts = options();
    opts.cfg.server.token = Some("s3cret-token".into());
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(opts);
    let b = Browser::start(&[]);
    b.goto(&format!("{}/", app.base));
    b.wait_for("the page to ask for the token", &format!("{}.open", by_id("login")), LONG);
    b.wait_for("the focus in the field", "document.activeElement && document.activeElement.id === 'login-token'", LONG);
    for i in 0..3 {
        b.key(ESCAPE);
        std::thread::sleep(Duration::from_millis(300));
        let open = b.run(&format!("done({}.open);", by_id("login")), Value::Null);
        assert_eq!(open, true, "Esc number {} closed the login dialog", i + 1);
    }
    // It still logs in.
    b.click("#login-token");
    b.type_into("#login-token", &format!("s3cret-token{ENTER}"));
    b.wait_for("the login to close", &format!("!{}.open", by_id("login")), LONG);
    wait_connected(&b);
}

fn look_requests(app: &App) -> f64 {
    let t = String::from_utf8(app.get("/api/v1/metrics").body).unwrap();
    t.lines()
        .filter(|l| l.starts_with("gaze_http_requests_total{method=\"POST\",route=\"/api/v1/look\""))
        .map(|l| l.rsplit(' ').next().unwrap().parse::<f64>().unwrap())
        .sum()
}

#[test]
fn three_enters_ask_once() {
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(options());
    let b = open_page(&app, 1280, 800);
    b.type_into("#instruction", &format!("find the mug{ENTER}{ENTER}{ENTER}"));
    b.wait_for("the result", &format!("{}.textContent === 'find the mug'", by_id("r-instruction")), LONG);
    b.wait_for("the page to take instructions again", &format!("!{}.disabled", by_id("look")), LONG);
    wait_idle(&app);
    assert_eq!(look_requests(&app), 1.0, "the page sent more than one look");
    assert_eq!(app.get("/api/v1/looks").json()["looks"].as_array().unwrap().len(), 1);
    // Then the next one goes.
    ask(&b, "find the clock");
    assert_eq!(look_requests(&app), 2.0);
}

#[test]
fn an_outage_marks_the_status_unknown_and_the_picture_stale() {
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(options());
    let addr = app.addr;
    let b = open_page(&app, 1280, 800);
    b.wait_for("the live stream", &format!("{}.naturalWidth > 0", by_id("live")), LONG);
    b.wait_for("arm online", &format!("{}.textContent === 'arm online'", by_id("st-arm")), LONG);
    assert_eq!(b.text("#st-camera"), "camera online");

    // The daemon gone: nothing says "online" and the frozen picture is marked.
    app.stop().unwrap();
    b.wait_for(
        "the badges to stop saying online",
        &format!(
            "!{a}.textContent.includes('online') && !{c}.textContent.includes('online') && !{a}.classList.contains('ok')",
            a = by_id("st-arm"),
            c = by_id("st-camera")
        ),
        LONG,
    );
    b.wait_for("the stale mark", &format!("{}.dataset.kind === 'stale'", by_id("live-note")), LONG);
    assert!(b.text("#live-note").starts_with("Stale picture"), "{}", b.text("#live-note"));
    assert_eq!(b.run(&format!("done({}.dataset.stale);", by_id("live-box")), Value::Null), "true");

    // Back: online again, no mark.
    let mut o = options();
    o.cfg.server.bind = addr.to_string();
    let app = spawn_with(o);
    wait_connected(&b);
    b.wait_for("arm online again", &format!("{}.textContent === 'arm online'", by_id("st-arm")), LONG);
    b.wait_for("the mark to go", &format!("{}.hidden", by_id("live-note")), LONG);

    // The camera alone offline: the picture is stale too.
    app.camera_offline.store(true, std::sync::atomic::Ordering::SeqCst);
    app.wait_until("the camera offline", LONG, || {
        app.get("/api/v1/state").json()["camera"]["status"]["online"] == false
    });
    b.wait_for("the camera badge", &format!("{}.textContent === 'camera offline'", by_id("st-camera")), LONG);
    b.wait_for("the stale mark", &format!("{}.dataset.kind === 'stale'", by_id("live-note")), LONG);
    app.camera_offline.store(false, std::sync::atomic::Ordering::SeqCst);
    b.wait_for("the mark to go", &format!("{}.hidden", by_id("live-note")), LONG);
}

// ------------------------------------------------------------------ presets, watches, patrols

fn presets(app: &App) -> Vec<Value> {
    app.get("/api/v1/presets").json()["presets"].as_array().unwrap().clone()
}

#[test]
fn presets_are_saved_used_renamed_and_deleted_on_the_page() {
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(options());
    // On a phone.
    let b = open_page(&app, 390, 844);
    b.wait_for("no presets", &format!("!{}.hidden", by_id("presets-empty")), LONG);
    ask(&b, "find the mug");
    wait_idle(&app);
    b.type_into("#preset-name", &format!("desk{ENTER}"));
    app.wait_until("the preset saved", LONG, || presets(&app).len() == 1);
    let desk = presets(&app)[0].clone();
    assert_eq!(desk["name"], "desk");
    assert_eq!(json!(app.core.arm.snapshot().commanded.unwrap()), desk["commanded"]);
    b.wait_for(
        "the preset's thumbnail",
        "(i => i && i.complete && i.naturalWidth > 0)(document.querySelector('[data-preset=\"desk\"] img'))",
        LONG,
    );
    let meta = b.text("[data-preset=\"desk\"] .meta");
    // Rounded as JavaScript's Math.round does.
    let expected: Vec<String> = desk["commanded"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| format!("{}", (x.as_f64().unwrap() + 0.5).floor() as i64))
        .collect();
    assert_eq!(meta, format!("{}°", expected.join(" ")));

    // Elsewhere, then back to it.
    ask(&b, "find the clock");
    wait_idle(&app);
    b.click("button[aria-label=\"go to desk\"]");
    app.wait_until("the arm at the preset", LONG, || {
        app.core.arm.snapshot().commanded.map(|c| json!(c)) == Some(desk["commanded"].clone())
    });
    b.wait_for("the preset's result", &format!("{}.textContent.includes('desk')", by_id("result")), LONG);

    // Renamed.
    b.click("button[aria-label=\"rename desk\"]");
    b.clear("[data-preset=\"desk\"] form.rename input");
    b.type_into("[data-preset=\"desk\"] form.rename input", &format!("front desk{ENTER}"));
    app.wait_until("the rename", LONG, || {
        presets(&app).iter().map(|p| p["name"].clone()).collect::<Vec<_>>() == ["front desk"]
    });
    b.wait_for("the renamed tile", "document.querySelector('[data-preset=\"front desk\"]') !== null", LONG);

    // Deleted, after a second click.
    b.click("button[aria-label=\"delete front desk\"]");
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(presets(&app).len(), 1, "one click deleted the preset");
    b.click("button[aria-label=\"delete front desk\"]");
    app.wait_until("the deletion", LONG, || presets(&app).is_empty());
    b.wait_for("no presets again", &format!("!{}.hidden", by_id("presets-empty")), LONG);

    // A refusal in the daemon's words.
    let api = app.post("/api/v1/presets", &json!({ "name": "a/b" }));
    assert_eq!(api.status, 422);
    b.type_into("#preset-name", &format!("a/b{ENTER}"));
    b.wait_for("the refusal", &format!("!{}.hidden", by_id("preset-error")), LONG);
    assert_eq!(b.text("#preset-error"), api.json()["error"]["message"].as_str().unwrap());
}

fn watches(app: &App) -> Vec<Value> {
    app.get("/api/v1/watches").json()["watches"].as_array().unwrap().clone()
}

#[test]
fn watches_are_made_listed_fired_and_deleted_on_the_page() {
    let mut opts = options();
    opts.cfg.sim.scene = "advanced".into();
    opts.cfg.sim.env = "E0".into();
    opts.cfg.service.watch_pause_s = 2.0;
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(opts);
    let set_env = |env: &str| assert_eq!(app.post("/api/v1/sim/state", &json!({ "env": env })).status, 200);
    let b = open_page(&app, 1280, 800);
    ask(&b, "find the person");
    wait_idle(&app);
    b.type_into("#preset-name", &format!("seat{ENTER}"));
    app.wait_until("the preset saved", LONG, || presets(&app).len() == 1);
    set_env("E1"); // nobody at the desk

    // From a sentence in the box.
    b.clear("#instruction");
    b.type_into("#instruction", &format!("tell me when someone is at the door{ENTER}"));
    b.wait_for(
        "the watch started",
        &format!("{}.textContent.startsWith('watching') || !{}.hidden", by_id("r-found"), by_id("ask-error")),
        LONG,
    );
    assert!(b.text("#r-found").starts_with("watching"), "{} {}", b.text("#result"), b.text("#ask-error"));
    let w = watches(&app);
    assert_eq!(w.len(), 1);
    assert_eq!(w[0]["condition"], "someone is at the door");
    let first = w[0]["id"].as_u64().unwrap();
    b.wait_for("the watch listed", &format!("document.querySelector('[data-watch=\"{first}\"]') !== null"), LONG);
    assert!(b.text(&format!("[data-watch=\"{first}\"]")).contains("someone is at the door"));
    b.click(&format!("button[aria-label=\"delete watch {first}\"]"));
    b.click(&format!("button[aria-label=\"delete watch {first}\"]"));
    app.wait_until("the watch deleted", LONG, || {
        watches(&app).iter().all(|w| w["id"] != first || w["status"] != "active")
    });

    // From the form: every 2 s at the preset.
    b.type_into("#watch-condition", "a person at the desk");
    b.type_into("#watch-where", "seat");
    b.type_into("#watch-every", &format!("2{ENTER}"));
    app.wait_until("the watch made", LONG, || watches(&app).iter().any(|w| w["condition"] == "a person at the desk"));
    let id = watches(&app).iter().find(|w| w["condition"] == "a person at the desk").unwrap()["id"].as_u64().unwrap();
    let watch = || watches(&app).into_iter().find(|w| w["id"] == id).unwrap();
    assert_eq!(watch()["every_s"], 2.0);
    assert_eq!(watch()["instruction"], "seat");
    let item = format!("[data-watch=\"{id}\"]");
    b.wait_for("the watch listed", &format!("document.querySelector('{item}') !== null"), LONG);
    app.wait_until("the calibration", LONG, || watch()["threshold"].is_number());
    b.wait_for(
        "the page to show it watching",
        &format!("document.querySelector('{item} .state').textContent.startsWith('watching')"),
        LONG,
    );

    set_env("E0"); // someone sits down
    app.wait_until("the watch to fire", LONG, || watch()["fires"] == 1);
    b.wait_for(
        "the fired frame",
        &format!("(i => i && i.complete && i.naturalWidth > 0)(document.querySelector('{item} img'))"),
        LONG,
    );
    b.wait_for("the count", &format!("document.querySelector('{item} .state').textContent.includes('fired 1×')"), LONG);
    b.wait_for(
        "the firing in the feed",
        "document.querySelector('#events li[data-type=\"watch_fired\"]') !== null",
        LONG,
    );
    assert!(b.text("#events li[data-type=\"watch_fired\"]").contains("a person at the desk"));

    b.click(&format!("button[aria-label=\"delete watch {id}\"]"));
    b.click(&format!("button[aria-label=\"delete watch {id}\"]"));
    app.wait_until("the watch deleted", LONG, || {
        watches(&app).iter().all(|w| w["id"] != id || w["status"] != "active")
    });
    b.wait_for(
        "the watch gone from the page",
        &format!("(e => !e || e.dataset.status !== 'active')(document.querySelector('{item}'))"),
        LONG,
    );
    no_console_errors(&b, "watching");
}

fn patrols(app: &App) -> Vec<Value> {
    app.get("/api/v1/patrols").json()["patrols"].as_array().unwrap().clone()
}

#[test]
fn patrols_are_made_run_and_their_snapshots_shown_on_the_page() {
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(options());
    for (look, name) in [("find the mug", "desk"), ("find the clock", "shelf")] {
        assert_eq!(app.post("/api/v1/look", &json!({ "instruction": look })).status, 200);
        assert_eq!(app.post("/api/v1/presets", &json!({ "name": name })).status, 201);
    }
    let b = open_page(&app, 1280, 800);
    b.wait_for("no patrols", &format!("!{}.hidden", by_id("patrols-empty")), LONG);

    // A bad time: the daemon's message.
    let bad = app.post("/api/v1/patrols", &json!({ "name": "bad", "stops": ["desk"], "at": ["25:00"] }));
    assert_eq!(bad.status, 422);
    b.type_into("#patrol-name", "bad");
    b.type_into("#patrol-stops", "desk");
    b.type_into("#patrol-at", &format!("25:00{ENTER}"));
    b.wait_for("the refusal", &format!("!{}.hidden", by_id("patrol-error")), LONG);
    assert_eq!(b.text("#patrol-error"), bad.json()["error"]["message"].as_str().unwrap());
    for f in ["#patrol-name", "#patrol-stops", "#patrol-at"] {
        b.clear(f);
    }

    // With a schedule: every 30 minutes and at two times of day.
    b.type_into("#patrol-name", "round");
    b.type_into("#patrol-stops", "desk, shelf");
    b.type_into("#patrol-every", "30");
    b.type_into("#patrol-at", "08:00, 18:30");
    b.type_into("#patrol-dwell", &format!("1{ENTER}"));
    app.wait_until("the patrol made", LONG, || patrols(&app).len() == 1);
    let p = patrols(&app)[0].clone();
    assert_eq!(
        (p["name"].clone(), p["stops"].clone(), p["dwell_s"].clone(), p["every_min"].clone(), p["at"].clone()),
        (json!("round"), json!(["desk", "shelf"]), json!(1.0), json!(30.0), json!(["08:00", "18:30"])),
        "{p}"
    );
    let item = "[data-patrol=\"round\"]";
    b.wait_for("the patrol listed", &format!("document.querySelector('{item}') !== null"), LONG);
    let listed = b.text(item);
    assert!(
        listed.contains("desk → shelf") && listed.contains("every 30 min") && listed.contains("at 08:00, 18:30"),
        "{listed}"
    );

    b.click("button[aria-label=\"run round now\"]");
    app.wait_until("the run", LONG, || {
        let p = &patrols(&app)[0];
        p["runs"] == 1 && p["state"] == "idle"
    });
    let last = patrols(&app)[0]["last_result"].as_str().unwrap().to_string();
    b.wait_for(
        "the run on the page",
        &format!("document.querySelector('{item}').dataset.state === 'idle' && document.querySelector('{item}').textContent.includes({last:?})"),
        LONG,
    );
    b.wait_for(
        "the run in the feed",
        "document.querySelector('#events li[data-type=\"patrol_finished\"]') !== null",
        LONG,
    );

    b.click("button[aria-label=\"snapshots of round\"]");
    let shots = app.get("/api/v1/patrols/round/snapshots").json()["snapshots"].clone();
    let ids: Vec<String> = shots.as_array().unwrap().iter().map(|s| s["id"].to_string()).collect();
    assert_eq!(ids.len(), 2, "{shots}");
    b.wait_for(
        "the snapshots",
        &format!("document.querySelectorAll('#patrol-shots .card').length === {}", ids.len()),
        LONG,
    );
    let shown: Vec<String> = b
        .run("done([...document.querySelectorAll('#patrol-shots .card')].map(c => c.dataset.shot));", Value::Null)
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    assert_eq!(shown, ids, "the page shows other snapshots than the daemon's");
    b.wait_for(
        "the snapshots' images",
        "[...document.querySelectorAll('#patrol-shots img')].every(i => i.complete && i.naturalWidth > 0)",
        LONG,
    );

    b.click("button[aria-label=\"delete patrol round\"]");
    b.click("button[aria-label=\"delete patrol round\"]");
    app.wait_until("the patrol deleted", LONG, || patrols(&app).is_empty());
    b.wait_for("no patrols again", &format!("!{}.hidden", by_id("patrols-empty")), LONG);
    no_console_errors(&b, "patrolling");
}

// ------------------------------------------------------------------ events, room, retraining

#[test]
fn the_events_feed_the_room_and_the_retraining_follow_the_daemon() {
    let mut opts = options();
    opts.brain = Some(Box::new(|world, cfg| {
        let mut b = DoubleBrain::new(kinematic_planner(world, cfg));
        b.update_threshold = 5;
        b
    }));
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(opts);
    let b = open_page(&app, 1280, 800);
    b.wait_for("an empty feed", &format!("!{}.hidden", by_id("events-empty")), LONG);

    // A refusal from another interface, with its code.
    let r = app.post("/api/v1/look", &json!({ "instruction": "find the unicorn" }));
    assert_eq!(r.status, 422);
    let code = r.code();
    b.wait_for(
        "the refusal in the feed",
        "document.querySelector('#events li[data-type=\"operation_refused\"]') !== null",
        LONG,
    );
    let line = b.text("#events li[data-type=\"operation_refused\"]");
    assert!(
        line.contains(&format!("({code})")) && line.contains(r.json()["error"]["message"].as_str().unwrap()),
        "{line}"
    );

    // Privacy switched by a script.
    assert_eq!(app.post("/api/v1/privacy", &json!({ "on": true })).status, 200);
    b.wait_for(
        "privacy in the feed",
        "document.querySelector('#events li[data-type=\"privacy_changed\"]') !== null",
        LONG,
    );
    assert_eq!(app.post("/api/v1/privacy", &json!({ "on": false })).status, 200);

    // The room as the daemon sees it, after enough samples for its updates.
    let r = app.post("/api/v1/explore", &json!({ "seconds": 6 }));
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let done = app.wait_job(r.json()["job"].as_u64().unwrap(), Duration::from_secs(120));
    assert_eq!(done["status"], "done", "{done}");
    // (Updates may still come in: the page must catch up with the daemon's latest.)
    let f = |v: &Value| v.as_f64().map(|x| format!("{x:.2}"));
    let start = std::time::Instant::now();
    let (page_room, room) = loop {
        let room = app.get("/api/v1/state").json()["brain"]["room"].clone();
        let page_room = b.run(
            "done(['room-trial', 'room-fit', 'room-best'].map(id => document.getElementById(id).textContent));",
            Value::Null,
        );
        let fit_ok = f(&room["familiarity"]).is_none_or(|fit| page_room[1].as_str().unwrap().starts_with(&fit));
        if fit_ok && page_room[0] == room["trial"].as_str().unwrap_or("–") {
            break (page_room, room);
        }
        assert!(start.elapsed() < LONG, "the page shows the room as {page_room}, the daemon as {room}");
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(room["familiarity"].is_number(), "the daemon has no familiarity to show: {room}");
    eprintln!("the room: page {page_room}, daemon {room}");

    // A retraining from the page: the double cannot train one, and the page says what the
    // daemon says.
    b.click("#retrain-now");
    app.wait_until("the retraining to fail", LONG, || {
        app.get("/api/v1/models").json()["retrain"]["last_error"].is_string()
    });
    let err = app.get("/api/v1/models").json()["retrain"]["last_error"].as_str().unwrap().to_string();
    b.wait_for(
        "the retraining's error",
        &format!("{}.textContent === {:?}", by_id("retrain-error"), format!("last error: {err}")),
        LONG,
    );
    b.wait_for(
        "the retraining in the feed",
        "document.querySelector('#events li[data-type=\"retrain_started\"]') !== null",
        LONG,
    );
    assert_eq!(b.run(&format!("done({}.dataset.state);", by_id("retrain")), Value::Null), "idle");
    no_console_errors(&b, "following events");
}

// ------------------------------------------------------------------ moving in the picture

fn last_look(app: &App) -> Value {
    app.get("/api/v1/looks").json()["looks"][0].clone()
}

#[test]
fn arrows_a_tap_on_the_picture_the_stop_key_and_fullscreen() {
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(options());
    // A phone: taps.
    let b = open_page(&app, 390, 844);
    assert!(!shown(&b, "guide"), "the first-run guide with a model active");
    ask(&b, "find the mug");
    wait_idle(&app);
    let before = app.core.arm.snapshot().commanded.unwrap();

    // The arrow button: a relative move, as the daemon resolves "left".
    b.click("#turn-left");
    b.wait_for("the turn", &format!("{}.textContent === 'left'", by_id("r-instruction")), LONG);
    wait_idle(&app);
    let l = last_look(&app);
    assert_eq!(l["instruction"], "left", "{l}");
    let after = app.core.arm.snapshot().commanded.unwrap();
    assert_ne!(before, after, "the arm did not turn");
    let recorded: Vec<f64> = l["joints"]["commanded"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert!(
        after.iter().zip(&recorded).all(|(a, b)| (a - b).abs() < 1e-6),
        "{after:?} against the look's {recorded:?}"
    );

    // The arrow key, outside a field.
    b.run("document.activeElement.blur(); done(true);", Value::Null);
    b.key("\u{E014}"); // ArrowRight
    b.wait_for("the key's turn", &format!("{}.textContent === 'right'", by_id("r-instruction")), LONG);
    wait_idle(&app);
    assert_eq!(last_look(&app)["instruction"], "right");

    // A tap on an object off the centre turns the view so that it comes to the centre: the
    // point as angles through the camera's field of view (`GET /state`'s `hfov_deg`).
    let centroids = |app: &App| -> Vec<(String, f64, f64, usize)> {
        let shot = app.core.camera.latest().expect("a frame");
        let sim = shot.frame.sim.clone().expect("a simulated frame");
        let (w, n) = (sim.width as usize, sim.objects.len());
        let mut acc = vec![(0.0f64, 0.0f64, 0usize); n + 1];
        for (i, &id) in sim.ids.iter().enumerate() {
            let a = &mut acc[id as usize];
            (a.0, a.1, a.2) = (a.0 + (i % w) as f64 + 0.5, a.1 + (i / w) as f64 + 0.5, a.2 + 1);
        }
        (0..n)
            .filter(|&k| acc[k + 1].2 > 0)
            .map(|k| {
                let a = acc[k + 1];
                (sim.objects[k].clone(), a.0 / a.2 as f64, a.1 / a.2 as f64, a.2)
            })
            .collect()
    };
    let (w, h) = app.core.camera.latest().unwrap().frame.image.dimensions();
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let off = |x: f64, y: f64| (x - cx).hypot(y - cy);
    let seen = centroids(&app);
    let (name, px, py, _) = seen
        .iter()
        .filter(|c| {
            c.3 >= 100
                && off(c.1, c.2) > 30.0
                && c.1 > 10.0
                && c.1 < w as f64 - 10.0
                && c.2 > 10.0
                && c.2 < h as f64 - 10.0
        })
        .max_by(|a, b| off(a.1, a.2).total_cmp(&off(b.1, b.2)))
        .unwrap_or_else(|| panic!("no object off the centre to tap: {seen:?}"))
        .clone();
    assert_eq!(app.get("/api/v1/state").json()["camera"]["hfov_deg"], 60.0);
    b.run(&format!("{}.scrollIntoView({{ block: 'center' }}); done(true);", by_id("live")), Value::Null);
    let r = b.run(
        &format!("const r = {}.getBoundingClientRect(); done([r.left, r.top, r.width, r.height]);", by_id("live")),
        Value::Null,
    );
    let r: Vec<f64> = r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let scale = (r[2] / w as f64).min(r[3] / h as f64);
    let (x0, y0) = (r[0] + (r[2] - w as f64 * scale) / 2.0, r[1] + (r[3] - h as f64 * scale) / 2.0);
    let looks_before = app.get("/api/v1/looks").json()["looks"].as_array().unwrap().len();
    b.click_at(x0 + px * scale, y0 + py * scale, "touch");
    b.wait_for("the tap's turn", &format!("{}.textContent.startsWith('turn ')", by_id("r-instruction")), LONG);
    wait_idle(&app);
    let l = last_look(&app);
    assert!(l["instruction"].as_str().unwrap().starts_with("turn "), "{l}");
    assert!(app.get("/api/v1/looks").json()["looks"].as_array().unwrap().len() > looks_before);
    assert!(b.text("#move-msg").starts_with("towards the point: "), "{}", b.text("#move-msg"));
    let after = centroids(&app);
    let now = after.iter().find(|c| c.0 == name).unwrap_or_else(|| panic!("{name} left the picture: {after:?}"));
    assert!(
        off(now.1, now.2) < 0.4 * off(px, py) && off(now.1, now.2) < 20.0,
        "{name} at ({px:.0}, {py:.0}) before the tap, at ({:.0}, {:.0}) after it ({w}×{h}; {l})",
        now.1,
        now.2
    );

    // The Stop key ends an exploration.
    let r = app.post("/api/v1/explore", &json!({ "seconds": 60 }));
    assert_eq!(r.status, 202);
    app.wait_until("the exploration", LONG, || app.get("/api/v1/state").json()["motion"]["exploring"] == true);
    b.run("document.activeElement.blur(); done(true);", Value::Null);
    b.key("s");
    app.wait_until("the stop", LONG, || app.get("/api/v1/state").json()["motion"]["exploring"] == false);
    assert_eq!(app.metric("gaze_http_requests_total{method=\"POST\",route=\"/api/v1/stop\",status=\"200\"}"), 1.0);
    b.wait_for("the stop on the page", &format!("{}.textContent.startsWith('stopped')", by_id("arm-msg")), LONG);

    // Fullscreen for the live view, and back.
    b.click("#fullscreen");
    b.wait_for("fullscreen", "document.fullscreenElement && document.fullscreenElement.id === 'live-box'", LONG);
    b.click("#fullscreen");
    b.wait_for("fullscreen to end", "document.fullscreenElement === null", LONG);
    no_console_errors(&b, "moving in the picture");
}

#[test]
fn the_first_run_guide_shows_while_no_model_is_active() {
    let mut opts = options();
    opts.brain = Some(Box::new(|world, cfg| DoubleBrain::new(kinematic_planner(world, cfg)).without_model()));
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(opts);
    assert!(app.get("/api/v1/state").json()["brain"]["model"].is_null());
    let b = open_page(&app, 390, 844);
    b.wait_for("the guide", &format!("!{}.hidden", by_id("guide")), LONG);
    assert!(b.text("#guide").contains("no model is active"));
    // It comes first on a phone.
    let top = b.run(
        "done([...document.querySelectorAll('main > section, main .col > section')].filter(s => !s.hidden)[0].id);",
        Value::Null,
    );
    assert_eq!(top, "guide");
    // A look says why not, in the daemon's words.
    let api = app.post("/api/v1/look", &json!({ "instruction": "find the mug" }));
    assert_eq!(api.code(), "no_model");
    b.type_into("#instruction", &format!("find the mug{ENTER}"));
    b.wait_for("the refusal", &format!("!{}.hidden", by_id("ask-error")), LONG);
    assert_eq!(b.text("#ask-error"), api.json()["error"]["message"].as_str().unwrap());
}

// ------------------------------------------------------------------ the phone, both themes

/// Every control's size and every text's contrast, as the browser lays them out.
const MEASURE: &str = r#"
const parse = (c) => { const m = c.match(/rgba?\(([^)]+)\)/); if (!m) return [0, 0, 0, 0];
  const p = m[1].split(/[ ,\/]+/).filter(Boolean).map(Number); return [p[0], p[1], p[2], p.length > 3 ? p[3] : 1]; };
const over = (top, bottom) => { const a = top[3]; return [0, 1, 2].map(i => top[i] * a + bottom[i] * (1 - a)).concat([1]); };
const lum = (c) => { const f = (v) => { v /= 255; return v <= 0.03928 ? v / 12.92 : Math.pow((v + 0.055) / 1.055, 2.4); };
  return 0.2126 * f(c[0]) + 0.7152 * f(c[1]) + 0.0722 * f(c[2]); };
const ratio = (a, b) => { const x = lum(a), y = lum(b); return (Math.max(x, y) + 0.05) / (Math.min(x, y) + 0.05); };
const bgOf = (el) => { const layers = []; for (let e = el; e; e = e.parentElement) {
    const c = parse(getComputedStyle(e).backgroundColor); if (c[3] > 0) { layers.push(c); if (c[3] >= 1) break; } }
  let bg = [255, 255, 255, 1]; if (!layers.length || layers[layers.length - 1][3] < 1) layers.push(bg);
  bg = layers.pop(); while (layers.length) bg = over(layers.pop(), bg); return bg; };
const visible = (e) => { const r = e.getBoundingClientRect(); const s = getComputedStyle(e);
  return r.width > 0 && r.height > 0 && s.visibility === 'visible' && !e.closest('[hidden], dialog:not([open]), .sr-only'); };
const name = (e) => e.id ? '#' + e.id : e.tagName.toLowerCase() + (e.className ? '.' + String(e.className).split(' ').join('.') : '') + ' ' + (e.getAttribute('aria-label') || e.textContent.trim().slice(0, 30));
const small = [], low = [], borders = [], controls = [];
for (const e of document.querySelectorAll('button, select, input:not([type=checkbox]):not([type=hidden]), a.card, a.thumb, label:has(> input[type=checkbox])')) {
  if (!visible(e)) continue;
  const r = e.getBoundingClientRect(); controls.push(name(e));
  if (r.width < 43.5 || r.height < 43.5) small.push(`${name(e)}: ${r.width.toFixed(1)}×${r.height.toFixed(1)}`);
}
let texts = 0;
for (const e of document.querySelectorAll('body *')) {
  if (!visible(e) || ['SCRIPT', 'STYLE', 'CANVAS', 'OPTION', 'DATALIST', 'SVG'].includes(e.tagName.toUpperCase())) continue;
  if (e.closest('button:disabled')) continue;
  const own = [...e.childNodes].some(n => n.nodeType === 3 && n.textContent.trim());
  if (!own) continue;
  texts++;
  const s = getComputedStyle(e), bg = bgOf(e), fg = over(parse(s.color), bg);
  const q = ratio(fg, bg);
  if (q < 4.5) low.push(`${name(e)}: ${q.toFixed(2)} (${s.color} on rgb(${bg.slice(0, 3).join(',')}))`);
}
for (const e of document.querySelectorAll('input[placeholder]')) {
  if (!visible(e) || e.value) continue;
  texts++;
  const bg = bgOf(e), fg = over(parse(getComputedStyle(e, '::placeholder').color), bg);
  const q = ratio(fg, bg);
  if (q < 4.5) low.push(`placeholder of ${name(e)}: ${q.toFixed(2)}`);
}
for (const e of document.querySelectorAll('input:not([type=checkbox]), select')) {
  if (!visible(e)) continue;
  const around = bgOf(e.parentElement), b = over(parse(getComputedStyle(e).borderTopColor), around);
  const q = Math.max(ratio(b, around), ratio(b, bgOf(e)));
  if (q < 3) borders.push(`${name(e)}: ${q.toFixed(2)}`);
}
done({ controls: controls.length, texts, small, low, borders,
       light: matchMedia('(prefers-color-scheme: light)').matches, body: bgOf(document.body) });
"#;

#[test]
fn on_a_phone_every_control_is_a_thumbs_target_and_every_text_readable_in_both_themes() {
    let mut opts = options();
    // Trained rooms for the PB map of the screenshots.
    opts.brain = Some(Box::new(|world, cfg| {
        DoubleBrain::new(kinematic_planner(world, cfg)).with_trained(crate::page::three_rooms())
    }));
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(opts);
    // Something of each panel to measure: a look, a preset, a watch, a patrol.
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 200);
    assert_eq!(app.post("/api/v1/presets", &json!({ "name": "desk" })).status, 201);
    let w = app.post("/api/v1/watches", &json!({ "instruction": "desk", "condition": "the mug", "every_s": 30 }));
    assert_eq!(w.status, 201);
    assert_eq!(app.post("/api/v1/patrols", &json!({ "name": "round", "stops": ["desk"] })).status, 201);
    let b = Browser::start(&[]);
    for (theme, light) in [("dark", false), ("light", true)] {
        b.color_scheme(theme);
        for (size, w, h) in [("phone", 390, 844), ("laptop", 1280, 800)] {
            b.viewport(w, h);
            b.goto(&format!("{}/", app.base));
            wait_connected(&b);
            // (The watch's checks go to its preset, which the gallery lists too.)
            b.wait_for("the gallery", "document.querySelectorAll('#gallery .card').length >= 1", LONG);
            b.wait_for("the presets", "document.querySelectorAll('#presets .tile').length === 1", LONG);
            b.wait_for("the watches", "document.querySelectorAll('#watches li').length === 1", LONG);
            b.wait_for("the patrols", "document.querySelectorAll('#patrols li').length === 1", LONG);
            b.wait_for("the live stream", &format!("{}.naturalWidth > 0", by_id("live")), LONG);
            b.wait_for("the PB map", "document.getElementById('pbmap').dataset.trained === '3'", LONG);
            // An error and a result on screen too.
            b.type_into("#instruction", &format!("find the unicorn{ENTER}"));
            b.wait_for("the refusal", &format!("!{}.hidden", by_id("ask-error")), LONG);
            b.run("window.scrollTo(0, 0); document.activeElement.blur(); done(true);", Value::Null);
            std::thread::sleep(Duration::from_millis(300));
            std::fs::write(screenshots().join(format!("page-{size}-{theme}.png")), b.screenshot()).unwrap();
            let m = b.run(MEASURE, Value::Null);
            eprintln!("{theme} at {w}×{h}: {} controls, {} texts; body {}", m["controls"], m["texts"], m["body"]);
            assert_eq!(m["light"], light, "prefers-color-scheme is not emulated as {theme}");
            let body: Vec<f64> = m["body"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert_eq!(body[0] > 128.0, light, "the {theme} theme's background is rgb {body:?}");
            assert!(m["texts"].as_u64().unwrap() > 50 && m["controls"].as_u64().unwrap() > 40, "{m}");
            assert_eq!(m["low"], json!([]), "text below 4.5:1 in the {theme} theme at {w}×{h}");
            assert_eq!(m["borders"], json!([]), "field borders below 3:1 in the {theme} theme at {w}×{h}");
            if size == "phone" {
                assert_eq!(m["small"], json!([]), "controls under 44 × 44 px at 390×844 ({theme})");
                let width = b.run("done(document.documentElement.scrollWidth);", Value::Null).as_u64().unwrap();
                assert!(width <= 390, "the page is {width} px wide on a 390 px phone");
            }
        }
    }
}

// ------------------------------------------------------------------ the visual memory

#[test]
fn the_memory_is_searched_shown_and_gone_back_to_on_the_page() {
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let app = spawn_with(options());
    let b = open_page(&app, 1280, 800);
    ask(&b, "find the mug");
    wait_idle(&app);
    let mug = app.core.arm.snapshot().commanded.unwrap();
    ask(&b, "find the clock");
    wait_idle(&app);
    app.wait_until("both looks remembered", LONG, || app.core.memory.status().frames >= 2);

    // The search box: thumbnails, each with "go there".
    b.type_into("#memory-query", &format!("the mug{ENTER}"));
    b.wait_for("the memory's frames", "document.querySelectorAll('#memory-frames li').length > 0", LONG);
    b.wait_for(
        "a thumbnail",
        "(i => i && i.complete && i.naturalWidth > 0)(document.querySelector('#memory-frames li img'))",
        LONG,
    );
    let api = app.get("/api/v1/memory?query=the+mug&limit=8").json();
    let ids: Vec<String> =
        api["frames"].as_array().unwrap().iter().map(|f| f["id"].as_i64().unwrap().to_string()).collect();
    let shown_ids =
        b.run("done([...document.querySelectorAll('#memory-frames li')].map(li => li.dataset.frame));", Value::Null);
    assert_eq!(shown_ids, json!(ids), "the page shows the API's frames in its order");
    assert!(b.text("#memory-answer").starts_with("Last seen"), "{}", b.text("#memory-answer"));

    // Go there: the mug's frame (the best score among them).
    let best = api["frames"]
        .as_array()
        .unwrap()
        .iter()
        .max_by(|x, y| x["score"].as_f64().unwrap().total_cmp(&y["score"].as_f64().unwrap()))
        .unwrap()
        .clone();
    assert_eq!(best["joints"]["commanded"], json!(mug));
    b.click(&format!("button[aria-label=\"go to remembered frame {}\"]", best["id"]));
    app.wait_until("the arm at the remembered view", LONG, || app.core.arm.snapshot().commanded == Some(mug));
    b.wait_for("the result", &format!("{}.textContent.includes('remembered frame')", by_id("r-instruction")), LONG);

    // The question in words, in the main box: the memory answers, the arm stays.
    wait_idle(&app);
    let at = app.core.arm.snapshot().commanded;
    b.clear("#instruction");
    b.type_into("#instruction", &format!("where did you last see the clock?{ENTER}"));
    b.wait_for("the memory's answer", &format!("{}.textContent === 'the clock'", by_id("r-instruction")), LONG);
    assert!(b.text("#r-found").starts_with("last seen"), "{}", b.text("#r-found"));
    assert_eq!(app.core.arm.snapshot().commanded, at, "a memory question does not move the arm");

    // Forgetting: the first click asks to be sure, the second forgets everything.
    wait_idle(&app);
    assert!(app.core.memory.status().frames > 0);
    b.click("#memory-forget");
    b.wait_for("the second step", "document.querySelector('#memory-forget').textContent.startsWith('Really')", LONG);
    assert!(app.core.memory.status().frames > 0, "one click forgets nothing");
    b.click("#memory-forget");
    b.wait_for("the forgetting", "document.querySelector('#memory-answer').textContent.startsWith('Forgot')", LONG);
    assert_eq!(app.get("/api/v1/memory/status").json()["frames"], 0);
    b.wait_for("the count", "document.querySelector('#memory-status').textContent.startsWith('0 frames')", LONG);
    assert_eq!(b.text("#memory-frames"), "", "the tiles of forgotten frames go");
    no_console_errors(&b, "after the memory");
}
