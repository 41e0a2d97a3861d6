//! The search of a look whose attempts missed (`service::motion::search`): it finds an
//! object moved where the plans do not look, lists its views like attempts, reports its
//! progress as events, and gives way at once to a new look, a stop and privacy mode.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gaze::service::events::Event;
use gaze::sim::aim::aim_at;
use gaze::vlm::oracle::OracleVlm;
use gaze::vlm::VisionLanguage;
use serde_json::{json, Value};

use crate::support::*;
use gaze::arm::JointLimits;
use gaze::kinematics::{ArmModel, CameraMount};

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Within this of the camera's line of sight, an object is in the picture (the basic
/// scene's objects stand 400–600 mm from the camera; the frame's half-width there is
/// 230–350 mm): the double's "found".
const IN_VIEW_MM: f64 = 300.0;

/// The objects' distances from the line of sight as a frame was taken (mm).
type Sight = Vec<(String, f64)>;

/// A brain double whose plans aim where each object stands in E0 (the trained room),
/// whatever the room is now, and whose `confirm` says found only when the named object is
/// within [`IN_VIEW_MM`] of the camera's line of sight (the simulator's truth) as the frame
/// was first scored (a frame scored again — the memory's answer — keeps its truth); never,
/// with `never`.
fn stale_planner(never: bool) -> MakeBrain {
    Box::new(move |world, cfg| {
        let scene = world.lock().unwrap().scene.clone();
        let mut vlm = OracleVlm::new(&scene, cfg.vlm.oracle.clone()).unwrap();
        let names = scene.object_names();
        let refs: Vec<&str> = names.iter().map(String::as_str).collect();
        let emb = Arc::new(vlm.embed_texts(&refs).unwrap());
        let named = {
            let (emb, names) = (emb.clone(), names.clone());
            move |q: &[f32]| {
                let k = (0..names.len()).max_by(|&a, &b| dot(q, &emb[a]).total_cmp(&dot(q, &emb[b]))).unwrap();
                names[k].clone()
            }
        };
        let e0 = scene.env("E0").unwrap();
        let limits = cfg.arm.limits.clone();
        let (w, n2) = (world.clone(), named.clone());
        let planner = move |q: &[f32]| {
            let name = n2(q);
            let k = names.iter().position(|n| *n == name).unwrap();
            let at = e0.objects.iter().find(|o| o.index == k).unwrap().center;
            Ok(aim_at(&w.lock().unwrap().model, &limits, &at).0)
        };
        let truth: Mutex<std::collections::HashMap<Vec<u32>, Sight>> = Mutex::default();
        DoubleBrain::new(planner).with_confirm(move |q, v| {
            if never {
                return false;
            }
            let name = named(q);
            let key: Vec<u32> = v.iter().map(|x| x.to_bits()).collect();
            let mut t = truth.lock().unwrap();
            let sight = t.entry(key).or_insert_with(|| world.lock().unwrap().sight_distances());
            sight.iter().any(|(n, d)| *n == name && *d < IN_VIEW_MM)
        })
    })
}

fn app_with(never: bool, env: &str, tune: impl FnOnce(&mut gaze::config::Config)) -> App {
    let mut cfg = test_config();
    cfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
    tune(&mut cfg);
    let app = spawn_with(Options { cfg, brain: Some(stale_planner(never)), arm: None });
    if env != "E0" {
        let mut w = app.world.lock().unwrap();
        w.set_env(env).unwrap();
        w.sync();
    }
    app
}

/// Every event the receiver holds now.
fn drain(rx: &mut tokio::sync::broadcast::Receiver<Event>, into: &mut Vec<Event>) {
    while let Ok(e) = rx.try_recv() {
        into.push(e);
    }
}

/// Waits until an event matching `cond` came (keeping every event seen in `seen`).
fn wait_event(
    rx: &mut tokio::sync::broadcast::Receiver<Event>,
    seen: &mut Vec<Event>,
    what: &str,
    cond: impl Fn(&Event) -> bool,
) {
    let start = Instant::now();
    loop {
        drain(rx, seen);
        if seen.iter().any(&cond) {
            return;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "no {what}; saw {seen:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Posts a look on a thread of its own; its reply arrives on the handle.
fn look_in_background(app: &App, instruction: &str) -> std::thread::JoinHandle<(u16, Value)> {
    let (http, url) = (app.http.clone(), app.url("/api/v1/look"));
    let body = json!({ "instruction": instruction });
    std::thread::spawn(move || {
        let mut r = http.post(&url).header("content-type", "application/json").send_json(body).unwrap();
        let status = r.status().as_u16();
        (status, r.body_mut().read_json().unwrap())
    })
}

#[test]
fn a_look_whose_attempts_miss_searches_and_finds_the_moved_object() {
    // E4: the mug stands at azimuth 105°, where no trained state had it.
    let app = app_with(false, "E4", |_| {});
    let mut rx = app.core.events.subscribe();
    let r = app.post("/api/v1/look", &json!({"instruction": "find the mug"}));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let body = r.json();
    let attempts = body["attempts"].as_array().unwrap();
    let max = app.cfg.spnpb.control.max_attempts;
    assert!(attempts.len() > max, "the search added views: {body}");
    assert!(attempts[..max].iter().all(|a| a["search"] == false && a["seen"]["found"] == false), "{body}");
    assert!(attempts[max..].iter().all(|a| a["search"] == true), "{body}");
    assert_eq!(body["found"], true, "{body}");
    let search = &body["search"];
    let at = search["found_at"].as_u64().expect("the search found it") as usize;
    assert_eq!(at, attempts.len() - 1, "{search}");
    assert_eq!(body["chosen"], at, "the camera stays at the view that showed it");
    assert_eq!(search["ended"], "found");
    assert_eq!(search["views"].as_u64().unwrap() as usize, attempts.len() - max);
    assert_eq!(body["joints"]["commanded"], attempts[at]["commanded"]);
    // The simulator's truth: the mug is in view now.
    let d = app.sight_distances();
    assert!(d.iter().any(|(n, x)| n == "mug" && *x < IN_VIEW_MM), "{d:?}");
    // Progress on the event stream: started, view 1..n of m, found.
    let mut seen = Vec::new();
    wait_event(&mut rx, &mut seen, "look_done", |e| matches!(e, Event::LookDone { .. }));
    let id = body["id"].as_u64().unwrap();
    let of = search["planned"].as_u64().unwrap() as usize;
    assert!(seen.iter().any(|e| matches!(e, Event::SearchStarted { id: i, views, .. } if *i == id && *views == of)));
    let ns: Vec<usize> = seen
        .iter()
        .filter_map(|e| if let Event::SearchView { n, of: o, .. } = e { Some((*n, *o)) } else { None })
        .map(|(n, o)| {
            assert_eq!(o, of);
            n
        })
        .collect();
    assert_eq!(ns, (1..=attempts.len() - max).collect::<Vec<_>>());
    assert!(seen.iter().any(|e| matches!(e, Event::SearchFound { n, .. } if *n == attempts.len() - max)));
    assert!(!seen.iter().any(|e| matches!(e, Event::SearchNotFound { .. })));
    // Every view fed the PB buffer, as the attempts do.
    let pb = app.get("/api/v1/pb").json();
    assert!(pb["buffer_len"].as_u64().unwrap() as usize >= attempts.len(), "{pb}");
}

#[test]
fn an_object_where_the_plan_looks_is_found_without_a_search() {
    let app = app_with(false, "E0", |_| {});
    let body = app.post("/api/v1/look", &json!({"instruction": "find the mug"})).json();
    assert_eq!(body["found"], true, "{body}");
    assert_eq!(body["attempts"].as_array().unwrap().len(), 1, "{body}");
    assert!(body["search"].is_null(), "{body}");
}

#[test]
fn with_the_search_off_a_miss_ends_after_the_attempts() {
    let app = app_with(false, "E4", |c| c.spnpb.control.search.enabled = false);
    let body = app.post("/api/v1/look", &json!({"instruction": "find the mug"})).json();
    assert_eq!(body["found"], false, "{body}");
    assert_eq!(body["attempts"].as_array().unwrap().len(), app.cfg.spnpb.control.max_attempts, "{body}");
    assert!(body["search"].is_null(), "{body}");
}

#[test]
fn the_budget_bounds_the_search() {
    let app = app_with(true, "E0", |c| c.spnpb.control.search.max_views = 3);
    let body = app.post("/api/v1/look", &json!({"instruction": "find the mug"})).json();
    assert_eq!(body["found"], false, "{body}");
    assert_eq!(body["search"]["views"], 3, "{body}");
    assert_eq!(body["search"]["ended"], "max_views", "{body}");
    let searched = body["attempts"].as_array().unwrap().iter().filter(|a| a["search"] == true).count();
    assert_eq!(searched, 3);
}

#[test]
fn a_search_gives_way_to_a_new_look_at_once() {
    let app = app_with(true, "E0", |_| {});
    let mut rx = app.core.events.subscribe();
    let first = look_in_background(&app, "find the mug");
    let mut seen = Vec::new();
    wait_event(&mut rx, &mut seen, "the search's first view", |e| matches!(e, Event::SearchView { n: 1, .. }));
    let second = look_in_background(&app, "find the clock");
    let (status, body) = first.join().unwrap();
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["found"], false, "{body}");
    assert_eq!(body["search"]["ended"], "gave_way", "{body}");
    let (views, planned) = (body["search"]["views"].as_u64().unwrap(), body["search"]["planned"].as_u64().unwrap());
    assert!(views < planned, "it gave way before seeing every view: {views} of {planned}");
    wait_event(
        &mut rx,
        &mut seen,
        "search_not_found",
        |e| matches!(e, Event::SearchNotFound { reason, .. } if reason.contains("gave way")),
    );
    // The new look ran after it (and searched in turn: this double never confirms).
    let (status, body) = second.join().unwrap();
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["instruction"], "find the clock");
}

#[test]
fn a_stop_ends_a_search_at_once() {
    let app = app_with(true, "E0", |_| {});
    let mut rx = app.core.events.subscribe();
    let look = look_in_background(&app, "find the mug");
    let mut seen = Vec::new();
    wait_event(&mut rx, &mut seen, "the search's first view", |e| matches!(e, Event::SearchView { n: 1, .. }));
    assert_eq!(app.post("/api/v1/stop", &json!({})).status, 200);
    let (status, body) = look.join().unwrap();
    assert_eq!(status, 409, "{body}");
    assert_eq!(body["error"]["code"], "stopped", "{body}");
    wait_event(
        &mut rx,
        &mut seen,
        "search_not_found",
        |e| matches!(e, Event::SearchNotFound { reason, .. } if reason.contains("stop")),
    );
    let Some(Event::SearchNotFound { views, of, .. }) =
        seen.iter().find(|e| matches!(e, Event::SearchNotFound { .. })).cloned()
    else {
        unreachable!()
    };
    assert!(views < of, "stopped before seeing every view: {views} of {of}");
}

#[test]
fn privacy_mode_ends_a_search_at_once() {
    let app = app_with(true, "E0", |_| {});
    let mut rx = app.core.events.subscribe();
    let look = look_in_background(&app, "find the mug");
    let mut seen = Vec::new();
    wait_event(&mut rx, &mut seen, "the search's first view", |e| matches!(e, Event::SearchView { n: 1, .. }));
    let r = app.post("/api/v1/privacy", &json!({"on": true}));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let (status, body) = look.join().unwrap();
    assert_eq!(status, 423, "{body}");
    assert_eq!(body["error"]["code"], "privacy_mode", "{body}");
    wait_event(
        &mut rx,
        &mut seen,
        "search_not_found",
        |e| matches!(e, Event::SearchNotFound { reason, .. } if reason.contains("privacy")),
    );
    let views = seen.iter().filter(|e| matches!(e, Event::SearchView { .. })).count();
    let Some(Event::SearchStarted { views: of, .. }) =
        seen.iter().find(|e| matches!(e, Event::SearchStarted { .. })).cloned()
    else {
        unreachable!()
    };
    assert!(views < of, "privacy ended it before every view: {views} of {of}");
}

/// The memory's hook: views it names are searched first.
#[test]
fn the_search_tries_where_the_memory_last_saw_it_first() {
    let app = app_with(false, "E4", |_| {});
    // Where the mug stands in E4, aimed at by kinematics.
    let u = {
        let w = app.world.lock().unwrap();
        aim_at(&w.model, &app.cfg.arm.limits, &w.object_center("mug").unwrap()).0
    };
    let asked: Arc<Mutex<Vec<String>>> = Arc::default();
    struct Memory(Arc<Mutex<Vec<String>>>, [f64; 4]);
    impl gaze::service::motion::search::SearchPrior for Memory {
        fn last_seen(&self, instruction: &str, _q: &[f32]) -> Vec<[f64; 4]> {
            self.0.lock().unwrap().push(instruction.to_string());
            vec![self.1]
        }
    }
    app.core.motion.set_search_prior(Arc::new(Memory(asked.clone(), u)));
    let body = app.post("/api/v1/look", &json!({"instruction": "find the mug"})).json();
    assert_eq!(body["found"], true, "{body}");
    let max = app.cfg.spnpb.control.max_attempts;
    assert_eq!(body["attempts"].as_array().unwrap().len(), max + 1, "found at the first search view: {body}");
    assert_eq!(body["search"]["from_memory"], 1, "{body}");
    assert_eq!(body["attempts"][max]["method"], "search: last seen here", "{body}");
    assert_eq!(*asked.lock().unwrap(), ["find the mug"]);
}

/// The visual memory is the search's first guess: once a search found the moved mug, the
/// next look for it (whose attempts miss again, where the model believes it stands)
/// searches where the memory saw it first, and finds it at that view.
#[test]
fn the_next_search_starts_where_the_visual_memory_saw_it() {
    let app = app_with(false, "E4", |_| {});
    let max = app.cfg.spnpb.control.max_attempts;
    let first = app.post("/api/v1/look", &json!({"instruction": "find the mug"})).json();
    assert_eq!(first["found"], true, "{first}");
    assert_eq!(first["search"]["from_memory"], 0, "nothing remembered yet: {first}");
    let n = first["attempts"].as_array().unwrap().len() as u64;
    assert!(n > max as u64 + 1, "the coverage took more than one view: {first}");
    app.wait_until("the memory's writer", Duration::from_secs(20), || {
        app.get("/api/v1/memory/status").json()["frames"].as_u64().unwrap() >= n
    });
    // Each view is remembered with the look's instruction and its score.
    let m = app.get("/api/v1/memory?query=the+mug&limit=1").json();
    let best = &m["last_seen"];
    assert_eq!(best["instruction"], "find the mug", "{m}");
    assert_eq!(best["source"], "search", "{m}");
    assert_eq!(best["joints"]["commanded"], first["joints"]["commanded"], "{m}");

    let second = app.post("/api/v1/look", &json!({"instruction": "where is my mug?"})).json();
    assert_eq!(second["found"], true, "{second}");
    let attempts = second["attempts"].as_array().unwrap();
    assert!(attempts[..max].iter().all(|a| a["seen"]["found"] == false), "the attempts miss again: {second}");
    assert_eq!(attempts.len(), max + 1, "found at the search's first view: {second}");
    assert_eq!(attempts[max]["method"], "search: last seen here", "{second}");
    assert_eq!(attempts[max]["commanded"], first["joints"]["commanded"], "{second}");
    assert!(second["search"]["from_memory"].as_u64().unwrap() >= 1, "{second}");
}

/// With `memory_views = 0` the memory is not asked: the search starts from the coverage.
#[test]
fn with_memory_views_zero_the_search_does_not_ask_the_memory() {
    let app = app_with(false, "E4", |c| c.spnpb.control.search.memory_views = 0);
    let first = app.post("/api/v1/look", &json!({"instruction": "find the mug"})).json();
    assert_eq!(first["found"], true, "{first}");
    let n = first["attempts"].as_array().unwrap().len() as u64;
    app.wait_until("the memory's writer", Duration::from_secs(20), || {
        app.get("/api/v1/memory/status").json()["frames"].as_u64().unwrap() >= n
    });
    let second = app.post("/api/v1/look", &json!({"instruction": "find the mug"})).json();
    assert_eq!(second["search"]["from_memory"], 0, "{second}");
    let max = app.cfg.spnpb.control.max_attempts;
    assert!(second["attempts"].as_array().unwrap().len() > max + 1, "the coverage again: {second}");
}

/// The coverage set of the default working range spans joint 1's range in each row,
/// stays within the ranges, and leaves no direction the arm can point the camera at
/// farther than half a field of view (less the overlap) from its nearest view.
#[test]
fn coverage_views_cover_every_reachable_direction() {
    let ranges = [(-165.0, 165.0), (-45.0, 45.0), (-22.5, 0.0), (-22.5, 0.0)];
    for pitch in [0.0, 30.0] {
        let m = ArmModel { mount: CameraMount { pitch_deg: pitch, ..CameraMount::default() }, ..ArmModel::default() };
        let views = m.coverage_views(&ranges, [0.0, 0.0], [60.0, 60.0], 0.25);
        eprintln!("{pitch}°: {} coverage views: {views:?}", views.len());
        assert!(views.len() >= 8 && views.len() <= 60, "{pitch}°: {} views", views.len());
        for v in &views {
            for (j, (lo, hi)) in ranges.iter().enumerate() {
                assert!(v.u[j] >= lo - 1e-9 && v.u[j] <= hi + 1e-9, "{v:?}");
            }
        }
        // Directions the arm reaches, on a grid finer than the coverage's own.
        let mut worst: f64 = 0.0;
        for j1 in (-165..=165).step_by(15) {
            for j2 in (-45..=45).step_by(15) {
                for j3 in [-22.5, -11.0, 0.0] {
                    for j4 in [-22.5, -11.0, 0.0] {
                        let d = m.axis_direction(&[f64::from(j1), f64::from(j2), j3, j4], [0.0, 0.0]);
                        let near = views
                            .iter()
                            .map(|v| gaze::kinematics::axis_angle_deg(d, (v.azimuth_deg, v.elevation_deg)))
                            .fold(f64::INFINITY, f64::min);
                        worst = worst.max(near);
                    }
                }
            }
        }
        // Half the diagonal of a view at 25 % overlap: 0.75·√(30² + 30²) ≈ 32°.
        assert!(worst <= 32.0, "{pitch}°: a reachable direction {worst:.1}° from every view");
    }
    // A joint 1 that cannot turn gives one view per row; none outside the range.
    let fixed = [(10.0, 10.0), (-45.0, 45.0), (-22.5, 0.0), (-22.5, 0.0)];
    let views = ArmModel::default().coverage_views(&fixed, [0.0, 0.0], [60.0, 60.0], 0.25);
    assert!(views.iter().all(|v| v.u[0] == 10.0));
}

fn coverage_of(m: &ArmModel, l: &JointLimits) -> Vec<gaze::kinematics::CoverageView> {
    let ranges = std::array::from_fn(|j| (l.working[j].min, l.working[j].max));
    m.coverage_views(&ranges, l.hold, [60.0, 60.0], 0.25)
}

/// The memory's views come first, in its order (one outside the limits and one where an
/// attempt looked left out); the
/// coverage follows by the model's scores, the views along which the attempts or the
/// memory already looked last; the budget cuts the list.
#[test]
fn the_plan_puts_the_memory_first_then_the_likeliest_views_away_from_those_tried() {
    let (m, l) = (ArmModel::default(), JointLimits::default());
    let views = coverage_of(&m, &l);
    assert!(views.len() > 6);
    let scores: Vec<f64> = (0..views.len()).map(|k| k as f64).collect();
    let tried = [views[views.len() - 1].u];
    // The last one is where an attempt just looked: left out.
    let prior = [[10.0, -20.0, -5.0, -5.0], [500.0, 0.0, 0.0, 0.0], views[views.len() - 2].u, tried[0]];
    let p = gaze::service::motion::search::plan(&m, &l, [60.0, 60.0], &prior, &views, &scores, &tried, usize::MAX);
    assert!(p[0].from_memory && p[0].u == prior[0] && p[1].from_memory && p[1].u == prior[2], "{p:?}");
    assert_eq!(p.iter().filter(|v| v.from_memory).count(), 2);
    // The two highest-scored coverage views were tried or remembered: they, and the views
    // near them, come last; each part by score, highest first; every view is planned.
    let rest: Vec<&gaze::service::motion::search::PlannedView> = p.iter().filter(|v| !v.from_memory).collect();
    assert_eq!(rest.len(), views.len(), "every coverage view is planned");
    let near = rest.iter().position(|v| v.u == views[views.len() - 1].u || v.u == views[views.len() - 2].u).unwrap();
    assert!(near >= views.len() - 4, "the views near those seen come last: at {near} of {}", views.len());
    let (first, last) = rest.split_at(near);
    assert!(first.windows(2).all(|w| w[0].score >= w[1].score), "by score, highest first");
    assert!(last.windows(2).all(|w| w[0].score >= w[1].score), "by score, highest first");
    assert!(first.iter().all(|v| v.u != views[views.len() - 1].u && v.u != views[views.len() - 2].u));
    // Without scores, the coverage's order; the budget is a bound.
    let p = gaze::service::motion::search::plan(&m, &l, [60.0, 60.0], &[], &views, &[], &[], 5);
    assert_eq!(p.iter().map(|v| v.u).collect::<Vec<_>>(), views[..5].iter().map(|v| v.u).collect::<Vec<_>>());
}

/// Every object the search states E4–E8 moved, and every object where E0 has it, covers at
/// least 2 % of the frame in some view of the default coverage (the simulator's truth, the
/// arm settled at each view). Steps of joint 1 widened toward the pole (as 1/cos of the
/// elevation) left a tissue box 300 mm from the base (E8) under 1 % in every view.
#[test]
fn the_default_coverage_shows_every_object_on_the_desk() {
    let cfg = gaze::config::Config::load(Some(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/default.toml"
    ))))
    .unwrap();
    let mut sim = cfg.sim.clone();
    sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
    let l = &cfg.arm.limits;
    let ranges = std::array::from_fn(|j| (l.working[j].min, l.working[j].max));
    let h = sim.camera.hfov_deg;
    let v =
        2.0 * ((h.to_radians() / 2.0).tan() * sim.camera.height as f64 / sim.camera.width as f64).atan().to_degrees();
    let views = ArmModel::default().coverage_views(&ranges, l.hold, [h, v], 0.25);
    let cases = [
        ("E4", "mug"),
        ("E5", "headphones"),
        ("E5", "bottle"),
        ("E6", "tissue box"),
        ("E7", "clock"),
        ("E7", "mug"),
        ("E8", "bottle"),
        ("E8", "headphones"),
        ("E8", "tissue box"),
        ("E0", "mug"),
        ("E0", "headphones"),
        ("E0", "bottle"),
        ("E0", "tissue box"),
        ("E0", "clock"),
    ];
    let mut worst = (f32::INFINITY, "");
    for (env, target) in cases {
        let mut best = 0.0f32;
        for cv in &views {
            let mut c = sim.clone();
            c.env = env.into();
            c.start_angles = *l.target(&cv.u).unwrap().angles();
            let clock = Arc::new(gaze::sim::clock::ManualClock::new());
            let mut w = gaze::sim::SimWorld::new(&c, clock.clone()).unwrap();
            clock.advance(2.0);
            let r = w.render();
            let view = gaze::camera::SimView {
                width: r.image.width(),
                height: r.image.height(),
                ids: r.ids.clone(),
                objects: w.object_names(),
                light: 1.0,
                person: false,
                sight_mm: Vec::new(),
            };
            let s = view.shares().into_iter().find(|(n, _)| n == target).map_or(0.0, |x| x.1);
            best = best.max(s);
        }
        eprintln!("{env} {target}: at most {:.3} of a frame in {} views", best, views.len());
        if best < worst.0 {
            worst = (best, target);
        }
        assert!(best >= 0.02, "{env}: the {target} covers at most {best:.3} of any coverage view's frame");
    }
    eprintln!("worst: {worst:?}");
}
