//! Patrols: a named round of views ("door", "desk", "look at the window"), each held for a
//! dwell time and photographed, run on a schedule or on request.
//!
//! A patrol's stops are instructions as any interface sends them: a preset's name, or a
//! sentence for the VLM (relative moves, "back", "again", saving and watching are refused:
//! a round must not depend on where the arm was left). The runner task starts a patrol
//! when it is due — every `every_min` minutes after its last run ended (or its creation), or
//! at the local times `at` (a time missed while the arm was busy is made up within
//! [`AT_GRACE_MIN`] minutes) — or when `POST /patrols/{name}/run` asked. One patrol runs at
//! a time; at each stop it looks (the motion queue, as `/look`), waits `dwell_s`, takes a
//! settled frame and keeps it in the snapshot history.
//!
//! Patrols give way: a direct request (a look, a pose, a preset) pauses the round for
//! `service.watch_pause_s` and the stop it interrupted is taken again afterwards; watches
//! put their checks off while a patrol runs. In privacy mode a due patrol is skipped (its
//! schedule moves on, `last_result` says why) and a running one ends at once.
//!
//! Stored in `<model.dir>/patrols/`: `patrols.json` (the patrols and the index of their
//! snapshots, replaced atomically) and one JPEG per snapshot, written before the index
//! that names it; a JPEG the index does not name (a crash between the two) is removed at
//! the next start. The history is bounded by `service.patrol_snapshots` (count) and
//! `service.patrol_snapshots_mb` (disk): the oldest snapshots go first.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::arm::N_CONTROLLED;
use crate::service::events::Event;
use crate::service::motion::instruction::{parse, preset_key, Parsed};
use crate::service::{Core, ServiceError};

/// The shortest interval of an `every_min` schedule, minutes.
pub const MIN_EVERY_MIN: f64 = 1.0;
/// The longest dwell at a stop, seconds.
pub const MAX_DWELL_S: f64 = 600.0;
/// Most stops in one patrol.
pub const MAX_STOPS: usize = 20;
/// How late a missed `at` time is still made up, minutes.
pub const AT_GRACE_MIN: u32 = 30;
/// How often one stop is taken again after direct requests interrupted it.
const MAX_RETAKES: usize = 5;

/// `POST /patrols`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PatrolSpec {
    /// Letters, digits, spaces, '-' and '_'; 1–40 characters; matched by its words in any
    /// case.
    pub name: String,
    /// The views in order: preset names or instructions for the VLM (1–20).
    pub stops: Vec<String>,
    /// Seconds the camera stays at each stop before its snapshot; 1–600. Default 5.
    #[serde(default = "default_dwell")]
    pub dwell_s: f64,
    /// Runs every this many minutes (at least 1), counted from the end of its last run.
    #[serde(default)]
    pub every_min: Option<f64>,
    /// Runs at these local times of day, `"HH:MM"` (the daemon's `TZ`).
    #[serde(default)]
    pub at: Vec<String>,
}

fn default_dwell() -> f64 {
    5.0
}

/// A patrol and how its runs went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Patrol {
    #[serde(flatten)]
    pub spec: PatrolSpec,
    /// When it was made, Unix seconds.
    pub created_at: f64,
    /// `idle`, `queued` (asked to run), `running`, or `paused` (a direct request has the
    /// arm).
    pub state: String,
    /// Runs started so far.
    pub runs: u32,
    pub last_started_at: Option<f64>,
    pub last_finished_at: Option<f64>,
    /// How the last run ended ("4 of 4 stops", "skipped: privacy mode", …).
    pub last_result: Option<String>,
}

/// One stop's photograph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PatrolSnapshot {
    pub id: u64,
    pub patrol: String,
    /// The patrol's run it belongs to (1 for the first).
    pub run: u32,
    /// The stop's index in the patrol (0 for the first) and its instruction.
    pub stop: usize,
    pub instruction: String,
    /// The look's job id (its record is in `GET /looks`).
    pub look_id: u64,
    /// Joints 1–4 sent to the arm, deg.
    pub joints: [f64; N_CONTROLLED],
    /// When the frame was taken, Unix seconds.
    pub taken_at: f64,
    pub bytes: u64,
    pub url: String,
}

#[derive(Debug, Default, Clone, Serialize, Deserialize)]
struct PatrolFile {
    patrols: Vec<Patrol>,
    /// Oldest first.
    snapshots: Vec<PatrolSnapshot>,
    next_snapshot: u64,
}

impl PatrolFile {
    fn find(&self, name: &str) -> Option<usize> {
        let key = preset_key(name);
        self.patrols.iter().position(|p| preset_key(&p.spec.name) == key)
    }
}

/// The patrols, their snapshot history, and the runs asked for.
#[derive(Debug)]
pub struct Patrols {
    dir: PathBuf,
    inner: Mutex<PatrolFile>,
    queue: Mutex<VecDeque<String>>,
    running: std::sync::atomic::AtomicBool,
    max: usize,
    keep: usize,
    keep_bytes: u64,
}

fn snapshot_file(id: u64) -> String {
    format!("snap-{id}.jpg")
}

/// The URL path of a patrol's snapshot.
pub fn snapshot_url(patrol: &str, id: u64) -> String {
    format!("/api/v1/patrols/{}/snapshots/{id}", crate::service::views::url_segment(patrol))
}

impl Patrols {
    /// Opens (or starts) the patrols in `dir`: at most `max` patrols, a history of `keep`
    /// snapshots and `keep_bytes` bytes. The temporary files interrupted writes left there
    /// are removed.
    pub fn open(dir: &Path, max: usize, keep: usize, keep_bytes: u64) -> Patrols {
        crate::store::quarantine::clear_atomic_temps(dir);
        // Only an index read whole tells which JPEGs are orphans.
        let (mut inner, intact) = match crate::store::read_json_or_set_aside::<PatrolFile>(&dir.join("patrols.json")) {
            Ok(f) => (f.unwrap_or_default(), true),
            Err(_) => (PatrolFile::default(), false),
        };
        for p in &mut inner.patrols {
            if p.state != "idle" {
                // A run a stop cut short is not resumed; the schedule goes on.
                p.state = "idle".into();
                p.last_result = Some("cut short by a restart".into());
            }
        }
        // JPEGs the index does not name: a crash between the frame and the index.
        if let (true, Ok(entries)) = (intact, std::fs::read_dir(dir)) {
            let named: std::collections::HashSet<String> =
                inner.snapshots.iter().map(|s| snapshot_file(s.id)).collect();
            for e in entries.flatten() {
                let n = e.file_name().to_string_lossy().to_string();
                if n.starts_with("snap-") && n.ends_with(".jpg") && !named.contains(&n) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        Patrols {
            dir: dir.to_path_buf(),
            inner: Mutex::new(inner),
            queue: Mutex::default(),
            running: Default::default(),
            max,
            keep,
            keep_bytes,
        }
    }

    fn write(&self, f: &PatrolFile) -> Result<(), ServiceError> {
        std::fs::create_dir_all(&self.dir)
            .map_err(|e| ServiceError::Internal(format!("creating {}: {e}", self.dir.display())))?;
        crate::store::write_atomic(&self.dir.join("patrols.json"), &serde_json::to_vec_pretty(f).expect("serializes"))
            .map_err(|e| ServiceError::Internal(format!("storing the patrols: {e}")))
    }

    /// Every patrol, in the order they were made.
    pub fn list(&self) -> Vec<Patrol> {
        self.inner.lock().expect("patrols").patrols.clone()
    }

    fn unknown(f: &PatrolFile, name: &str) -> ServiceError {
        let known: Vec<String> = f.patrols.iter().map(|p| format!("\"{}\"", p.spec.name)).collect();
        ServiceError::NotFound(if known.is_empty() {
            format!("there is no patrol \"{name}\"; none are made yet (POST /api/v1/patrols)")
        } else {
            format!("there is no patrol \"{name}\"; the patrols are {}", known.join(", "))
        })
    }

    pub fn get(&self, name: &str) -> Result<Patrol, ServiceError> {
        let f = self.inner.lock().expect("patrols");
        f.find(name).map(|i| f.patrols[i].clone()).ok_or_else(|| Self::unknown(&f, name))
    }

    /// Adds a checked spec.
    pub fn add(&self, spec: PatrolSpec) -> Result<Patrol, ServiceError> {
        let mut f = self.inner.lock().expect("patrols");
        if let Some(i) = f.find(&spec.name) {
            return Err(ServiceError::Conflict(format!(
                "a patrol called \"{}\" exists already; delete it first (DELETE /api/v1/patrols/{{name}})",
                f.patrols[i].spec.name
            )));
        }
        if f.patrols.len() >= self.max {
            return Err(ServiceError::TooMany(format!(
                "{} patrols are made, the most allowed (service.max_patrols); delete one first",
                f.patrols.len()
            )));
        }
        let p = Patrol {
            spec,
            created_at: crate::service::jobs::unix_now(),
            state: "idle".into(),
            runs: 0,
            last_started_at: None,
            last_finished_at: None,
            last_result: None,
        };
        let mut next = f.clone();
        next.patrols.push(p.clone());
        self.write(&next)?;
        *f = next;
        Ok(p)
    }

    /// Deletes a patrol (its snapshots stay in the history until they age out). A run
    /// in progress ends at its next stop.
    pub fn delete(&self, name: &str) -> Result<Patrol, ServiceError> {
        let mut f = self.inner.lock().expect("patrols");
        let i = f.find(name).ok_or_else(|| Self::unknown(&f, name))?;
        let mut next = f.clone();
        let gone = next.patrols.remove(i);
        self.write(&next)?;
        *f = next;
        drop(f);
        let key = preset_key(&gone.spec.name);
        self.queue.lock().expect("patrol queue").retain(|q| preset_key(q) != key);
        Ok(gone)
    }

    /// Asks for a run now (after the one running, if any).
    pub fn request_run(&self, name: &str) -> Result<Patrol, ServiceError> {
        let p = self.get(name)?;
        let mut q = self.queue.lock().expect("patrol queue");
        if p.state != "idle" || q.iter().any(|n| preset_key(n) == preset_key(&p.spec.name)) {
            return Err(ServiceError::Conflict(format!(
                "patrol \"{}\" is {} already",
                p.spec.name,
                if p.state == "idle" { "queued" } else { p.state.as_str() }
            )));
        }
        // Queued in the record before the runner can see it (lock order: queue, then list).
        self.update(&p.spec.name, false, |p| p.state = "queued".into());
        q.push_back(p.spec.name.clone());
        drop(q);
        self.get(name)
    }

    fn next_requested(&self) -> Option<String> {
        self.queue.lock().expect("patrol queue").pop_front()
    }

    /// Whether a patrol is running (or paused in a run): watches wait for it.
    pub fn running(&self) -> bool {
        self.running.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Whether the patrol called `name` is still the one made at `created_at` (not deleted,
    /// not replaced by another of that name).
    fn is_same(&self, name: &str, created_at: f64) -> bool {
        let f = self.inner.lock().expect("patrols");
        f.find(name).is_some_and(|i| f.patrols[i].created_at == created_at)
    }

    /// Changes a patrol; `persist`: store the list. Returns false if it is gone.
    fn update(&self, name: &str, persist: bool, change: impl FnOnce(&mut Patrol)) -> bool {
        let mut f = self.inner.lock().expect("patrols");
        let Some(i) = f.find(name) else { return false };
        change(&mut f.patrols[i]);
        if persist {
            if let Err(e) = self.write(&f) {
                tracing::warn!("patrol \"{name}\": {e}");
            }
        }
        true
    }

    /// The snapshots of a patrol, newest first (`limit` at most).
    pub fn snapshots(&self, name: &str, limit: usize) -> Result<Vec<PatrolSnapshot>, ServiceError> {
        let f = self.inner.lock().expect("patrols");
        let key = preset_key(name);
        let known = f.find(name).is_some();
        let v: Vec<PatrolSnapshot> =
            f.snapshots.iter().rev().filter(|s| preset_key(&s.patrol) == key).take(limit).cloned().collect();
        if !known && v.is_empty() {
            return Err(Self::unknown(&f, name));
        }
        Ok(v)
    }

    /// A snapshot's JPEG.
    pub fn snapshot(&self, name: &str, id: u64) -> Result<axum::body::Bytes, ServiceError> {
        let missing = || ServiceError::NotFound(format!("patrol \"{name}\" has no snapshot {id} (any more)"));
        {
            let f = self.inner.lock().expect("patrols");
            let key = preset_key(name);
            f.snapshots.iter().find(|s| s.id == id && preset_key(&s.patrol) == key).ok_or_else(missing)?;
        }
        std::fs::read(self.dir.join(snapshot_file(id))).map(axum::body::Bytes::from).map_err(|_| missing())
    }

    /// How many snapshots the history holds and their bytes.
    pub fn history_size(&self) -> (usize, u64) {
        let f = self.inner.lock().expect("patrols");
        (f.snapshots.len(), f.snapshots.iter().map(|s| s.bytes).sum())
    }

    /// Keeps a stop's frame: the JPEG first, then the index; then the oldest snapshots
    /// beyond the count and disk limits go.
    #[allow(clippy::too_many_arguments)]
    fn keep_snapshot(
        &self,
        patrol: &str,
        run: u32,
        stop: usize,
        instruction: &str,
        look_id: u64,
        joints: [f64; N_CONTROLLED],
        jpeg: &[u8],
    ) -> Result<PatrolSnapshot, ServiceError> {
        let mut f = self.inner.lock().expect("patrols");
        std::fs::create_dir_all(&self.dir)
            .map_err(|e| ServiceError::Internal(format!("creating {}: {e}", self.dir.display())))?;
        let mut next = f.clone();
        next.next_snapshot += 1;
        let id = next.next_snapshot;
        crate::store::write_atomic(&self.dir.join(snapshot_file(id)), jpeg)
            .map_err(|e| ServiceError::Internal(format!("storing a patrol snapshot: {e}")))?;
        let s = PatrolSnapshot {
            id,
            patrol: patrol.to_string(),
            run,
            stop,
            instruction: instruction.to_string(),
            look_id,
            joints,
            taken_at: crate::service::jobs::unix_now(),
            bytes: jpeg.len() as u64,
            url: snapshot_url(patrol, id),
        };
        next.snapshots.push(s.clone());
        let mut gone = vec![];
        let mut bytes: u64 = next.snapshots.iter().map(|s| s.bytes).sum();
        while next.snapshots.len() > 1 && (next.snapshots.len() > self.keep || bytes > self.keep_bytes) {
            let old = next.snapshots.remove(0);
            bytes -= old.bytes;
            gone.push(old.id);
        }
        if let Err(e) = self.write(&next) {
            let _ = std::fs::remove_file(self.dir.join(snapshot_file(id)));
            return Err(e);
        }
        *f = next;
        for id in gone {
            let _ = std::fs::remove_file(self.dir.join(snapshot_file(id)));
        }
        Ok(s)
    }
}

fn check_name(name: &str) -> Result<String, ServiceError> {
    let n = name.trim();
    let ok = !preset_key(n).is_empty()
        && n.chars().count() <= 40
        && n.chars().all(|c| c.is_alphanumeric() || c == ' ' || c == '-' || c == '_');
    if !ok {
        return Err(ServiceError::Invalid(format!(
            "a patrol name is 1–40 letters, digits, spaces, '-' and '_', not \"{}\"",
            n.chars().take(40).collect::<String>()
        )));
    }
    Ok(n.to_string())
}

/// Parses `"HH:MM"` into minutes since midnight.
pub fn parse_time(t: &str) -> Option<u32> {
    let (h, m) = t.trim().split_once(':')?;
    let (h, m): (u32, u32) = (h.parse().ok()?, m.parse().ok()?);
    (h < 24 && m < 60 && t.trim().len() <= 5).then_some(h * 60 + m)
}

/// Checks a spec from the API; returns it with its name trimmed.
pub fn check_spec(core: &Core, spec: PatrolSpec) -> Result<PatrolSpec, ServiceError> {
    check_fields(spec, core.cfg.service.max_instruction_chars, &core.presets.names())
}

/// [`check_spec`] with stops of at most `max` characters and the presets `names`.
fn check_fields(mut spec: PatrolSpec, max: usize, names: &[String]) -> Result<PatrolSpec, ServiceError> {
    spec.name = check_name(&spec.name)?;
    if spec.stops.is_empty() || spec.stops.len() > MAX_STOPS {
        return Err(ServiceError::Invalid(format!("a patrol has 1–{MAX_STOPS} stops, not {}", spec.stops.len())));
    }
    for (i, s) in spec.stops.iter_mut().enumerate() {
        *s = s.trim().to_string();
        let n = s.chars().count();
        if n == 0 || n > max {
            return Err(ServiceError::Invalid(format!("stop {i} must have 1–{max} characters, not {n}")));
        }
        if crate::service::motion::instruction::has_control(s) {
            return Err(ServiceError::Invalid(format!("stop {i} contains control characters; send plain text")));
        }
        match parse(s, names.iter().map(String::as_str)).map_err(|e| ServiceError::Invalid(e.to_string()))? {
            Parsed::Look(_) | Parsed::Preset(_) => {}
            _ => {
                return Err(ServiceError::Invalid(format!(
                    "stop {i} (\"{s}\") must name a view (a preset or something to look at), not a relative move, \
                     \"back\", \"again\", a save or a watch"
                )))
            }
        }
    }
    if !(spec.dwell_s.is_finite() && (1.0..=MAX_DWELL_S).contains(&spec.dwell_s)) {
        return Err(ServiceError::Invalid(format!("dwell_s must be within 1–{MAX_DWELL_S} seconds")));
    }
    if spec.every_min.is_some_and(|m| !(m.is_finite() && (MIN_EVERY_MIN..=10_080.0).contains(&m))) {
        return Err(ServiceError::Invalid(format!(
            "every_min must be within {MIN_EVERY_MIN}–10080 minutes (a patrol runs at most every minute)"
        )));
    }
    if spec.at.len() > 48 {
        return Err(ServiceError::Invalid("at lists at most 48 times of day".into()));
    }
    if let Some(bad) = spec.at.iter().find(|t| parse_time(t).is_none()) {
        return Err(ServiceError::Invalid(format!("at: \"{bad}\" is not a time of day HH:MM (00:00–23:59)")));
    }
    Ok(spec)
}

/// Checks and adds a patrol, and says so.
pub fn create(core: &Core, spec: PatrolSpec) -> Result<Patrol, ServiceError> {
    core.privacy.refuse()?;
    let spec = check_spec(core, spec)?;
    let p = core.patrols.add(spec)?;
    core.events.send(Event::PatrolCreated { name: p.spec.name.clone(), stops: p.spec.stops.len() });
    Ok(p)
}

/// Whether a patrol is due now. `base`: the end of its last run (its start for a skipped
/// one), or its creation; `local`: the local time of day now, (minute since midnight,
/// second).
pub fn due(spec: &PatrolSpec, base: f64, now: f64, local: (u32, u32)) -> bool {
    if spec.every_min.is_some_and(|m| now >= base + m * 60.0) {
        return true;
    }
    spec.at.iter().filter_map(|t| parse_time(t)).any(|at| {
        let late = (local.0 + 1440 - at) % 1440;
        let occurred = now - f64::from(late * 60 + local.1);
        late <= AT_GRACE_MIN && base < occurred
    })
}

/// Runs the patrols until shutdown.
pub async fn run(core: Arc<Core>) {
    let mut shutdown = core.shutdown.clone();
    loop {
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_millis(500)) => {}
            _ = crate::service::stopped(&mut shutdown) => return,
        }
        if core.brain.view().model.is_none() {
            continue;
        }
        let now = crate::service::jobs::unix_now();
        let local = crate::service::views::local_time();
        let requested = core.patrols.next_requested();
        let scheduled = || {
            core.patrols.list().into_iter().find(|p| {
                // Counted from the end of the last run (its start for one skipped): a
                // round longer than its interval still leaves the arm idle in between.
                let base = [p.last_started_at, p.last_finished_at].into_iter().flatten().fold(p.created_at, f64::max);
                p.state == "idle" && due(&p.spec, base, now, local)
            })
        };
        let (name, why) = match requested {
            Some(n) => (n, "asked"),
            None => match scheduled() {
                Some(p) => (p.spec.name, "scheduled"),
                None => continue,
            },
        };
        if core.privacy.is_on() {
            core.patrols.update(&name, true, |p| {
                p.state = "idle".into();
                p.last_started_at = Some(now);
                p.last_result = Some("skipped: privacy mode".into());
            });
            tracing::info!("patrol \"{name}\": skipped (privacy mode)");
            continue;
        }
        core.patrols.running.store(true, std::sync::atomic::Ordering::SeqCst);
        run_patrol(&core, &name, why).await;
        core.patrols.running.store(false, std::sync::atomic::Ordering::SeqCst);
    }
}

/// Why a run ended before its last stop.
enum Abort {
    Privacy,
    Deleted,
    Shutdown,
}

/// Waits until the arm is free for the patrol: no direct request for
/// `service.watch_pause_s`, nothing queued or moving. Says "paused" once per pause.
async fn wait_for_turn(core: &Arc<Core>, name: &str, created: f64, run: u32) -> Result<(), Abort> {
    let pause = Duration::from_secs_f64(core.cfg.service.watch_pause_s);
    let mut said = false;
    loop {
        if *core.shutdown.borrow() {
            return Err(Abort::Shutdown);
        }
        if core.privacy.is_on() {
            return Err(Abort::Privacy);
        }
        if !core.patrols.is_same(name, created) {
            return Err(Abort::Deleted);
        }
        let paused = core.views.since_direct().is_some_and(|d| d < pause);
        if !paused && !core.motion.busy() {
            if said && !core.patrols.update(name, false, |p| p.state = "running".into()) {
                return Err(Abort::Deleted);
            }
            return Ok(());
        }
        if paused && !said {
            said = true;
            if !core.patrols.update(name, false, |p| p.state = "paused".into()) {
                return Err(Abort::Deleted);
            }
            core.events.send(Event::PatrolPaused {
                name: name.to_string(),
                run,
                reason: "a direct request has the arm".into(),
            });
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

/// A direct request came after `since`.
fn interrupted(core: &Core, since: tokio::time::Instant) -> bool {
    core.views.since_direct().is_some_and(|d| d < since.elapsed())
}

/// One stop: look, dwell, photograph. `Ok(None)`: a direct request interrupted it.
#[allow(clippy::too_many_arguments)]
async fn take_stop(
    core: &Arc<Core>,
    name: &str,
    created: f64,
    run: u32,
    i: usize,
    stop: &str,
    dwell: Duration,
) -> Result<Option<PatrolSnapshot>, String> {
    let t0 = tokio::time::Instant::now();
    let s = match crate::service::motion::submit_instruction_as(core, stop.to_string(), false, false).await {
        Ok(crate::service::motion::Submitted::Look(s)) => s,
        Ok(_) => return Err("not a view".into()),
        Err(e) => return Err(e.to_string()),
    };
    let r = match s.result.await {
        Ok(Ok(r)) => r,
        Ok(Err(e)) => return Err(e.to_string()),
        Err(_) => return Err("the daemon is stopping".into()),
    };
    let end = tokio::time::Instant::now() + dwell;
    while tokio::time::Instant::now() < end {
        // Given way, covered, stopping or deleted: the caller's next turn says which.
        let stopping = *core.shutdown.borrow();
        if interrupted(core, t0) || core.privacy.is_on() || stopping || !core.patrols.is_same(name, created) {
            return Ok(None);
        }
        let left = end.saturating_duration_since(tokio::time::Instant::now());
        tokio::time::sleep(Duration::from_millis(100).min(left)).await;
    }
    if interrupted(core, t0) {
        return Ok(None);
    }
    let shot = core
        .camera
        .frame_after(tokio::time::Instant::now(), Duration::from_secs(5))
        .await
        .map_err(|e| e.to_string())?;
    if shot.private || interrupted(core, t0) || !core.patrols.is_same(name, created) {
        return Ok(None);
    }
    core.patrols
        .keep_snapshot(name, run, i, stop, r.id, r.joints.commanded, &shot.jpeg())
        .map(Some)
        .map_err(|e| e.to_string())
}

async fn run_patrol(core: &Arc<Core>, name: &str, why: &str) {
    let Ok(p) = core.patrols.get(name) else { return };
    let (name, created) = (p.spec.name.clone(), p.created_at);
    let run = p.runs + 1;
    core.patrols.update(&name, true, |p| {
        p.state = "running".into();
        p.runs = run;
        p.last_started_at = Some(crate::service::jobs::unix_now());
    });
    tracing::info!("patrol \"{name}\": run {run} ({why}), {} stops", p.spec.stops.len());
    core.events.send(Event::PatrolStarted { name: name.clone(), run, stops: p.spec.stops.len(), reason: why.into() });
    let dwell = Duration::from_secs_f64(p.spec.dwell_s);
    let (mut taken, mut failed, mut abort) = (0usize, Vec::<String>::new(), None);
    'stops: for (i, stop) in p.spec.stops.iter().enumerate() {
        for _ in 0..=MAX_RETAKES {
            if let Err(a) = wait_for_turn(core, &name, created, run).await {
                abort = Some(a);
                break 'stops;
            }
            match take_stop(core, &name, created, run, i, stop, dwell).await {
                Ok(Some(s)) => {
                    taken += 1;
                    core.events.send(Event::PatrolSnapshot {
                        name: name.clone(),
                        run,
                        stop: i,
                        instruction: stop.clone(),
                        snapshot_url: s.url.clone(),
                    });
                    continue 'stops;
                }
                Ok(None) => continue,
                Err(e) => {
                    tracing::warn!("patrol \"{name}\": stop {i} (\"{stop}\"): {e}");
                    failed.push(format!("stop {i} (\"{stop}\"): {e}"));
                    continue 'stops;
                }
            }
        }
        failed.push(format!("stop {i} (\"{stop}\"): interrupted {} times by direct requests", MAX_RETAKES + 1));
    }
    let n = p.spec.stops.len();
    let result = match abort {
        Some(Abort::Privacy) => format!("ended by privacy mode after {taken} of {n} stops"),
        Some(Abort::Deleted) => format!("deleted during the run, after {taken} of {n} stops"),
        Some(Abort::Shutdown) => format!("cut short by the daemon's stop after {taken} of {n} stops"),
        None if failed.is_empty() => format!("{taken} of {n} stops"),
        None => format!("{taken} of {n} stops; {}", failed.join("; ")),
    };
    tracing::info!("patrol \"{name}\": run {run}: {result}");
    // A patrol deleted (or replaced by one of the same name) keeps no record of this run.
    if core.patrols.is_same(&name, created) {
        core.patrols.update(&name, true, |p| {
            p.state = "idle".into();
            p.last_finished_at = Some(crate::service::jobs::unix_now());
            p.last_result = Some(result.clone());
        });
    }
    core.events.send(Event::PatrolFinished { name, run, snapshots: taken, stops: n, result });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(every: Option<f64>, at: &[&str]) -> PatrolSpec {
        PatrolSpec {
            name: "round".into(),
            stops: vec!["door".into()],
            dwell_s: 5.0,
            every_min: every,
            at: at.iter().map(|s| s.to_string()).collect(),
        }
    }

    #[test]
    fn a_stop_with_control_characters_is_refused() {
        let names = vec!["door".to_string()];
        let ok = PatrolSpec { stops: vec!["door".into(), "look at the window".into()], ..spec(Some(10.0), &[]) };
        assert!(check_fields(ok.clone(), 200, &names).is_ok());
        for bad in ["look at the\nwindow", "the window\u{1b}[31m", "nul\0", "tab\there", "del\u{7f}"] {
            let s = PatrolSpec { stops: vec!["door".into(), bad.into()], ..ok.clone() };
            let e = check_fields(s, 200, &names).unwrap_err().to_string();
            assert!(e.contains("stop 1 contains control characters"), "{bad:?}: {e}");
        }
        // Trimmed as an instruction is: a trailing newline is not part of the stop.
        let s = PatrolSpec { stops: vec!["door\n".into()], ..ok };
        assert_eq!(check_fields(s, 200, &names).unwrap().stops, ["door"]);
    }

    #[test]
    fn schedules_come_due_every_n_minutes_and_at_times_of_day() {
        let s = spec(Some(10.0), &[]);
        assert!(!due(&s, 1000.0, 1000.0 + 599.0, (0, 0)));
        assert!(due(&s, 1000.0, 1000.0 + 600.0, (0, 0)));
        // 08:00 local; now is 08:00:20, the last start was yesterday.
        let s = spec(None, &["08:00"]);
        let now = 100_000.0;
        assert!(due(&s, now - 86_400.0, now, (480, 20)));
        // Started at 08:00:05 today: not again.
        assert!(!due(&s, now - 15.0, now, (480, 20)));
        // Made up 29 minutes late, not 31.
        assert!(due(&s, now - 86_400.0, now, (509, 0)));
        assert!(!due(&s, now - 86_400.0, now, (511, 0)));
        // Made after today's 08:00 (at 08:10): the next is tomorrow's.
        assert!(!due(&s, now - 60.0, now, (491, 0)));
        // Over midnight: 23:50 made up at 00:05.
        let s = spec(None, &["23:50"]);
        assert!(due(&s, now - 86_400.0, now, (5, 0)));
        assert!(!due(&spec(None, &[]), 0.0, now, (0, 0)), "no schedule: only on request");
        for (t, ok) in
            [("08:00", true), ("23:59", true), ("24:00", false), ("8:0", true), ("08:00:00", false), ("x", false)]
        {
            assert_eq!(parse_time(t).is_some(), ok, "{t}");
        }
    }

    #[test]
    fn the_history_is_bounded_by_count_and_bytes_and_survives_a_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let p = Patrols::open(dir.path(), 2, 3, 10_000);
        p.add(spec(None, &[])).unwrap();
        assert!(matches!(p.add(spec(None, &[])), Err(ServiceError::Conflict(_))));
        for k in 0..5u64 {
            p.keep_snapshot("round", 1, 0, "door", k, [0.0; 4], &[k as u8; 100]).unwrap();
        }
        let ids: Vec<u64> = p.snapshots("ROUND", 10).unwrap().iter().map(|s| s.id).collect();
        assert_eq!(ids, vec![5, 4, 3], "newest first, the oldest gone");
        assert_eq!(&p.snapshot("round", 4).unwrap()[..], &[3u8; 100][..]);
        assert!(matches!(p.snapshot("round", 1), Err(ServiceError::NotFound(_))));
        // The disk budget: one 6000-byte frame pushes out all but itself and one more.
        p.keep_snapshot("round", 2, 0, "door", 9, [0.0; 4], &[7u8; 6000]).unwrap();
        p.keep_snapshot("round", 2, 0, "door", 9, [0.0; 4], &[8u8; 6000]).unwrap();
        assert_eq!(p.history_size(), (1, 6000));
        let jpgs = |d: &Path| {
            std::fs::read_dir(d)
                .unwrap()
                .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().ends_with(".jpg"))
                .count()
        };
        assert_eq!(jpgs(dir.path()), 1);
        // A frame the index never named (a crash between them) goes at the next open.
        std::fs::write(dir.path().join("snap-99.jpg"), b"orphan").unwrap();
        let p = Patrols::open(dir.path(), 2, 3, 10_000);
        assert_eq!(p.list().len(), 1);
        assert_eq!(p.history_size(), (1, 6000));
        assert_eq!(jpgs(dir.path()), 1);
        let err = p.get("kitchen").unwrap_err().to_string();
        assert!(err.contains("\"round\""), "{err}");
        p.delete("round").unwrap();
        assert_eq!(p.snapshots("round", 10).unwrap().len(), 1, "the snapshots outlive their patrol");
    }
}
