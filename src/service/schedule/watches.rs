//! Watches: "tell me when someone is at the desk".
//!
//! A watch points the camera where its instruction says (the instruction layer and the
//! VLM, as any look), remembers those joints, and every `every_s` seconds goes back there
//! if something else moved the arm, takes a settled frame and scores it against the
//! condition's text embedding (cosine, the VLM's own: CLIP in real use, the oracle in the
//! simulator). The first [`CALIBRATION`] checks set the baseline (the condition is taken
//! as false then); it fires when the score rises [`margin`] above the baseline, and re-arms
//! only when the score falls back below the baseline plus half the margin (hysteresis), so
//! it fires once per change, not on every frame. A firing is a `watch_fired` event (with
//! the snapshot's URL) for the WebSocket, webhooks and MQTT.
//!
//! Watches give way: a check is put off while the arm is busy, while a patrol runs, and
//! for `service.watch_pause_s` after any direct request (a look, a pose, a preset), and
//! no check runs in privacy mode. They are stored in `<model.dir>/watches/watches.json`
//! (atomically, on every change but the scores), with the frame of their last firing.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::arm::N_CONTROLLED;
use crate::service::events::Event;
use crate::service::{Core, ServiceError};

/// Checks that set a watch's baseline.
pub const CALIBRATION: usize = 3;

/// The least a watch's interval may be, seconds.
pub const MIN_INTERVAL_S: f64 = 2.0;

/// How far above the baseline the score must rise to fire: 3 standard deviations of the
/// calibration scores, at least 0.02 (cosine).
pub fn margin(calibration: &[f64]) -> f64 {
    let n = calibration.len().max(1) as f64;
    let mean = calibration.iter().sum::<f64>() / n;
    let var = calibration.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / n;
    (3.0 * var.sqrt()).max(0.02)
}

/// `POST /watches`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct WatchSpec {
    /// Where to look, as any instruction ("look at the desk", a preset's name).
    pub instruction: String,
    /// What to tell about, e.g. "a person at the desk".
    pub condition: String,
    /// Seconds between checks; at least 2. Default 10.
    #[serde(default = "default_every")]
    pub every_s: f64,
    /// Ends this many seconds after it was made. Default: no end in time.
    #[serde(default)]
    pub for_s: Option<f64>,
    /// Ends after firing this many times. Default: no end in count.
    #[serde(default)]
    pub max_fires: Option<u32>,
}

fn default_every() -> f64 {
    10.0
}

/// A watch and where it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Watch {
    pub id: u64,
    #[serde(flatten)]
    pub spec: WatchSpec,
    /// When it was made, Unix seconds.
    pub created_at: f64,
    /// When it ends (from `for_s`), Unix seconds.
    pub until: Option<f64>,
    /// `active`, or `ended` (time or count reached).
    pub status: String,
    /// The joints its instruction led to (absent until the first check).
    pub joints: Option<[f64; N_CONTROLLED]>,
    /// Scores of the calibration checks.
    pub calibration: Vec<f64>,
    /// The score the last check saw.
    pub last_score: Option<f64>,
    /// The score at which it fires (once calibrated).
    pub threshold: Option<f64>,
    /// Whether the next rise above the threshold fires (false after a firing, until the
    /// score falls back).
    pub armed: bool,
    pub fires: u32,
    pub last_fired_at: Option<f64>,
    /// The frame of the last firing.
    pub snapshot_url: Option<String>,
    /// The chat a firing is told to, for a watch started from a chat bot.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub notify: Option<ChatTarget>,
}

/// Where a chat bot tells a watch's firings: the platform and its chat or channel id.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct ChatTarget {
    /// `telegram`, `slack` or `discord`.
    pub platform: String,
    /// Telegram's chat id, Slack's or Discord's channel id.
    pub to: String,
}

impl Watch {
    /// Takes one check's score: calibration first, then firing and re-arming with
    /// hysteresis. Returns whether it fired.
    fn observe(&mut self, score: f64) -> bool {
        self.last_score = Some(score);
        let base = |c: &[f64]| c.iter().sum::<f64>() / c.len() as f64;
        if self.calibration.len() < CALIBRATION {
            self.calibration.push(score);
            if self.calibration.len() == CALIBRATION {
                self.threshold = Some(base(&self.calibration) + margin(&self.calibration));
            }
            return false;
        }
        let Some(on) = self.threshold else { return false };
        let b = base(&self.calibration);
        if self.armed && score >= on {
            self.armed = false;
            self.fires += 1;
            self.last_fired_at = Some(crate::service::jobs::unix_now());
            self.snapshot_url = Some(format!("/api/v1/watches/{}/snapshot.jpg", self.id));
            if self.spec.max_fires.is_some_and(|m| self.fires >= m) {
                self.status = "ended".into();
            }
            return true;
        }
        if !self.armed && score <= b + (on - b) / 2.0 {
            self.armed = true;
        }
        false
    }
}

#[derive(Debug, Default, Serialize, Deserialize)]
struct WatchFile {
    watches: Vec<Watch>,
    next_id: u64,
}

/// The watches, stored.
#[derive(Debug)]
pub struct Watches {
    dir: PathBuf,
    inner: Mutex<WatchFile>,
    max: usize,
}

impl Watches {
    /// Opens (or starts) the watches in `dir`, removing the temporary files interrupted
    /// writes left there.
    pub fn open(dir: &Path, max: usize) -> Watches {
        crate::store::quarantine::clear_atomic_temps(dir);
        let inner = crate::store::read_json_or_set_aside(&dir.join("watches.json")).ok().flatten().unwrap_or_default();
        Watches { dir: dir.to_path_buf(), inner: Mutex::new(inner), max }
    }

    fn write(&self, f: &WatchFile) -> Result<(), ServiceError> {
        std::fs::create_dir_all(&self.dir)
            .map_err(|e| ServiceError::Internal(format!("creating {}: {e}", self.dir.display())))?;
        crate::store::write_atomic(&self.dir.join("watches.json"), &serde_json::to_vec_pretty(f).expect("serializes"))
            .map_err(|e| ServiceError::Internal(format!("storing the watches: {e}")))
    }

    pub fn list(&self) -> Vec<Watch> {
        self.inner.lock().expect("watches").watches.clone()
    }

    pub fn get(&self, id: u64) -> Result<Watch, ServiceError> {
        self.list()
            .into_iter()
            .find(|w| w.id == id)
            .ok_or_else(|| ServiceError::NotFound(format!("there is no watch {id}")))
    }

    /// Adds a checked spec.
    pub fn add(&self, spec: WatchSpec) -> Result<Watch, ServiceError> {
        let mut f = self.inner.lock().expect("watches");
        let active = f.watches.iter().filter(|w| w.status == "active").count();
        if active >= self.max {
            return Err(ServiceError::TooMany(format!(
                "{active} watches are active, the most allowed (service.max_watches); cancel one first"
            )));
        }
        let now = crate::service::jobs::unix_now();
        f.next_id += 1;
        let w = Watch {
            id: f.next_id,
            until: spec.for_s.map(|s| now + s),
            spec,
            created_at: now,
            status: "active".into(),
            joints: None,
            calibration: vec![],
            last_score: None,
            threshold: None,
            armed: true,
            fires: 0,
            last_fired_at: None,
            snapshot_url: None,
            notify: None,
        };
        f.watches.push(w.clone());
        // Ended watches beyond the last 32 are forgotten.
        let ended = f.watches.iter().filter(|w| w.status != "active").count();
        if ended > 32 {
            let mut drop = ended - 32;
            f.watches.retain(|w| {
                let keep = w.status == "active" || drop == 0;
                if !keep {
                    drop -= 1;
                }
                keep
            });
        }
        self.write(&f)?;
        Ok(w)
    }

    /// Cancels (removes) a watch.
    pub fn cancel(&self, id: u64) -> Result<Watch, ServiceError> {
        let mut f = self.inner.lock().expect("watches");
        let i = f
            .watches
            .iter()
            .position(|w| w.id == id)
            .ok_or_else(|| ServiceError::NotFound(format!("there is no watch {id}")))?;
        let w = f.watches.remove(i);
        self.write(&f)?;
        let _ = std::fs::remove_file(self.snapshot_path(id));
        Ok(w)
    }

    /// Tells the watch's firings to a chat.
    pub fn set_notify(&self, id: u64, to: ChatTarget) -> Result<(), ServiceError> {
        self.update(id, |w| ((), w.notify.replace(to.clone()).as_ref() != Some(&to)))
            .ok_or_else(|| ServiceError::NotFound(format!("there is no watch {id}")))
    }

    /// Changes a watch; `change` returns its result and whether to store the list.
    fn update<R>(&self, id: u64, change: impl FnOnce(&mut Watch) -> (R, bool)) -> Option<R> {
        let mut f = self.inner.lock().expect("watches");
        let w = f.watches.iter_mut().find(|w| w.id == id)?;
        let (r, persist) = change(w);
        if persist {
            if let Err(e) = self.write(&f) {
                tracing::warn!("watch {id}: {e}");
            }
        }
        Some(r)
    }

    fn snapshot_path(&self, id: u64) -> PathBuf {
        self.dir.join(format!("watch-{id}.jpg"))
    }

    /// The frame of a watch's last firing.
    pub fn snapshot(&self, id: u64) -> Result<axum::body::Bytes, ServiceError> {
        self.get(id)?;
        std::fs::read(self.snapshot_path(id))
            .map(axum::body::Bytes::from)
            .map_err(|_| ServiceError::NotFound(format!("watch {id} has no frame of a firing (yet)")))
    }
}

/// Checks a spec from the API (or the chat).
pub fn check_spec(core: &Core, spec: &WatchSpec) -> Result<(), ServiceError> {
    check_fields(spec, core.cfg.service.max_instruction_chars)
}

/// [`check_spec`] with instructions of at most `max` characters.
fn check_fields(spec: &WatchSpec, max: usize) -> Result<(), ServiceError> {
    for (what, t) in [("instruction", &spec.instruction), ("condition", &spec.condition)] {
        let n = t.trim().chars().count();
        if n == 0 || n > max {
            return Err(ServiceError::Invalid(format!("the watch's {what} must have 1–{max} characters, not {n}")));
        }
        if crate::service::motion::instruction::has_control(t.trim()) {
            return Err(ServiceError::Invalid(format!(
                "the watch's {what} contains control characters; send plain text"
            )));
        }
    }
    if !(spec.every_s.is_finite() && spec.every_s >= MIN_INTERVAL_S && spec.every_s <= 86_400.0) {
        return Err(ServiceError::Invalid(format!(
            "every_s must be within {MIN_INTERVAL_S}–86400 seconds (a watch checks at most every {MIN_INTERVAL_S} s)"
        )));
    }
    if spec.for_s.is_some_and(|s| !(s.is_finite() && s > 0.0)) {
        return Err(ServiceError::Invalid("for_s must be a positive number of seconds".into()));
    }
    if spec.max_fires == Some(0) {
        return Err(ServiceError::Invalid("max_fires must be at least 1".into()));
    }
    Ok(())
}

/// Checks and adds a watch, and says so (the one path of `POST /watches` and "tell me
/// when …").
pub fn start(core: &Core, spec: WatchSpec) -> Result<Watch, ServiceError> {
    core.privacy.refuse()?;
    // Kept trimmed, as an instruction is.
    let spec =
        WatchSpec { instruction: spec.instruction.trim().into(), condition: spec.condition.trim().into(), ..spec };
    check_spec(core, &spec)?;
    let w = core.watches.add(spec)?;
    core.events.send(Event::WatchCreated {
        id: w.id,
        instruction: w.spec.instruction.clone(),
        condition: w.spec.condition.clone(),
    });
    Ok(w)
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| f64::from(*x) * f64::from(*y)).sum();
    let n = |v: &[f32]| v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt().max(1e-12);
    dot / (n(a) * n(b))
}

/// Runs the watches until shutdown.
pub async fn run(core: Arc<Core>) {
    let mut shutdown = core.shutdown.clone();
    let mut next_check: std::collections::HashMap<u64, tokio::time::Instant> = Default::default();
    loop {
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_millis(250)) => {}
            _ = crate::service::stopped(&mut shutdown) => return,
        }
        let now = tokio::time::Instant::now();
        let watches = core.watches.list();
        next_check.retain(|id, _| watches.iter().any(|w| w.id == *id));
        for w in watches.into_iter().filter(|w| w.status == "active") {
            if w.until.is_some_and(|u| crate::service::jobs::unix_now() > u) {
                core.watches.update(w.id, |w| ((), std::mem::replace(&mut w.status, "ended".into()) != "ended"));
                core.events.send(Event::WatchEnded { id: w.id, reason: "its time is up".into() });
                continue;
            }
            if next_check.get(&w.id).is_some_and(|t| *t > now) {
                continue;
            }
            let paused =
                core.views.since_direct().is_some_and(|d| d < Duration::from_secs_f64(core.cfg.service.watch_pause_s));
            if core.privacy.is_on()
                || core.motion.busy()
                || paused
                || core.patrols.running()
                || core.brain.view().model.is_none()
            {
                next_check.insert(w.id, now + Duration::from_secs(1));
                continue;
            }
            next_check.insert(w.id, now + Duration::from_secs_f64(w.spec.every_s));
            if let Err(e) = check(&core, &w).await {
                tracing::debug!("watch {}: check put off: {e}", w.id);
                next_check.insert(w.id, now + Duration::from_secs(1));
            }
        }
    }
}

/// One check of a watch: position, frame, score, state.
async fn check(core: &Arc<Core>, w: &Watch) -> Result<(), ServiceError> {
    match w.joints {
        Some(u) => {
            let at = core.arm.snapshot().commanded;
            if at.is_none_or(|c| c.iter().zip(&u).any(|(a, b)| (a - b).abs() > 0.05)) {
                let s = crate::service::motion::submit_view(
                    core,
                    format!("watch {}: {}", w.id, w.spec.instruction),
                    crate::service::motion::ViewTarget::Joints(u),
                    false,
                )?;
                s.result.await.map_err(|_| ServiceError::ShuttingDown)??;
            }
        }
        None => {
            let r = match crate::service::motion::submit_instruction_as(core, w.spec.instruction.clone(), false, false)
                .await?
            {
                crate::service::motion::Submitted::Look(s) => {
                    s.result.await.map_err(|_| ServiceError::ShuttingDown)??
                }
                crate::service::motion::Submitted::Saved { .. } | crate::service::motion::Submitted::Watching(_) => {
                    return Err(ServiceError::Invalid(
                        "a watch's instruction must say where to look, not save a preset or start a watch".into(),
                    ))
                }
            };
            core.watches.update(w.id, |x| ((), x.joints.replace(r.joints.commanded).is_none()));
        }
    }
    let settled = tokio::time::Instant::now();
    let shot = core.camera.frame_after(settled, Duration::from_secs(5)).await?;
    if shot.private {
        return Ok(());
    }
    let q = core.vlm.embed_text(&w.spec.condition).await?;
    let v = core.vlm.embed_frame(shot.frame.clone()).await?;
    let score = cosine(&q, &v);
    let arm = core.arm.snapshot();
    if let Some(measured) = arm.measured {
        let commanded = arm.commanded.unwrap_or([measured[0], measured[1], measured[2], measured[3]]);
        let joints = crate::service::motion::Joints { commanded, measured };
        crate::service::memory::remember(core, crate::service::memory::Source::Watch, &shot, &v, joints, None);
    }
    let fired = core.watches.update(w.id, |x| {
        let (calibrating, was_armed) = (x.calibration.len() < CALIBRATION, x.armed);
        let fired = x.observe(score);
        // Scores alone are not stored; calibration, firings and re-arming are.
        let persist = calibrating || fired || x.armed != was_armed;
        (fired.then(|| x.clone()), persist)
    });
    if let Some(x) = fired.flatten() {
        let _ = crate::store::write_atomic(&core.watches.snapshot_path(x.id), &shot.jpeg());
        tracing::info!(
            "watch {}: \"{}\" (score {score:.3} ≥ {:.3})",
            x.id,
            x.spec.condition,
            x.threshold.unwrap_or(0.0)
        );
        core.events.send(Event::WatchFired {
            id: x.id,
            condition: x.spec.condition.clone(),
            score,
            threshold: x.threshold.unwrap_or(f64::NAN),
            fires: x.fires,
            snapshot_url: x.snapshot_url.clone().unwrap_or_default(),
        });
        if x.status == "ended" {
            core.events.send(Event::WatchEnded { id: x.id, reason: format!("it fired {} time(s)", x.fires) });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_margin_is_three_sigma_at_least_two_hundredths() {
        assert_eq!(margin(&[0.5, 0.5, 0.5]), 0.02);
        let m = margin(&[0.4, 0.5, 0.6]);
        assert!((m - 3.0 * (0.02f64 / 3.0).sqrt()).abs() < 1e-12, "{m}");
    }

    #[test]
    fn watches_are_stored_bounded_and_cancelled() {
        let dir = tempfile::tempdir().unwrap();
        let w = Watches::open(dir.path(), 2);
        let spec = WatchSpec {
            instruction: "desk".into(),
            condition: "a person".into(),
            every_s: 5.0,
            for_s: None,
            max_fires: None,
        };
        let a = w.add(spec.clone()).unwrap();
        w.add(spec.clone()).unwrap();
        assert!(matches!(w.add(spec.clone()), Err(ServiceError::TooMany(_))));
        let w = Watches::open(dir.path(), 2);
        assert_eq!(w.list().len(), 2);
        w.cancel(a.id).unwrap();
        assert!(matches!(w.cancel(a.id), Err(ServiceError::NotFound(_))));
        let b = w.add(spec).unwrap();
        assert!(b.id > a.id + 1, "ids are not reused");
    }

    #[test]
    fn a_condition_or_instruction_with_control_characters_is_refused() {
        let ok = WatchSpec {
            instruction: "look at the desk".into(),
            condition: "a person at the desk".into(),
            every_s: 10.0,
            for_s: None,
            max_fires: None,
        };
        assert!(check_fields(&ok, 200).is_ok());
        for bad in ["a person\nat the desk", "a person\u{1b}[2J", "nul\0", "tab\there", "del\u{7f}"] {
            let e = check_fields(&WatchSpec { condition: bad.into(), ..ok.clone() }, 200).unwrap_err();
            assert!(e.to_string().contains("condition contains control characters"), "{bad:?}: {e}");
            let e = check_fields(&WatchSpec { instruction: bad.into(), ..ok.clone() }, 200).unwrap_err();
            assert!(e.to_string().contains("instruction contains control characters"), "{bad:?}: {e}");
        }
        // Spaces around it are trimmed, as an instruction's are, and other text is plain text.
        assert!(check_fields(&WatchSpec { condition: "  the cat ‘Mia’ 🐈 \n".into(), ..ok }, 200).is_ok());
    }

    #[test]
    fn every_store_clears_stale_temporaries_when_it_opens() {
        use crate::service::motion::looks::LookHistory;
        use crate::service::schedule::patrols::Patrols;
        use crate::service::views::Presets;
        let root = tempfile::tempdir().unwrap();
        // What a `kill -9` during each store's saves leaves: `store::write_atomic`'s
        // temporaries, beside a file that must stay.
        let plant = |sub: &str, keep: &str, temps: &[&str]| {
            let d = root.path().join(sub);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join(keep), b"keep").unwrap();
            for t in temps {
                std::fs::write(d.join(t), b"half a file").unwrap();
            }
            d
        };
        let presets =
            plant("presets", "notes.txt", &[".presets.json.tmp-4242", ".thumb-3.jpg.tmp-4242", ".thumb-4.jpg.tmp-17"]);
        let watches = plant("watches", "notes.txt", &[".watches.json.tmp-99", ".watch-2.jpg.tmp-99"]);
        let patrols = plant("patrols", "notes.txt", &[".patrols.json.tmp-5", ".snap-7.jpg.tmp-5"]);
        let looks = plant("looks", "notes.txt", &[".12.json.tmp-8", ".12.jpg.tmp-8"]);
        let _ = Presets::open(&presets);
        let _ = Watches::open(&watches, 4);
        let _ = Patrols::open(&patrols, 4, 10, 1 << 20);
        let _ = LookHistory::open(&looks, 10);
        for d in [presets, watches, patrols, looks] {
            let left: Vec<String> =
                std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
            assert_eq!(left, ["notes.txt"], "{}", d.display());
        }
    }
}
