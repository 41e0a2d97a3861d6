//! `gaze doctor`: checks a configuration against the machine (the arm's port answers, the
//! camera gives a frame, the vision-language model loads, the model folder is usable) and
//! says what is wrong and how to fix it. It never moves the arm.

use std::time::{Duration, Instant};

use crate::camera::Camera;
use crate::config::{ArmKind, CameraKind, Config, VlmKind};

/// One check's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    pub what: String,
    pub ok: bool,
    pub detail: String,
}

fn check(what: &str, r: Result<String, String>) -> Check {
    match r {
        Ok(detail) => Check { what: what.into(), ok: true, detail },
        Err(detail) => Check { what: what.into(), ok: false, detail },
    }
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
    let mut out = Vec::new();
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
            out.push(check(
                "arm",
                crate::arm::mycobot::probe(&mc)
                    .map(|r| {
                        format!(
                            "MyCobot on {} at {} baud answers: firmware {:.1}, power {}, angles {}",
                            r.port,
                            r.baud,
                            r.firmware,
                            r.powered.map_or("unknown".into(), |p| if p { "on".to_string() } else { "off".into() }),
                            r.angles.map_or("unreadable".into(), |a| format!("{a:?}"))
                        )
                    })
                    .map_err(|e| e.to_string()),
            ));
        }
    }
    let camera = match cfg.camera.kind {
        CameraKind::Sim => Ok("the simulated camera renders the simulated arm's view".to_string()),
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
    let vlm = match cfg.vlm.kind {
        VlmKind::Oracle => Ok("the simulator's oracle (no weights needed)".to_string()),
        VlmKind::Clip => crate::vlm::clip::Clip::load(&cfg.vlm.clip_dir)
            .map(|_| format!("CLIP loads from {}", cfg.vlm.clip_dir.display()))
            .map_err(|e| e.to_string()),
    };
    out.push(check("vision-language model", vlm));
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
    out
}
