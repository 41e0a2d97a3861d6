//! `gaze doctor`: checks a configuration against the machine (the arm's port answers and
//! its angles can be read, the camera gives a frame, the vision-language model loads, the
//! model folder is usable) and says what is wrong and how to fix it, and lists what was
//! moved to quarantine. It never moves the arm, and writes only a probe file that it
//! removes again.
//!
//! While `gaze serve` runs, the arm's port (and the webcam) are the daemon's: the doctor
//! then asks the daemon (`GET /api/v1/state`) how they are.

use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::arm::ArmError;
use crate::camera::Camera;
use crate::config::{ArmKind, CameraKind, Config, VlmKind};
use crate::store::quarantine::{self, QUARANTINE_DIR};

/// One check's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    pub what: String,
    pub ok: bool,
    /// Worth a look, not a failure (something was moved to quarantine, a torn tail).
    pub warn: bool,
    pub detail: String,
}

fn check(what: &str, r: Result<String, String>) -> Check {
    match r {
        Ok(detail) => Check { what: what.into(), ok: true, warn: false, detail },
        Err(detail) => Check { what: what.into(), ok: false, warn: false, detail },
    }
}

fn warning(what: &str, detail: String) -> Check {
    Check { what: what.into(), ok: true, warn: true, detail }
}

/// How to reach a running daemon.
#[derive(Debug, Clone, Default)]
pub struct DoctorOptions {
    /// The daemon's base URL; default: from `server.bind`.
    pub url: Option<String>,
}

/// The URL a local client reaches `server.bind` at.
fn local_url(bind: &str) -> String {
    let b = bind.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]");
    format!("http://{b}")
}

/// Asks the daemon for its state.
fn daemon_state(cfg: &Config, opts: &DoctorOptions) -> Result<(String, Value), String> {
    let url = opts.url.clone().unwrap_or_else(|| local_url(&cfg.server.bind));
    let client = crate::api::client::Client::new(&url, cfg.server.token.clone(), Duration::from_secs(5));
    client.get_json("/api/v1/state").map(|v| (url.clone(), v)).map_err(|e| e.to_string())
}

/// The arm as the daemon sees it: ok when online with a fresh reading.
fn arm_from_daemon(url: &str, state: &Value) -> Result<String, String> {
    let arm = &state["arm"];
    let name = arm["name"].as_str().unwrap_or("the arm");
    if arm["status"]["online"] != true {
        let why = arm["status"]["detail"].as_str().unwrap_or("no reason given");
        return Err(format!("the daemon at {url} holds the port and says {name} is offline: {why}"));
    }
    match (arm["measured"].as_array(), arm["reading_age_ms"].as_f64()) {
        (Some(a), Some(age)) if age < 2000.0 => Ok(format!(
            "the daemon at {url} holds the port (asked it instead): {name} online, angles [{}]° read {age:.0} ms ago",
            a.iter().map(|v| format!("{:.2}", v.as_f64().unwrap_or(f64::NAN))).collect::<Vec<_>>().join(", ")
        )),
        (_, age) => Err(format!(
            "the daemon at {url} holds the port and says {name} is online, but its angles are unreadable{}",
            age.map(|a| format!(" (last reading {:.1} s ago)", a / 1e3)).unwrap_or_default()
        )),
    }
}

/// The camera as the daemon sees it.
fn camera_from_daemon(url: &str, state: &Value) -> Result<String, String> {
    let cam = &state["camera"];
    let name = cam["name"].as_str().unwrap_or("the camera");
    if cam["status"]["online"] == true {
        Ok(format!("the daemon at {url} holds it (asked it instead): {name} online"))
    } else {
        Err(format!(
            "the daemon at {url} says {name} is offline: {}",
            cam["status"]["detail"].as_str().unwrap_or("no reason given")
        ))
    }
}

/// What was moved to quarantine under `model_dir`, and damage a read of the dataset
/// store finds (it changes nothing, so it is safe while the daemon runs).
fn quarantine_checks(model_dir: &Path) -> Vec<Check> {
    let mut out = vec![];
    for q in [model_dir.join(QUARANTINE_DIR), model_dir.join("dataset").join(QUARANTINE_DIR)] {
        for e in quarantine::list(&q) {
            out.push(warning("quarantined", format!("{}: {}", e.path.display(), e.reason)));
        }
    }
    let data = model_dir.join("dataset");
    if data.join("store.json").exists() {
        match crate::store::Store::open(&data) {
            Ok((_, report)) => {
                for f in report.findings() {
                    out.push(warning("dataset store", f));
                }
            }
            Err(e) => out.push(check("dataset store", Err(format!("{}: {e}", data.display())))),
        }
    }
    if out.is_empty() {
        out.push(check("quarantine", Ok(format!("nothing moved aside under {}", model_dir.display()))));
    }
    out
}

/// The vision-language model, and the real CLIP weights in `vlm.clip_dir`: whether they
/// are there, where they came from, their sha256 against what their install recorded, and
/// whether they load. With the oracle, weights are not needed: their problems are warnings.
fn vlm_checks(cfg: &Config) -> Vec<Check> {
    use crate::vlm::clip::{fetch, Clip};
    let dir = &cfg.vlm.clip_dir;
    let needed = cfg.vlm.kind == VlmKind::Clip;
    let mut out = vec![];
    if !needed {
        out.push(check("vision-language model", Ok("the simulator's oracle (no weights needed)".into())));
    }
    let bad =
        |detail: String| if needed { check("CLIP weights", Err(detail)) } else { warning("CLIP weights", detail) };
    let ins = match fetch::inspect(dir) {
        Ok(i) => i,
        Err(e) => {
            out.push(bad(e.to_string()));
            return out;
        }
    };
    if !ins.present {
        let none = format!(
            "none in {} (`gaze clip fetch` fetches {} there, scripts/fetch-clip.sh in a checkout; GAZE_CLIP_ENDPOINT names a mirror)",
            dir.display(),
            fetch::VIT_B32_REPO
        );
        out.push(if needed {
            check("CLIP weights", Err(none))
        } else {
            check("CLIP weights", Ok(format!("{none}; the oracle needs none")))
        });
        return out;
    }
    let origin = match &ins.manifest {
        Some(m) => format!(
            "{} at {}{}",
            m.repo,
            m.commit.as_deref().unwrap_or(&m.revision),
            if m.weights_from == "model.safetensors" {
                String::new()
            } else {
                format!(", converted from {}", m.weights_from)
            }
        ),
        None => format!("not installed by gaze clip fetch (no {})", fetch::MANIFEST),
    };
    let hashes = ins
        .files
        .iter()
        .map(|(f, now, was)| {
            format!("{f} sha256 {now}{}", if was.is_none() { " (not recorded at install)" } else { "" })
        })
        .collect::<Vec<_>>()
        .join(", ");
    let head = format!("{}: {origin}; {hashes}", dir.display());
    let changed = ins.changed();
    if !changed.is_empty() {
        out.push(bad(format!(
            "{head}: {} differ(s) from the sha256 recorded in {} at install (changed or damaged since; \
             `gaze clip fetch --force` fetches them again)",
            changed.join(", "),
            fetch::SHA256SUMS
        )));
    }
    let load = Clip::load(dir).map(|c| {
        let v = &c.config().vision_config;
        format!(
            "{}-d embeddings, vision {}×{} patches of {} px",
            c.dim(),
            c.config().grid(),
            c.config().grid(),
            v.patch_size
        )
    });
    match (needed, load) {
        (true, load) => {
            if changed.is_empty() {
                out.push(check("CLIP weights", Ok(head)));
            }
            out.push(check(
                "vision-language model",
                load.map(|what| format!("CLIP loads from {}: {what}", dir.display())).map_err(|e| e.to_string()),
            ));
        }
        (false, Ok(what)) if changed.is_empty() => {
            out.push(check("CLIP weights", Ok(format!("{head}; they load ({what})"))))
        }
        (false, Ok(_)) => {}
        (false, Err(e)) => out.push(warning("CLIP weights", format!("{head}; they do not load: {e}"))),
    }
    out
}

fn first_frame(cam: &mut dyn Camera, within: Duration) -> Result<String, String> {
    let end = Instant::now() + within;
    loop {
        match cam.capture() {
            Ok(f) => return Ok(format!("{} gives {}×{} frames", cam.name(), f.image.width(), f.image.height())),
            Err(e) if Instant::now() >= end => return Err(e.to_string()),
            Err(_) => std::thread::sleep(Duration::from_millis(200)),
        }
    }
}

/// Runs every check the configuration calls for.
pub fn run(cfg: &Config) -> Vec<Check> {
    run_with(cfg, &DoctorOptions::default())
}

/// [`run`], reaching a running daemon as `opts` says.
pub fn run_with(cfg: &Config, opts: &DoctorOptions) -> Vec<Check> {
    let mut out = Vec::new();
    let mut daemon: Option<(String, Value)> = None;
    match cfg.arm.kind {
        ArmKind::Sim => out.push(check(
            "arm",
            crate::sim::SimWorld::new(&cfg.sim, std::sync::Arc::new(crate::sim::clock::ManualClock::new()))
                .map(|w| format!("simulator, scene {} in state {} / {}", w.scene.spec.name, w.env.env, w.body))
                .map_err(|e| e.to_string()),
        )),
        ArmKind::Mycobot => {
            let mut mc = cfg.arm.mycobot.clone();
            mc.limits = cfg.arm.limits.clone();
            let arm = match crate::arm::mycobot::probe(&mc) {
                Ok(r) => {
                    let power = r.powered.map_or("unknown".into(), |p| if p { "on".to_string() } else { "off".into() });
                    let head = format!(
                        "MyCobot on {} at {} baud answers: firmware {:.1}, power {power}",
                        r.port, r.baud, r.firmware
                    );
                    match (r.angles, r.angles_error) {
                        (Some(a), _) => Ok(format!("{head}, angles {a:?}")),
                        (None, why) => Err(format!(
                            "{head}, but its angles are unreadable: {} (check the servo cables and the \
                             firmware; an arm whose angles cannot be read cannot be used)",
                            why.unwrap_or_else(|| "no reply".into())
                        )),
                    }
                }
                Err(ArmError::PortBusy(why)) => match daemon_state(cfg, opts) {
                    Ok((url, state)) => {
                        let r = arm_from_daemon(&url, &state);
                        daemon = Some((url, state));
                        r
                    }
                    Err(e) => Err(format!(
                        "{why}; no gaze daemon answered either ({e}): stop the program that holds the port, or \
                         give the daemon's address with --url"
                    )),
                },
                Err(e) => Err(e.to_string()),
            };
            out.push(check("arm", arm));
        }
    }
    let camera = match cfg.camera.kind {
        CameraKind::Sim => Ok("the simulated camera renders the simulated arm's view".to_string()),
        // The daemon holds the arm, so the webcam too: ask it rather than fight over it.
        _ if daemon.is_some() => daemon.as_ref().map_or(Err(String::new()), |(u, s)| camera_from_daemon(u, s)),
        CameraKind::V4l => crate::camera::v4l::V4lCamera::new(cfg.camera.v4l.clone())
            .map_err(|e| e.to_string())
            .and_then(|mut c| first_frame(&mut c, Duration::from_secs(5))),
        CameraKind::Http => match &cfg.camera.http {
            None => Err("camera.kind = \"http\" needs a [camera.http] table with a url".into()),
            Some(h) => crate::camera::http::HttpCamera::new(h.clone())
                .map_err(|e| e.to_string())
                .and_then(|mut c| first_frame(&mut c, Duration::from_secs(5))),
        },
    };
    out.push(check("camera", camera));
    out.extend(vlm_checks(cfg));
    let dir = &cfg.model.dir;
    let models = std::fs::create_dir_all(dir)
        .and_then(|_| {
            let probe = dir.join(".gaze-doctor");
            std::fs::write(&probe, b"ok")?;
            std::fs::remove_file(&probe)
        })
        .map(|_| {
            let n = std::fs::read_dir(dir)
                .map(|d| d.flatten().filter(|e| e.path().extension().is_some_and(|x| x == "safetensors")).count())
                .unwrap_or(0);
            format!("{} is writable and holds {n} model(s)", dir.display())
        })
        .map_err(|e| format!("{} is not writable: {e} (set model.dir)", dir.display()));
    out.push(check("model folder", models));
    out.extend(quarantine_checks(dir));
    out
}
