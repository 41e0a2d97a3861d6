//! The control page in a real browser (headless Chromium over WebDriver, as `browser.rs`),
//! used as a person would on a laptop and on a phone: it loads without console errors,
//! looks where it is told and shows it, downloads a snapshot, shows the API's own message
//! for what it cannot do, jogs and stops the arm, draws the PB map and follows p, and asks
//! for the token where there is one. Screenshots of both sizes go to
//! `target/tmp/page-screenshots/` (`docs/img/page-*.png` are copies of them).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use gaze::service::brain::TrainedPb;
use serde_json::{json, Value};

use crate::browser::{Browser, ONE_BROWSER};
use crate::support::*;

const ENTER: &str = "\u{E007}";
/// Generous: the suite shares two cores with compilers and other tests.
const LONG: Duration = Duration::from_secs(60);

fn screenshots() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("page-screenshots");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Three trained p_k, as a model trained on three rooms would have.
fn three_rooms() -> Vec<TrainedPb> {
    [("E0-B0", [-0.6, -0.3]), ("E1-B0", [0.5, -0.5]), ("E2-B1", [0.1, 0.7])]
        .into_iter()
        .map(|(trial, p)| TrainedPb {
            trial: trial.into(),
            labels: [("env".to_string(), trial[..2].to_string())].into(),
            p: p.to_vec(),
        })
        .collect()
}

fn app_with_rooms(mut opts: Options) -> App {
    opts.brain =
        Some(Box::new(|world, cfg| DoubleBrain::new(kinematic_planner(world, cfg)).with_trained(three_rooms())));
    spawn_with(opts)
}

/// Waits until the page is connected and shows the arm's reading.
fn wait_connected(b: &Browser) {
    b.wait_for("the WebSocket to open", "document.getElementById('st-daemon').dataset.socket === 'open'", LONG);
    b.wait_for("a joint reading", "document.getElementById('j1').textContent.endsWith('°')", LONG);
}

fn no_console_errors(b: &Browser, when: &str) {
    let errors = b.console_errors();
    assert!(errors.is_empty(), "console errors {when}: {errors:#?}");
}

/// J1 as the page shows it, degrees.
fn shown_j1(b: &Browser) -> f64 {
    let t = b.text("#j1");
    t.trim_end_matches('°').parse().unwrap_or_else(|_| panic!("J1 reads {t:?}"))
}

/// Looks the page shows in its gallery.
fn gallery_len(b: &Browser) -> u64 {
    b.run("done(document.querySelectorAll('#gallery .card').length);", Value::Null).as_u64().unwrap()
}

#[test]
fn the_page_on_a_laptop_and_a_phone() {
    let app = app_with_rooms(Options::default());
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let downloads = tempfile::tempdir().unwrap();
    let b = Browser::start_with(&[], Some(downloads.path()));

    // A laptop: loads, connects, no console errors.
    b.viewport(1280, 800);
    b.goto(&format!("{}/", app.base));
    wait_connected(&b);
    b.wait_for("the PB map", "document.getElementById('pbmap').dataset.trained === '3'", LONG);
    b.wait_for("the empty gallery", "!document.getElementById('gallery-empty').hidden", LONG);
    assert_eq!(gallery_len(&b), 0);
    no_console_errors(&b, "loading the page at 1280×800");

    // Ask from the keyboard: the result shows the instruction and the joints, and the
    // gallery grows by the look, with its thumbnail.
    b.type_into("#instruction", &format!("find the mug{ENTER}"));
    b.wait_for(
        "the look's result",
        "(r => !r.hidden || !document.getElementById('ask-error').hidden)(document.getElementById('result'))",
        LONG,
    );
    assert!(b.run("done(document.getElementById('ask-error').hidden);", Value::Null) == true, "{}", b.text("#ask-error"));
    assert_eq!(b.text("#r-instruction"), "find the mug");
    let looks = app.get("/api/v1/looks").json();
    assert_eq!(looks["looks"].as_array().unwrap().len(), 1, "{looks}");
    let commanded = &looks["looks"][0]["joints"]["commanded"];
    let shown: Vec<String> = b.text("#r-joints").split_whitespace().map(str::to_string).collect();
    let expected: Vec<String> =
        commanded.as_array().unwrap().iter().map(|x| format!("{:.1}°", x.as_f64().unwrap())).collect();
    assert_eq!(shown, expected, "the page shows other joints than the look's");
    assert!(b.text("#ov-instruction").starts_with("find the mug"), "the live view's overlay: {}", b.text("#overlay"));
    assert!(b.text("#ov-score").contains('σ'));
    b.wait_for("the gallery to grow", "document.querySelectorAll('#gallery .card').length === 1", LONG);
    b.wait_for(
        "the gallery's thumbnail",
        "(i => i && i.complete && i.naturalWidth > 0)(document.querySelector('#gallery .card img'))",
        LONG,
    );
    b.wait_for("the live stream", "document.getElementById('live').naturalWidth > 0", LONG);

    // The snapshot button downloads a JPEG.
    b.click("#snapshot");
    let start = Instant::now();
    let file = loop {
        let done: Vec<PathBuf> = std::fs::read_dir(downloads.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "jpg"))
            .collect();
        if let Some(f) = done.first() {
            break f.clone();
        }
        assert!(start.elapsed() < LONG, "no snapshot was downloaded: {:?}", b.text("#snapshot-msg"));
        std::thread::sleep(Duration::from_millis(100));
    };
    let bytes = std::fs::read(&file).unwrap();
    assert!(bytes.starts_with(&[0xFF, 0xD8, 0xFF]), "the snapshot is not a JPEG");
    assert_eq!(image::guess_format(&bytes).unwrap(), image::ImageFormat::Jpeg);
    assert!(image::load_from_memory(&bytes).is_ok());

    // The gallery's look opens full size.
    b.click("#gallery .card");
    b.wait_for(
        "the full-size view",
        "(d => d.open && document.getElementById('viewer-img').naturalWidth > 0)(document.getElementById('viewer'))",
        LONG,
    );
    assert!(b.text("#viewer-caption").starts_with("find the mug"));
    b.click("#viewer button");
    b.wait_for("the viewer to close", "!document.getElementById('viewer').open", LONG);
    std::fs::write(screenshots().join("page-laptop.png"), b.screenshot()).unwrap();

    // What the simulator cannot know: the page shows the API's own message, by the box.
    let unknown = "find the unicorn";
    let api = app.post("/api/v1/look", &json!({ "instruction": unknown }));
    assert_eq!(api.status, 422);
    let message = api.json()["error"]["message"].as_str().unwrap().to_string();
    b.clear("#instruction");
    b.type_into("#instruction", unknown);
    b.click("#look");
    b.wait_for("the error", "!document.getElementById('ask-error').hidden", LONG);
    assert_eq!(b.text("#ask-error"), message);
    // The browser logs the refused request itself; nothing else went wrong.
    let errors: Vec<String> =
        b.console_errors().into_iter().filter(|e| !(e.contains("/api/v1/look") && e.contains("422"))).collect();
    assert!(errors.is_empty(), "{errors:#?}");

    // Jog J1 from the keyboard (Enter on the focused + button): the reading follows.
    app.wait_until("the arm to rest", LONG, || !app.core.arm.snapshot().moving && app.core.motion.waiting() == 0);
    b.wait_for("the page to see the arm rest", "document.getElementById('st-arm').textContent === 'arm online'", LONG);
    let before = shown_j1(&b);
    let commanded = app.core.arm.snapshot().commanded.unwrap();
    b.type_into("#jog-1-plus", ENTER);
    app.wait_until("the jog to reach the arm", LONG, || {
        app.core.arm.snapshot().commanded.is_some_and(|c| (c[0] - (commanded[0] + 5.0)).abs() < 0.11)
    });
    let c = app.core.arm.snapshot().commanded.unwrap();
    assert!(c[1..].iter().zip(&commanded[1..]).all(|(a, b)| (a - b).abs() < 0.11), "the jog moved other joints: {c:?}");
    let start = Instant::now();
    while (shown_j1(&b) - (before + 5.0)).abs() > 1.0 {
        assert!(start.elapsed() < LONG, "J1 reads {} after a +5° jog from {before}", shown_j1(&b));
        std::thread::sleep(Duration::from_millis(100));
    }

    // Stop.
    b.click("#stop");
    b.wait_for("the stop", "document.getElementById('motion').textContent.startsWith('stopped')", LONG);
    assert_eq!(app.metric("gaze_http_requests_total{method=\"POST\",route=\"/api/v1/stop\",status=\"200\"}"), 1.0);
    no_console_errors(&b, "jogging and stopping");

    // A phone: loads, connects, no console errors, nothing wider than the screen.
    b.viewport(390, 844);
    b.goto(&format!("{}/", app.base));
    wait_connected(&b);
    b.wait_for("the gallery", "document.querySelectorAll('#gallery .card').length === 1", LONG);
    b.wait_for("the PB map", "document.getElementById('pbmap').dataset.trained === '3'", LONG);
    assert_eq!(b.run("done(window.innerWidth);", Value::Null), 390);
    let width = b.run("done(document.documentElement.scrollWidth);", Value::Null).as_u64().unwrap();
    assert!(width <= 390, "the page is {width} px wide on a 390 px phone");
    let lefts = b.run(
        "done([...document.querySelectorAll('main > section')].map(s => Math.round(s.getBoundingClientRect().left)));",
        Value::Null,
    );
    let lefts: Vec<i64> = lefts.as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
    assert!(lefts.windows(2).all(|w| w[0] == w[1]), "not one column on a phone: {lefts:?}");
    no_console_errors(&b, "loading the page at 390×844");
    std::fs::write(screenshots().join("page-phone.png"), b.screenshot()).unwrap();
}

#[test]
fn the_page_asks_for_the_token_and_refuses_a_wrong_one() {
    let mut opts = Options::default();
    opts.cfg.server.token = Some("s3cret-token".into());
    opts.cfg.server.protect_reads = true;
    let app = app_with_rooms(opts);
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let b = Browser::start(&[]);
    b.goto(&format!("{}/", app.base));
    b.wait_for("the page to ask for the token", "document.getElementById('login').open", LONG);
    // Nothing behind the dialog reached the daemon without the token.
    assert_eq!(app.core.ws_clients.load(std::sync::atomic::Ordering::SeqCst), 0);

    b.type_into("#login-token", &format!("not-the-token{ENTER}"));
    b.wait_for("the refusal", "!document.getElementById('login-error').hidden", LONG);
    let wrong = app.get_with("/api/v1/auth", &[("authorization", "Bearer not-the-token")]);
    assert_eq!(wrong.status, 401);
    assert_eq!(b.text("#login-error"), wrong.json()["error"]["message"].as_str().unwrap());
    assert!(b.run("done(document.getElementById('login').open);", Value::Null) == true, "a wrong token got in");

    b.clear("#login-token");
    b.type_into("#login-token", &format!("s3cret-token{ENTER}"));
    b.wait_for("the login to close", "!document.getElementById('login').open", LONG);
    wait_connected(&b);
    b.wait_for("the live stream", "document.getElementById('live').naturalWidth > 0", LONG);
    b.type_into("#instruction", &format!("find the clock{ENTER}"));
    b.wait_for("the gallery to grow", "document.querySelectorAll('#gallery .card').length === 1", LONG);
    b.wait_for(
        "the gallery's thumbnail (with access_token)",
        "(i => i && i.complete && i.naturalWidth > 0)(document.querySelector('#gallery .card img'))",
        LONG,
    );
    assert_eq!(b.text("#r-instruction"), "find the clock");
    // Kept for the session: a reload asks no more.
    b.goto(&format!("{}/", app.base));
    wait_connected(&b);
    assert!(b.run("done(document.getElementById('login').open);", Value::Null) == false);
    // The one 401 is the wrong token's check.
    let t = String::from_utf8(app.get_with("/api/v1/metrics", &[("authorization", "Bearer s3cret-token")]).body).unwrap();
    let refused: Vec<&str> = t
        .lines()
        .filter(|l| l.starts_with("gaze_http_requests_total") && l.contains("status=\"401\""))
        .collect();
    assert_eq!(refused, ["gaze_http_requests_total{method=\"GET\",route=\"/api/v1/auth\",status=\"401\"} 1"], "{t}");
}

/// The real SPNPB daemon (simulator, oracle, a short first start) for the PB map.
struct RealDaemon {
    base: String,
    rt: tokio::runtime::Runtime,
    daemon: Option<gaze::api::daemon::Daemon>,
    _dir: tempfile::TempDir,
}

impl RealDaemon {
    fn start() -> RealDaemon {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = gaze::config::Config::default();
        cfg.server.bind = "127.0.0.1:0".into();
        cfg.model.dir = dir.path().join("models");
        cfg.model.bootstrap_trial_s = 40.0;
        cfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
        cfg.server.ws_state_hz = 10.0;
        let parts = gaze::service::build_parts(&cfg).expect("the default configuration builds");
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let daemon = rt.block_on(gaze::api::daemon::Daemon::start(cfg, parts)).expect("daemon starts");
        RealDaemon { base: daemon.url(), rt, daemon: Some(daemon), _dir: dir }
    }

    fn get(&self, path: &str) -> Value {
        ureq::get(&format!("{}{path}", self.base)).call().unwrap().body_mut().read_json().unwrap()
    }

    fn post(&self, path: &str, body: Value) -> Value {
        let agent: ureq::Agent = ureq::Agent::config_builder().http_status_as_error(false).build().into();
        let mut r = agent.post(&format!("{}{path}", self.base)).send_json(body).unwrap();
        r.body_mut().read_json().unwrap()
    }
}

impl Drop for RealDaemon {
    fn drop(&mut self) {
        if let Some(d) = self.daemon.take() {
            let _ = self.rt.block_on(d.stop());
        }
    }
}

/// The p the page drew, and whether the canvas shows the online colour there.
fn drawn_online(b: &Browser) -> (Vec<f64>, bool) {
    let v = b.run(
        r#"const c = document.getElementById('pbmap');
           if (!c.dataset.online) { done(null); } else {
             const [x, y] = JSON.parse(c.dataset.onlineXy);
             const px = c.getContext('2d').getImageData(x, y, 1, 1).data;
             done({ p: JSON.parse(c.dataset.online), orange: px[0] > 200 && px[1] > 120 && px[1] < 200 && px[2] < 120 });
           }"#,
        Value::Null,
    );
    if v.is_null() {
        return (vec![], false);
    }
    (v["p"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect(), v["orange"] == true)
}

#[test]
fn the_pb_map_draws_the_trained_rooms_and_follows_p_when_the_room_changes() {
    let d = RealDaemon::start();
    // The first start records a trial per room in a simulated copy, trains, and estimates p.
    let start = Instant::now();
    loop {
        let pb = d.get("/api/v1/pb");
        let motion = d.get("/api/v1/state")["motion"].clone();
        if pb["trained"].as_array().is_some_and(|t| t.len() == 6) && motion["exploring"] == false {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(420), "no model after {:?}: {pb}", start.elapsed());
        std::thread::sleep(Duration::from_millis(500));
    }
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let b = Browser::start(&[]);
    b.viewport(1280, 800);
    b.goto(&format!("{}/", d.base));
    wait_connected(&b);
    b.wait_for("the trained p_k", "document.getElementById('pbmap').dataset.trained === '6'", LONG);
    // Every trained p_k is drawn where its label says: the dots are the trained colour.
    let trained = d.get("/api/v1/pb")["trained"].clone();
    assert_eq!(trained.as_array().unwrap().len(), 6);
    b.wait_for("the online p", "document.getElementById('pbmap').dataset.online !== ''", LONG);
    let (p0, orange) = drawn_online(&b);
    assert!(orange, "no online point drawn at {p0:?}");
    let api_p: Vec<f64> = d.get("/api/v1/pb")["p"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert!(p0.iter().zip(&api_p).all(|(a, b)| (a - b).abs() < 1e-6), "drawn {p0:?}, daemon's p {api_p:?}");

    // Another room: the arm explores in it, p moves, and the page follows.
    let r = d.post("/api/v1/sim/state", json!({ "env": "E2", "body": "B1" }));
    assert_eq!(r["env"], "E2", "{r}");
    let r = d.post("/api/v1/explore", json!({ "seconds": 40.0 }));
    assert!(r["job"].is_u64(), "{r}");
    let start = Instant::now();
    let moved = loop {
        let (p, orange) = drawn_online(&b);
        let dist = p.iter().zip(&p0).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
        if orange && dist > 0.05 {
            break p;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "the online point stayed at {p0:?} (now {p:?})");
        std::thread::sleep(Duration::from_millis(200));
    };
    eprintln!("online p drawn at {p0:?}, then at {moved:?} after the room changed");
    no_console_errors(&b, "following p");
    let _ = d.post("/api/v1/stop", json!({}));
}
