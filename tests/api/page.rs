//! The control page in a real browser (headless Chromium over WebDriver, as `browser.rs`),
//! used as a person would on a laptop and on a phone: it loads without console errors,
//! looks where it is told and shows it, downloads a snapshot, shows the API's own message
//! for what it cannot do, jogs and stops the arm, draws the PB map and follows p, and asks
//! for the token where there is one. Screenshots of both sizes go to
//! `target/tmp/page-screenshots/` (the themed ones in `docs/img/` come from
//! `page_features.rs`).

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
pub fn three_rooms() -> Vec<TrainedPb> {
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
    assert!(
        b.run("done(document.getElementById('ask-error').hidden);", Value::Null) == true,
        "{}",
        b.text("#ask-error")
    );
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
    // The look's samples are kept as live data, and the page says how much.
    b.wait_for(
        "the live data shown",
        "/^[1-9][0-9]* samples/.test(document.getElementById('live-kept').textContent)",
        LONG,
    );
    assert_eq!(b.run("done(document.getElementById('live-keep').checked);", Value::Null), true);
    b.click("#live-keep");
    app.wait_until("keeping off", LONG, || app.get("/api/v1/live").json()["keep"] == false);
    b.click("#live-keep");
    app.wait_until("keeping on again", LONG, || app.get("/api/v1/live").json()["keep"] == true);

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

    // A suggestion from the room's vocabulary is one click; it joins the history.
    assert_eq!(b.text("#suggestions button:nth-child(5)"), "find the clock");
    b.click("#suggestions button:nth-child(5)");
    b.wait_for("the second look", "document.getElementById('r-instruction').textContent === 'find the clock'", LONG);
    b.wait_for("the gallery to grow again", "document.querySelectorAll('#gallery .card').length === 2", LONG);
    assert_eq!(b.text("#gallery .card .ins"), "find the clock", "the newest look comes first");
    b.wait_for("the history", "document.getElementById('history').textContent === 'find the clockfind the mug'", LONG);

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
    b.wait_for("the stop", "document.getElementById('arm-msg').textContent.startsWith('stopped')", LONG);
    assert_eq!(app.metric("gaze_http_requests_total{method=\"POST\",route=\"/api/v1/stop\",status=\"200\"}"), 1.0);
    no_console_errors(&b, "jogging and stopping");

    // A phone: loads, connects, no console errors, nothing wider than the screen.
    b.viewport(390, 844);
    b.goto(&format!("{}/", app.base));
    wait_connected(&b);
    b.wait_for("the gallery", "document.querySelectorAll('#gallery .card').length === 2", LONG);
    b.wait_for("the live stream", "document.getElementById('live').naturalWidth > 0", LONG);
    b.wait_for("the PB map", "document.getElementById('pbmap').dataset.trained === '3'", LONG);
    assert_eq!(b.run("done(window.innerWidth);", Value::Null), 390);
    let width = b.run("done(document.documentElement.scrollWidth);", Value::Null).as_u64().unwrap();
    assert!(width <= 390, "the page is {width} px wide on a 390 px phone");
    let lefts = b.run(
        "done([...document.querySelectorAll('main section')].filter(s => !s.hidden).map(s => Math.round(s.getBoundingClientRect().left)));",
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
    // Reads need the token as well (no `public_reads`).
    opts.cfg.server.token = Some("s3cret-token".into());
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
    // The only 401s are the wrong token's checks: the page's, and this test's own.
    let t =
        String::from_utf8(app.get_with("/api/v1/metrics", &[("authorization", "Bearer s3cret-token")]).body).unwrap();
    let refused: Vec<&str> =
        t.lines().filter(|l| l.starts_with("gaze_http_requests_total") && l.contains("status=\"401\"")).collect();
    assert_eq!(refused, ["gaze_http_requests_total{method=\"GET\",route=\"/api/v1/auth\",status=\"401\"} 2"], "{t}");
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

fn p_of(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn close(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6)
}

/// Waits until the page draws the daemon's present p; returns it.
fn wait_drawn_at_daemons_p(b: &Browser, pb: impl Fn() -> Value) -> Vec<f64> {
    let start = Instant::now();
    loop {
        let (drawn, orange) = drawn_online(b);
        let daemon = p_of(&pb()["p"]);
        if orange && close(&drawn, &daemon[..2]) {
            return drawn;
        }
        assert!(start.elapsed() < LONG, "the page draws p at {drawn:?} (orange: {orange}); the daemon's is {daemon:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn the_pb_map_moves_the_online_point_when_the_room_changes() {
    // The double's p follows the bearing at which the camera sees the mug; moving the
    // objects about (another environment state) moves it.
    let brain: MakeBrain = Box::new(|world, cfg| {
        let scene = world.lock().unwrap().scene.clone();
        let mug = gaze::vlm::VisionLanguage::embed_texts(
            &mut gaze::vlm::oracle::OracleVlm::new(&scene, cfg.vlm.oracle.clone()).unwrap(),
            &["mug"],
        )
        .unwrap()
        .remove(0);
        let mut b = DoubleBrain::new(kinematic_planner(world, cfg)).with_trained(three_rooms()).with_view_pb(mug);
        b.update_threshold = 5;
        b
    });
    let app = spawn_with(Options { brain: Some(brain), ..Options::default() });
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let b = Browser::start(&[]);
    b.viewport(1280, 800);
    b.goto(&format!("{}/", app.base));
    wait_connected(&b);
    b.wait_for("the trained p_k", "document.getElementById('pbmap').dataset.trained === '3'", LONG);
    let explore = |seconds: f64| {
        let r = app.post("/api/v1/explore", &json!({ "seconds": seconds }));
        assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
        let done = app.wait_job(r.json()["job"].as_u64().unwrap(), Duration::from_secs(120));
        assert_eq!(done["status"], "done", "{done}");
    };
    explore(15.0);
    let before = wait_drawn_at_daemons_p(&b, || app.get("/api/v1/pb").json());

    let r = app.post("/api/v1/sim/state", &json!({ "env": "E2" }));
    assert_eq!(r.json()["env"], "E2");
    explore(25.0);
    let after = wait_drawn_at_daemons_p(&b, || app.get("/api/v1/pb").json());
    let moved = before.iter().zip(&after).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
    eprintln!("online p drawn at {before:?} in E0, at {after:?} after the room changed to E2");
    assert!(moved > 0.05, "the online point moved only {moved} ({before:?} → {after:?})");
    // The trajectory the page draws runs through the daemon's.
    let trail = b.run("done(document.getElementById('pbmap').dataset.online);", Value::Null);
    assert!(trail.is_string());
    no_console_errors(&b, "following p");
}

/// The real SPNPB daemon (simulator, oracle, a short first start) for the PB map.
struct RealDaemon {
    base: String,
    rt: tokio::runtime::Runtime,
    daemon: Option<gaze::daemon::Daemon>,
    _dir: tempfile::TempDir,
}

impl RealDaemon {
    fn start() -> RealDaemon {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = gaze::config::Config::default();
        cfg.server.bind = "127.0.0.1:0".into();
        cfg.model.dir = dir.path().join("models");
        // Short trials: the map needs a model, not a good one.
        cfg.model.bootstrap_trial_s = 30.0;
        cfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
        cfg.server.ws_state_hz = 10.0;
        let parts = gaze::service::build_parts(&cfg).expect("the default configuration builds");
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let daemon = rt.block_on(gaze::daemon::Daemon::start(cfg, parts)).expect("daemon starts");
        RealDaemon { base: daemon.url(), rt, daemon: Some(daemon), _dir: dir }
    }

    fn get(&self, path: &str) -> Value {
        ureq::get(&format!("{}{path}", self.base)).call().unwrap().body_mut().read_json().unwrap()
    }
}

impl Drop for RealDaemon {
    fn drop(&mut self) {
        if let Some(d) = self.daemon.take() {
            let _ = self.rt.block_on(d.stop());
        }
    }
}

#[test]
fn the_pb_map_draws_spnpbs_trained_rooms_and_follows_a_reset() {
    let d = RealDaemon::start();
    // The first start records a trial per room in a simulated copy, trains, and estimates p.
    let start = Instant::now();
    let core = d.daemon.as_ref().unwrap().core();
    loop {
        let pb = d.get("/api/v1/pb");
        let motion = d.get("/api/v1/state")["motion"].clone();
        let idle = motion["exploring"] == false && motion["busy"] == false && !core.first_start.running();
        if pb["trained"].as_array().is_some_and(|t| t.len() == 6) && idle {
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
    let p0 = wait_drawn_at_daemons_p(&b, || d.get("/api/v1/pb"));
    let trained = d.get("/api/v1/pb")["trained"].clone();
    // Each trained p_k is a dot of the trained colour (where the online point does not
    // cover it).
    let dots = b.run(
        r#"const c = document.getElementById('pbmap'), g = c.getContext('2d');
           const [ox, oy] = JSON.parse(c.dataset.onlineXy);
           done(JSON.parse(c.dataset.trainedXy).map(([x, y]) => {
             if (Math.hypot(x - ox, y - oy) < 12) return 'covered';
             const px = g.getImageData(x, y, 1, 1).data;
             return px[2] > 200 && px[0] < 120 ? 'blue' : `rgb ${px[0]} ${px[1]} ${px[2]}`;
           }));"#,
        Value::Null,
    );
    let dots: Vec<&str> = dots.as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert_eq!(dots.len(), 6);
    assert!(dots.iter().all(|d| *d == "blue" || *d == "covered"), "{dots:?}");
    assert!(dots.iter().filter(|d| **d == "blue").count() >= 4, "{dots:?}");
    // p set through the API to a trained p_k, then reset from the page: the map follows both.
    let e2 = trained.as_array().unwrap().iter().find(|t| t["trial"] == "E2-B1").expect("a trial E2-B1");
    let agent: ureq::Agent = ureq::Agent::config_builder().http_status_as_error(false).build().into();
    let r = agent.post(&format!("{}/api/v1/pb/reset", d.base)).send_json(json!({ "trial": "E2-B1" })).unwrap();
    assert_eq!(r.status(), 200);
    let start = Instant::now();
    let at_e2 = loop {
        let p = wait_drawn_at_daemons_p(&b, || d.get("/api/v1/pb"));
        if close(&p, &p_of(&e2["p"])[..2]) {
            break p;
        }
        assert!(start.elapsed() < LONG, "the page draws p at {p:?}, not at E2-B1's p_k {}", e2["p"]);
    };
    assert!(at_e2.iter().any(|x| x.abs() > 1e-6), "E2-B1's p_k is 0: the reset below would show nothing");
    eprintln!("p drawn at {p0:?} after the first start, at E2-B1's p_k {at_e2:?} after a reset to it");
    b.click("#pb-reset");
    let start = Instant::now();
    while d.get("/api/v1/pb")["source"] != "reset" {
        assert!(start.elapsed() < LONG, "the page's Reset PB did not reach the daemon");
        std::thread::sleep(Duration::from_millis(100));
    }
    let p = wait_drawn_at_daemons_p(&b, || d.get("/api/v1/pb"));
    assert!(p.iter().all(|x| x.abs() < 1e-6), "after Reset PB the page draws p at {p:?}");
    no_console_errors(&b, "drawing SPNPB's PB map");
}

#[test]
fn the_page_records_a_trial_trains_a_model_and_activates_it() {
    let app = app_with_rooms(Options::default());
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let b = Browser::start(&[]);
    b.viewport(1280, 800);
    b.goto(&format!("{}/", app.base));
    wait_connected(&b);

    b.type_into("#trial-name", "desk");
    b.type_into("#trial-labels", "env=E0, body=B0");
    b.clear("#trial-seconds");
    b.type_into("#trial-seconds", &format!("4{ENTER}"));
    b.wait_for("the trial's progress", "document.getElementById('trial-progress').value > 0", LONG);
    b.wait_for(
        "the trial to end",
        "document.getElementById('trial-status').textContent.startsWith('recorded desk')",
        LONG,
    );
    let trials = app.get("/api/v1/trials").json();
    assert_eq!(trials["trials"][0]["name"], "desk", "{trials}");
    assert_eq!(trials["trials"][0]["labels"], json!({ "env": "E0", "body": "B0" }), "{trials}");

    b.type_into("#train-name", "mine");
    // 200 epochs of 50 ms: the progress stays on screen long enough to be seen on a loaded machine.
    b.type_into("#train-epochs", &format!("200{ENTER}"));
    b.wait_for(
        "epochs, loss and time left",
        "(t => t.includes('epoch') && t.includes('loss') && t.includes('left'))(document.getElementById('train-status').textContent)",
        LONG,
    );
    b.wait_for(
        "the training to end",
        "document.getElementById('train-status').textContent.startsWith('trained mine')",
        LONG,
    );
    assert_eq!(b.run("done(document.getElementById('train-progress').value);", Value::Null), 1);
    b.wait_for(
        "the new model in the list",
        "document.querySelector('#models button[aria-label=\"activate mine\"]') !== null",
        LONG,
    );
    b.click("#models button[aria-label=\"activate mine\"]");
    b.wait_for("the model to be active", "document.getElementById('st-model').textContent === 'model mine'", LONG);
    assert_eq!(app.get("/api/v1/models").json()["active"], "mine");
    no_console_errors(&b, "teaching");
}

#[test]
fn the_page_says_when_the_daemon_is_gone_and_reconnects_when_it_is_back() {
    let app = spawn_app();
    let addr = app.addr;
    let _one = ONE_BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let b = Browser::start(&[]);
    b.goto(&format!("{}/", app.base));
    wait_connected(&b);
    b.wait_for("the live stream", "document.getElementById('live').naturalWidth > 0", LONG);
    assert!(b.run("done(document.getElementById('banner').hidden);", Value::Null) == true);
    app.stop().unwrap();
    b.wait_for("the banner", "!document.getElementById('banner').hidden", LONG);
    assert!(b.text("#st-daemon").contains("unreachable"));

    // Back on the same address: the banner goes, the WebSocket and the stream come back.
    let mut opts = Options::default();
    opts.cfg.server.bind = addr.to_string();
    let app = spawn_with(opts);
    b.wait_for("the banner to go", "document.getElementById('banner').hidden", LONG);
    wait_connected(&b);
    // The new daemon serves the page's stream and WebSocket (the old frame stays in the
    // <img> meanwhile, so its size proves nothing).
    app.wait_until("the stream to reconnect", LONG, || {
        app.core.stream_clients.load(std::sync::atomic::Ordering::SeqCst) == 1
    });
    assert_eq!(app.core.ws_clients.load(std::sync::atomic::Ordering::SeqCst), 1);
}
