//! Privacy mode (`<model.dir>/privacy.json`): whether the camera is covered. The flag goes
//! up before the file is written and the arm parks; the file is read at start, so a restart
//! never turns the camera back on; privacy hours switch it by the clock.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::arm::N_CONTROLLED;
use crate::service::ServiceError;

/// Whether privacy mode is on, as stored (and as `GET /privacy` shows it, with a warning
/// while it could not be stored).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PrivacyState {
    pub on: bool,
    /// When it last changed, Unix seconds.
    pub since: f64,
    /// Whether privacy hours turned it on (so that their end turns it off, also after a
    /// restart in between).
    #[serde(default)]
    pub by_schedule: bool,
    /// Set while the state in force could not be stored (`privacy.json` could not be
    /// written): why, and what a restart would start with. Never stored.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warning: Option<String>,
}

/// How often a state that could not be stored is written again.
pub const PRIVACY_STORE_RETRY: std::time::Duration = std::time::Duration::from_secs(5);

#[derive(Debug)]
struct PrivacyInner {
    /// The state in force (its `warning` unset).
    state: PrivacyState,
    /// Why the state in force is not stored, while it is not.
    unstored: Option<String>,
    /// Whether what is stored (what a restart reads) means on: an unreadable file does.
    stored_on: bool,
}

/// Privacy mode: a flag the camera task, the motion paths and the API read, stored in
/// `privacy.json`. The flag never waits for the disk: turning it on raises the flag first
/// and stores afterwards; a state that could not be stored is kept in force, reported
/// (`warning`) and written again every [`PRIVACY_STORE_RETRY`] ([`run_privacy_store`]) and
/// at the next switch.
#[derive(Debug)]
pub struct Privacy {
    file: PathBuf,
    inner: Mutex<PrivacyInner>,
    on: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

/// What a switch did: whether it changed the state, and why the new state could not be
/// stored (then it is in force anyway and retried).
#[derive(Debug, Clone, PartialEq)]
pub struct PrivacySet {
    pub changed: bool,
    pub store_error: Option<String>,
}

impl Privacy {
    /// Reads the stored state. Only a missing file means off: a file that cannot be read
    /// (a directory, a dangling symlink, EACCES, EIO) or parsed counts as on, logged, so
    /// that a damaged or unreachable file never turns the camera back on.
    pub fn open(dir: &Path) -> Privacy {
        let file = dir.join("privacy.json");
        let on_unreadable = |why: String| {
            tracing::error!(
                "{}: {why}: privacy mode is on (the camera stays covered) until it is turned off",
                file.display()
            );
            PrivacyState { on: true, since: crate::service::jobs::unix_now(), ..PrivacyState::default() }
        };
        let state = match std::fs::read(&file) {
            Ok(bytes) => serde_json::from_slice::<PrivacyState>(&bytes)
                .map(|s| PrivacyState { warning: None, ..s })
                .unwrap_or_else(|e| on_unreadable(format!("damaged ({e})"))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => match std::fs::symlink_metadata(&file) {
                // Not found through a link that is there: a dangling symlink.
                Ok(_) => on_unreadable(format!("a link to nothing ({e})")),
                Err(_) => PrivacyState::default(),
            },
            Err(e) => on_unreadable(format!("cannot be read ({e})")),
        };
        let on = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(state.on));
        let stored_on = state.on;
        Privacy { file, inner: Mutex::new(PrivacyInner { state, unstored: None, stored_on }), on }
    }

    pub fn is_on(&self) -> bool {
        self.on.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// The flag the camera task reads.
    pub fn flag(&self) -> std::sync::Arc<std::sync::atomic::AtomicBool> {
        self.on.clone()
    }

    /// The state in force, with a warning while it is not stored.
    pub fn state(&self) -> PrivacyState {
        let g = self.inner.lock().expect("privacy");
        PrivacyState { warning: g.unstored.as_ref().map(|e| Self::warning(&g, e)), ..g.state.clone() }
    }

    fn warning(g: &PrivacyInner, error: &str) -> String {
        let now = if g.state.on { "on: the camera is covered" } else { "off, as asked" };
        let restart = match (g.state.on, g.stored_on) {
            (true, true) => "a restart before then still starts with privacy mode on (the state last stored)",
            (true, false) => "a restart before then starts with privacy mode off (the state last stored)",
            (false, true) => {
                "a restart before then comes back with privacy mode on (the state last stored): it fails closed"
            }
            (false, false) => "a restart before then starts with privacy mode off (the state last stored)",
        };
        format!(
            "privacy mode is {now}, but that could not be stored ({error}); it is stored again every {} s until \
             that works, and {restart}",
            PRIVACY_STORE_RETRY.as_secs()
        )
    }

    /// Writes the state in force; `Err`: why not (remembered for [`Privacy::state`]).
    fn store(&self, g: &mut PrivacyInner) -> Result<(), String> {
        let bytes = serde_json::to_vec_pretty(&g.state).expect("serializes");
        let result = (|| {
            if let Some(dir) = self.file.parent() {
                std::fs::create_dir_all(dir).map_err(|e| format!("creating {}: {e}", dir.display()))?;
            }
            crate::store::write_atomic(&self.file, &bytes).map_err(|e| format!("writing {}: {e}", self.file.display()))
        })();
        match &result {
            Ok(()) => {
                g.unstored = None;
                g.stored_on = g.state.on;
            }
            Err(e) => g.unstored = Some(e.clone()),
        }
        result
    }

    /// Turns it on or off (see [`Privacy::set_as`]).
    pub fn set(&self, on: bool) -> PrivacySet {
        self.set_as(on, false)
    }

    /// Turns it on or off; `by_schedule`: privacy hours switch it. On: the flag goes up
    /// before anything is written. Off: the flag goes down whether or not the store works
    /// (the person asked; what is stored decides a restart). The state in force is stored
    /// when it changed or when an earlier store failed; a failure is logged and returned.
    pub fn set_as(&self, on: bool, by_schedule: bool) -> PrivacySet {
        let mut g = self.inner.lock().expect("privacy");
        let same = g.state.on == on && self.is_on() == on && g.state.by_schedule == (by_schedule && on);
        let changed = g.state.on != on;
        if on {
            self.on.store(true, std::sync::atomic::Ordering::SeqCst);
        }
        if !same {
            g.state = PrivacyState {
                on,
                since: if changed { crate::service::jobs::unix_now() } else { g.state.since },
                by_schedule: by_schedule && on,
                warning: None,
            };
        }
        let store_error = if same && g.unstored.is_none() {
            None
        } else {
            self.store(&mut g).err().map(|e| {
                let w = Self::warning(&g, &e);
                tracing::warn!("{w}");
                w
            })
        };
        if !on {
            self.on.store(false, std::sync::atomic::Ordering::SeqCst);
        }
        PrivacySet { changed, store_error }
    }

    /// Stores the state in force again if an earlier store failed: `None` when nothing was
    /// waiting, else whether it worked.
    pub fn retry_store(&self) -> Option<Result<(), String>> {
        let mut g = self.inner.lock().expect("privacy");
        g.unstored.as_ref()?;
        let r = self.store(&mut g);
        if r.is_ok() {
            tracing::info!(
                "privacy mode ({}) is stored again in {}",
                if g.state.on { "on" } else { "off" },
                self.file.display()
            );
        }
        Some(r)
    }

    /// Fails with [`privacy_error`] while it is on.
    pub fn refuse(&self) -> Result<(), ServiceError> {
        if self.is_on() {
            return Err(privacy_error());
        }
        Ok(())
    }

    /// Fails with [`stored_frame_error`] while it is on: every frame stored before privacy
    /// mode (looks, preset thumbnails, watch and patrol snapshots) is withheld until it is
    /// off; the files are kept.
    pub fn refuse_stored(&self) -> Result<(), ServiceError> {
        if self.is_on() {
            return Err(stored_frame_error());
        }
        Ok(())
    }
}

/// The error every look, pose, exploration and preset answers while privacy mode is on.
pub fn privacy_error() -> ServiceError {
    ServiceError::Privacy(
        "privacy mode is on: the camera is parked and covered; turn it off first (POST /api/v1/privacy {\"on\": false})"
            .into(),
    )
}

/// The error a stored frame (a look's snapshot, a preset's thumbnail, a watch's or a
/// patrol's snapshot) answers while privacy mode is on.
pub fn stored_frame_error() -> ServiceError {
    ServiceError::Privacy(
        "privacy mode is on: frames taken before it (looks, preset thumbnails, watch and patrol snapshots) are not \
         shown until it is off (POST /api/v1/privacy {\"on\": false}); they are kept"
            .into(),
    )
}

/// What `POST /privacy` answers.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct PrivacyReply {
    pub on: bool,
    /// When it last changed, Unix seconds.
    pub since: f64,
    /// Whether this request changed it.
    pub changed: bool,
    /// Where the arm was parked (turning it on), joints 1–4, deg.
    pub parked_at: Option<[f64; N_CONTROLLED]>,
    /// Why the arm could not be parked, if it could not (the camera is covered anyway).
    pub park_error: Option<String>,
    /// Set when the state could not be stored (`privacy.json`): it is in force anyway and
    /// stored again every few seconds; says what a restart before then would start with.
    pub warning: Option<String>,
}

/// Turns privacy mode on or off: the one path of the API, chat (`/privacy`, through the
/// API), MQTT's switch (through the API) and privacy hours. On: the flag goes up first —
/// the camera task shows the privacy frame and the latest camera frame is replaced at once,
/// the motion queue refuses, stored frames are withheld — then the state is stored (a
/// failure is a `warning` in the reply, a warning in the log and a
/// `privacy_store_failed` event; it is retried), the exploration or trial ends, the looks
/// already running finish (their queued followers are refused), then the arm parks at
/// `service.privacy_joints`. Off: the flag goes down and the state is stored (the same
/// warning if it cannot be: a restart would then come back on); the arm stays where it is
/// until asked.
pub async fn switch_privacy(core: &crate::service::Core, on: bool) -> Result<PrivacyReply, ServiceError> {
    switch_privacy_as(core, on, false).await
}

/// [`switch_privacy`]; `by_schedule`: privacy hours switch it.
async fn switch_privacy_as(
    core: &crate::service::Core,
    on: bool,
    by_schedule: bool,
) -> Result<PrivacyReply, ServiceError> {
    let set = core.privacy.set_as(on, by_schedule);
    if on {
        core.camera.cover();
    }
    if set.changed {
        tracing::info!("privacy mode {}", if on { "on" } else { "off" });
        core.events.send(crate::service::events::Event::PrivacyChanged { on });
    }
    if let Some(message) = &set.store_error {
        core.events.send(crate::service::events::Event::PrivacyStoreFailed { on, message: message.clone() });
    }
    let (mut parked_at, mut park_error) = (None, None);
    if on {
        core.motion.cancel_long();
        let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(30);
        while core.motion.busy() && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        let svc = &core.cfg.service;
        match core
            .arm
            .move_and_settle(
                svc.privacy_joints,
                core.cfg.arm.speed,
                std::time::Duration::from_secs_f64(svc.move_timeout_s),
                std::time::Duration::from_millis(0),
            )
            .await
        {
            Ok(r) => parked_at = Some(r.commanded),
            Err(e) => {
                tracing::warn!("privacy mode: parking the arm: {e}");
                park_error = Some(e.to_string());
            }
        }
    }
    let s = core.privacy.state();
    Ok(PrivacyReply { on: s.on, since: s.since, changed: set.changed, parked_at, park_error, warning: s.warning })
}

/// Stores privacy mode again every [`PRIVACY_STORE_RETRY`] while it could not be stored,
/// until shutdown.
pub async fn run_privacy_store(core: std::sync::Arc<crate::service::Core>) {
    let mut shutdown = core.shutdown.clone();
    loop {
        tokio::select! {
            _ = tokio::time::sleep(PRIVACY_STORE_RETRY) => {}
            _ = crate::service::stopped(&mut shutdown) => return,
        }
        if let Some(Err(e)) = core.privacy.retry_store() {
            tracing::debug!("privacy mode is still not stored: {e}");
        }
    }
}

/// At a start with privacy mode stored on: park the arm once it answers (the camera is
/// covered from its first frame).
pub async fn park_if_private(core: std::sync::Arc<crate::service::Core>) {
    if !core.privacy.is_on() {
        return;
    }
    tracing::info!("privacy mode is on (stored): parking the arm");
    let mut shutdown = core.shutdown.clone();
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(60);
    while !core.arm.snapshot().online() {
        if tokio::time::Instant::now() > deadline || *shutdown.borrow() {
            return;
        }
        tokio::select! {
            _ = tokio::time::sleep(std::time::Duration::from_millis(200)) => {}
            _ = crate::service::stopped(&mut shutdown) => return,
        }
    }
    if let Err(e) = switch_privacy(&core, true).await {
        tracing::warn!("privacy mode: {e}");
    }
}

/// Privacy hours: windows of the day, minutes since local midnight, `[start, end)`; a
/// window whose end is before its start runs over midnight.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PrivacyHours(Vec<(u32, u32)>);

impl PrivacyHours {
    /// Parses `"HH:MM-HH:MM"` entries.
    pub fn parse(entries: &[String]) -> Result<PrivacyHours, String> {
        let minute = |t: &str| -> Option<u32> {
            let (h, m) = t.trim().split_once(':')?;
            let (h, m): (u32, u32) = (h.parse().ok()?, m.parse().ok()?);
            (h < 24 && m < 60).then_some(h * 60 + m)
        };
        entries
            .iter()
            .map(|e| {
                let (a, b) = e.split_once('-').ok_or_else(|| format!("\"{e}\" is not HH:MM-HH:MM"))?;
                match (minute(a), minute(b)) {
                    (Some(a), Some(b)) if a != b => Ok((a, b)),
                    (Some(_), Some(_)) => Err(format!("\"{e}\" starts and ends at the same minute")),
                    _ => Err(format!("\"{e}\" is not HH:MM-HH:MM (00:00–23:59)")),
                }
            })
            .collect::<Result<Vec<_>, _>>()
            .map(PrivacyHours)
    }

    /// Whether `minute` (since midnight) is inside a window.
    pub fn contains(&self, minute: u32) -> bool {
        self.0.iter().any(|&(a, b)| if a < b { (a..b).contains(&minute) } else { minute >= a || minute < b })
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

/// The local time of day now (the process's time zone, `TZ`): minutes since midnight and
/// the second within the minute.
pub fn local_time() -> (u32, u32) {
    // SAFETY: `time` and `localtime_r` with valid pointers to locals.
    unsafe {
        let t = libc::time(std::ptr::null_mut());
        let mut tm: libc::tm = std::mem::zeroed();
        if libc::localtime_r(&t, &mut tm).is_null() {
            return (((t / 60) % 1440) as u32, (t % 60) as u32);
        }
        ((tm.tm_hour * 60 + tm.tm_min) as u32, tm.tm_sec.clamp(0, 59) as u32)
    }
}

/// What privacy hours do as the clock moves, apart from the clock: on as a window begins
/// (and at a start inside one) unless privacy is on already; off as the window ends only if
/// the schedule turned it on and it is still on (a person who turned it off meanwhile, or
/// on before the window, keeps their choice).
#[derive(Debug, Default, Clone, PartialEq)]
pub struct HoursSwitch {
    inside_before: Option<bool>,
    ours: bool,
}

impl HoursSwitch {
    /// At a start: `by_schedule`, whether privacy hours had turned privacy mode on (stored).
    pub fn resume(by_schedule: bool) -> HoursSwitch {
        HoursSwitch { inside_before: None, ours: by_schedule }
    }

    /// `inside`: now is within a window; `on`: privacy mode is on now. Returns the state to
    /// switch to, if any.
    pub fn step(&mut self, inside: bool, on: bool) -> Option<bool> {
        if self.inside_before == Some(inside) {
            return None;
        }
        let first = self.inside_before.is_none();
        self.inside_before = Some(inside);
        if inside {
            if first && self.ours && on {
                // Turned on by the schedule before a restart: still the schedule's.
                return None;
            }
            self.ours = !on;
            return self.ours.then_some(true);
        }
        let off = self.ours && on;
        self.ours = false;
        off.then_some(false)
    }
}

/// Runs `service.privacy_hours` until shutdown (see [`HoursSwitch`]).
pub async fn run_privacy_hours(core: std::sync::Arc<crate::service::Core>) {
    let hours = match PrivacyHours::parse(&core.cfg.service.privacy_hours) {
        Ok(h) if !h.is_empty() => h,
        _ => return,
    };
    let mut shutdown = core.shutdown.clone();
    let mut switch = HoursSwitch::resume(core.privacy.state().by_schedule);
    loop {
        if let Some(on) = switch.step(hours.contains(local_time().0), core.privacy.is_on()) {
            tracing::info!("privacy hours {}", if on { "begin" } else { "end" });
            if let Err(e) = switch_privacy_as(&core, on, true).await {
                tracing::warn!("privacy hours: {e}");
            }
        }
        tokio::select! {
            _ = tokio::time::sleep(std::time::Duration::from_secs(20)) => {}
            _ = crate::service::stopped(&mut shutdown) => return,
        }
    }
}

/// The frame shown instead of the camera's while privacy mode is on: dark grey with a
/// light diagonal band, no camera pixels.
pub fn privacy_image(width: u32, height: u32) -> image::RgbImage {
    image::RgbImage::from_fn(width.max(16), height.max(16), |x, y| {
        let band = (x as i64 - y as i64).rem_euclid(64) < 8;
        if band {
            image::Rgb([90, 90, 100])
        } else {
            image::Rgb([30, 30, 36])
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn privacy_is_stored_and_a_damaged_file_counts_as_on() {
        let dir = tempfile::tempdir().unwrap();
        let p = Privacy::open(dir.path());
        assert!(!p.is_on());
        assert_eq!(p.set(true), PrivacySet { changed: true, store_error: None });
        assert!(!p.set(true).changed);
        assert!(Privacy::open(dir.path()).is_on());
        std::fs::write(dir.path().join("privacy.json"), b"garbage").unwrap();
        assert!(Privacy::open(dir.path()).is_on());
    }

    /// Only a missing `privacy.json` means off: a directory, a dangling symlink or garbage
    /// in its place means on.
    #[test]
    fn an_unreadable_privacy_file_counts_as_on() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("privacy.json");
        assert!(!Privacy::open(dir.path()).is_on(), "missing: off");
        assert!(!Privacy::open(&dir.path().join("not-made-yet")).is_on(), "no folder either: off");
        std::fs::create_dir(&file).unwrap();
        let p = Privacy::open(dir.path());
        assert!(p.is_on() && p.state().on, "a directory: on");
        std::fs::remove_dir(&file).unwrap();
        std::os::unix::fs::symlink(dir.path().join("gone.json"), &file).unwrap();
        assert!(Privacy::open(dir.path()).is_on(), "a dangling symlink: on");
        std::fs::remove_file(&file).unwrap();
        for garbage in [&b"garbage"[..], b"", b"{\"on\": \"no\"}", &[0xFF, 0xFE]] {
            std::fs::write(&file, garbage).unwrap();
            assert!(Privacy::open(dir.path()).is_on(), "{garbage:?}: on");
        }
        std::fs::write(&file, br#"{"on": false, "since": 1.0}"#).unwrap();
        assert!(!Privacy::open(dir.path()).is_on(), "stored off: off");
    }

    /// Covering the camera never waits for the disk: with `privacy.json`'s path blocked (a
    /// directory in its place; root is not stopped by a read-only mode) the flag goes up,
    /// the failure is returned and shown, the store is retried; off with a blocked path is
    /// off now and a restart comes back on.
    #[test]
    fn privacy_goes_on_when_it_cannot_be_stored_and_is_stored_later() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("privacy.json");
        let p = Privacy::open(dir.path());
        std::fs::create_dir(&file).unwrap();
        let set = p.set(true);
        assert!(set.changed && p.is_on() && p.state().on, "{set:?}");
        let w = set.store_error.expect("the store failed");
        assert!(w.contains("privacy mode is on") && w.contains("privacy.json"), "{w}");
        assert!(w.contains("a restart before then starts with privacy mode off"), "nothing was stored before: {w}");
        assert_eq!(p.state().warning.as_deref(), Some(w.as_str()));
        // Asking again tries again (and still says so).
        assert!(p.set(true).store_error.is_some());
        assert!(matches!(p.retry_store(), Some(Err(_))));
        assert!(p.is_on(), "still on");
        // The path is free again: the retry stores it, the warning goes.
        std::fs::remove_dir(&file).unwrap();
        assert_eq!(p.retry_store(), Some(Ok(())));
        assert_eq!(p.retry_store(), None, "nothing waits");
        assert_eq!(p.state().warning, None);
        assert!(Privacy::open(dir.path()).is_on());
        // Off with the path blocked: off now, and a restart comes back on (fails closed).
        std::fs::rename(&file, dir.path().join("stored-on.json")).unwrap();
        std::fs::create_dir(&file).unwrap();
        let set = p.set(false);
        assert!(set.changed && !p.is_on() && !p.state().on, "{set:?}");
        let w = set.store_error.expect("the store failed");
        assert!(w.contains("privacy mode is off") && w.contains("comes back with privacy mode on"), "{w}");
        assert!(Privacy::open(dir.path()).is_on(), "a restart now: on");
        std::fs::remove_dir(&file).unwrap();
        assert_eq!(p.retry_store(), Some(Ok(())));
        assert!(!Privacy::open(dir.path()).is_on(), "stored off at last");
        // The state in the file never carries the warning.
        let stored = std::fs::read_to_string(&file).unwrap();
        assert!(!stored.contains("warning"), "{stored}");
    }

    #[test]
    fn privacy_hours_parse_and_wrap_over_midnight() {
        let h = PrivacyHours::parse(&["22:00-07:00".into(), "12:30-13:00".into()]).unwrap();
        for (m, inside) in [
            (22 * 60, true),
            (23 * 60 + 59, true),
            (0, true),
            (6 * 60 + 59, true),
            (7 * 60, false),
            (12 * 60 + 45, true),
            (13 * 60, false),
            (21 * 60 + 59, false),
        ] {
            assert_eq!(h.contains(m), inside, "minute {m}");
        }
        for bad in ["22:00", "25:00-07:00", "10:00-10:00", "a-b", "10:60-11:00"] {
            assert!(PrivacyHours::parse(&[bad.to_string()]).is_err(), "{bad}");
        }
        assert!(PrivacyHours::parse(&[]).unwrap().is_empty());
    }

    #[test]
    fn privacy_hours_switch_on_and_off_and_leave_a_persons_choice_alone() {
        let mut h = HoursSwitch::default();
        // Outside at the start: nothing; a window begins: on; it ends: off.
        assert_eq!(h.step(false, false), None);
        assert_eq!(h.step(false, false), None);
        assert_eq!(h.step(true, false), Some(true));
        assert_eq!(h.step(true, true), None, "once per change, not every tick");
        assert_eq!(h.step(false, true), Some(false));
        // Someone turned it off during the window: it stays off, and the end does nothing.
        assert_eq!(h.step(true, false), Some(true));
        assert_eq!(h.step(false, false), None);
        // On by hand before the window: the window's end leaves it on.
        assert_eq!(h.step(true, true), None);
        assert_eq!(h.step(false, true), None);
        // A start inside a window turns it on.
        assert_eq!(HoursSwitch::default().step(true, false), Some(true));
        // A start outside one with privacy on (stored) leaves it on.
        assert_eq!(HoursSwitch::default().step(false, true), None);
        // A restart inside a window the schedule had turned on: its end still turns it off;
        // a restart after the window ended turns it off at once.
        let mut r = HoursSwitch::resume(true);
        assert_eq!(r.step(true, true), None);
        assert_eq!(r.step(false, true), Some(false));
        assert_eq!(HoursSwitch::resume(true).step(false, true), Some(false));
        // The stored flag: set by the schedule's switch, cleared by a person's.
        let dir = tempfile::tempdir().unwrap();
        let p = Privacy::open(dir.path());
        assert!(p.set_as(true, true).changed);
        assert!(Privacy::open(dir.path()).state().by_schedule);
        assert!(!p.set(true).changed, "already on");
        assert!(!Privacy::open(dir.path()).state().by_schedule, "a person's switch makes it theirs");
    }

    /// The default privacy pose turns the camera as far down as the working limits allow
    /// (of their corners), with the nominal kinematics.
    #[test]
    fn the_privacy_pose_looks_down_as_far_as_the_limits_allow() {
        let m = crate::kinematics::ArmModel::default();
        let lim = crate::arm::JointLimits::default().working;
        let down =
            |u: [f64; 4]| m.camera(&crate::kinematics::deg6_to_rad(&[u[0], u[1], u[2], u[3], 0.0, 0.0])).forward.z;
        let corners: Vec<[f64; 4]> = (0..16usize)
            .map(|c| std::array::from_fn(|j| if c >> j & 1 == 1 { lim[j].max } else { lim[j].min }))
            .collect();
        let best = corners.iter().map(|u| down(*u)).fold(f64::INFINITY, f64::min);
        let ours = down(crate::service::settings::PRIVACY_JOINTS);
        assert!(ours <= best + 1e-9, "privacy pose forward.z {ours:.3}, lowest corner {best:.3}");
        assert!(ours < -0.99, "the camera faces the desk straight down: forward.z {ours:.3}");
        eprintln!("privacy pose: optical axis {:.0}° below the horizon", (-ours).asin().to_degrees());
    }
}
