//! Test support: a daemon on a free loopback port with the simulator behind it, a brain
//! test double, hardware wrappers that can be switched offline, and a small HTTP client.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gaze::arm::{Arm, ArmError, ArmStatus, JointTarget};
use gaze::camera::{Camera, CameraError, CameraStatus, Frame};
use gaze::config::Config;
use gaze::daemon::Daemon;
use gaze::kinematics::ArmModel;
use gaze::service::brain::*;
use gaze::service::{Core, ServiceParts};
use gaze::sim::arm::SimArm;
use gaze::sim::camera::SimCamera;
use gaze::sim::clock::WallClock;
use gaze::sim::{aim::aim_at, SharedWorld, SimWorld};
use gaze::vlm::oracle::OracleVlm;
use gaze::vlm::VisionLanguage;
use serde_json::Value;

/// The objects of the basic scene.
pub const BASIC_OBJECTS: [&str; 5] = ["mug", "headphones", "bottle", "tissue box", "clock"];

/// TEST DOUBLE of the SPNPB brain — not SPNPB. It plans by kinematics: the text embedding
/// q is matched to the scene's object names (by the oracle's text embeddings) and the
/// camera is aimed at that object's centre with `sim::aim::aim_at`, which knows the true
/// body. Its "PB update" is a plain moving average, so that the service's plumbing (ring
/// buffer fill, updates, trajectory, resets, trials, training progress) can be tested.
pub struct DoubleBrain {
    planner: Box<Planner>,
    model: Option<String>,
    models: BTreeMap<String, Vec<TrainedPb>>,
    p: Vec<f32>,
    trajectory: Vec<Vec<f32>>,
    buffer: VecDeque<CollectedSample>,
    updates: u64,
    /// Samples in the buffer before updates start (SPNPB: 100).
    pub update_threshold: usize,
    trials: Vec<(TrialInfo, Vec<CollectedSample>)>,
    recording: Option<usize>,
    /// Time each training epoch takes, so tests can watch progress.
    pub epoch_time: Duration,
    /// Set when the service flushed the brain (shutdown).
    pub flushed: Arc<AtomicBool>,
    /// Trained p_k of training runs that have not reported back yet.
    pending: BTreeMap<String, Vec<TrainedPb>>,
    /// With [`DoubleBrain::with_view_pb`]: the text embedding whose bearing p follows.
    view_pb: Option<Vec<f32>>,
    /// With [`DoubleBrain::with_confirm`]: what `confirm` answers instead of "found".
    confirmer: Option<Box<Confirmer>>,
}

/// Decides whether a view (image embedding v) shows the instruction (text embedding q).
pub type Confirmer = dyn FnMut(&[f32], &[f32]) -> bool + Send;

/// Maps a text embedding q to joints 1–4.
pub type Planner = dyn FnMut(&[f32]) -> Result<[f64; 4], BrainError> + Send;

/// Builds the brain double for a world.
pub type MakeBrain = Box<dyn FnOnce(SharedWorld, &Config) -> DoubleBrain>;

/// Buffer size of the double, as SPNPB's.
pub const BUFFER: usize = 200;

impl DoubleBrain {
    pub fn new(planner: impl FnMut(&[f32]) -> Result<[f64; 4], BrainError> + Send + 'static) -> DoubleBrain {
        DoubleBrain {
            planner: Box::new(planner),
            model: Some("double".into()),
            models: BTreeMap::from([("double".to_string(), vec![])]),
            p: vec![0.0, 0.0],
            trajectory: vec![vec![0.0, 0.0]],
            buffer: VecDeque::new(),
            updates: 0,
            update_threshold: 100,
            trials: vec![],
            recording: None,
            epoch_time: Duration::from_millis(50),
            flushed: Arc::new(AtomicBool::new(false)),
            pending: BTreeMap::new(),
            view_pb: None,
            confirmer: None,
        }
    }

    /// A "PB update" that follows the room through what the camera sees: p is the mean
    /// bearing (cos, sin of J1) of the buffered views, weighted by how much each shows
    /// `concept` (a text embedding, e.g. of "mug"). When the objects are moved about, the
    /// views change and p moves. Still not SPNPB.
    pub fn with_view_pb(mut self, concept: Vec<f32>) -> DoubleBrain {
        self.view_pb = Some(concept);
        self
    }

    /// `confirm` says found where `found(q, v)` holds (e.g. by the simulator's truth), not
    /// for every view: the look's attempts can miss and its search run.
    pub fn with_confirm(mut self, found: impl FnMut(&[f32], &[f32]) -> bool + Send + 'static) -> DoubleBrain {
        self.confirmer = Some(Box::new(found));
        self
    }

    /// The model "double" as trained on these trials (their p_k, for the PB map).
    pub fn with_trained(mut self, trained: Vec<TrainedPb>) -> DoubleBrain {
        self.models.insert("double".into(), trained);
        self
    }

    /// No model loaded (as on a fresh machine).
    pub fn without_model(mut self) -> DoubleBrain {
        self.model = None;
        self.models.clear();
        self
    }
}

impl Brain for DoubleBrain {
    fn model_name(&self) -> Option<String> {
        self.model.clone()
    }
    fn models(&self) -> Vec<String> {
        self.models.keys().cloned().collect()
    }
    fn activate(&mut self, name: &str) -> Result<(), BrainError> {
        if !self.models.contains_key(name) {
            return Err(BrainError::UnknownModel { name: name.into(), known: self.models().join(", ") });
        }
        self.model = Some(name.into());
        self.p = vec![0.0, 0.0];
        self.trajectory = vec![self.p.clone()];
        Ok(())
    }
    fn plan_view(
        &mut self,
        q: &[f32],
        _exclude: &[[f64; 4]],
        _hypotheses: Option<&[String]>,
    ) -> Result<ViewPlan, BrainError> {
        if self.model.is_none() {
            return Err(BrainError::NoModel);
        }
        let t = Instant::now();
        let u = (self.planner)(q)?;
        Ok(ViewPlan {
            u,
            score: 0.3,
            sigma: 0.05,
            loss: -0.3,
            p: self.p.clone(),
            method: "test double: aim by kinematics".into(),
            cached: false,
            hypothesis: None,
            timings: PlanTimings { optimization_ms: t.elapsed().as_secs_f64() * 1e3 },
        })
    }
    fn push_sample(&mut self, sample: &CollectedSample) -> Result<PbStep, BrainError> {
        if sample.v.iter().any(|x| !x.is_finite()) || sample.u.iter().any(|x| !x.is_finite()) {
            return Err(BrainError::Invalid("sample has non-finite values".into()));
        }
        self.buffer.push_back(sample.clone());
        while self.buffer.len() > BUFFER {
            self.buffer.pop_front();
        }
        if self.model.is_none() || self.buffer.len() < self.update_threshold {
            return Ok(PbStep::default());
        }
        let n = self.buffer.len() as f64;
        self.p = match &self.view_pb {
            None => {
                let mean = |j: usize| (self.buffer.iter().map(|s| s.u[j]).sum::<f64>() / n / 100.0) as f32;
                vec![mean(0), mean(1)]
            }
            Some(concept) => {
                let (mut c, mut s, mut w) = (0.0f64, 0.0f64, 1e-9f64);
                for x in &self.buffer {
                    let seen = f64::from(dot(&x.v, concept)).max(0.0).powi(2);
                    let a = x.u[0].to_radians();
                    (c, s, w) = (c + seen * a.cos(), s + seen * a.sin(), w + seen);
                }
                vec![(c / w) as f32, (s / w) as f32]
            }
        };
        self.trajectory.push(self.p.clone());
        self.updates += 1;
        let update = PbUpdate {
            p: self.p.clone(),
            loss: 1.0 / (1.0 + self.updates as f64),
            samples: self.buffer.len(),
            accepted: true,
            duration_ms: 0.1,
        };
        Ok(PbStep { jump: None, update: Some(update) })
    }
    fn estimate_pb(&mut self) -> Result<Option<PbJump>, BrainError> {
        Ok(None)
    }
    fn adopt_hypothesis(&mut self, trial: &str, _since_t: f64) -> Result<PbJump, BrainError> {
        Err(BrainError::UnknownTrial { name: trial.into(), known: String::new() })
    }
    /// The double aims by kinematics, so its views show what was asked for: it confirms
    /// every view.
    fn confirm(&mut self, q: &[f32], v: &[f32]) -> Result<Confirmation, BrainError> {
        if let Some(c) = self.confirmer.as_mut() {
            let found = c(q, v);
            let confidence = if found { 0.99 } else { 0.02 };
            return Ok(Confirmation { score: f64::from(dot(q, v)), confidence, found, z: 0.0, views: 0 });
        }
        Ok(Confirmation { score: f64::from(dot(q, v)), confidence: 0.99, found: true, z: 10.0, views: 0 })
    }
    fn pb(&self) -> PbState {
        PbState {
            p: self.p.clone(),
            trajectory: self.trajectory.clone(),
            buffer_len: self.buffer.len(),
            buffer_capacity: BUFFER,
            buffer_poses: self.buffer.len(),
            updates: self.updates,
            source: "double".into(),
            ..PbState::default()
        }
    }
    fn reset_pb(&mut self, to: &PbReset) -> Result<Vec<f32>, BrainError> {
        self.p = match to {
            PbReset::Zero => vec![0.0, 0.0],
            PbReset::Trial(name) => {
                let trained = self.trained_pbs();
                trained.iter().find(|t| &t.trial == name).map(|t| t.p.clone()).ok_or_else(|| {
                    BrainError::UnknownTrial {
                        name: name.clone(),
                        known: trained.iter().map(|t| t.trial.clone()).collect::<Vec<_>>().join(", "),
                    }
                })?
            }
        };
        self.buffer.clear();
        self.updates = 0;
        self.trajectory = vec![self.p.clone()];
        Ok(self.p.clone())
    }
    fn trained_pbs(&self) -> Vec<TrainedPb> {
        self.model.as_ref().and_then(|m| self.models.get(m)).cloned().unwrap_or_default()
    }
    fn start_trial(&mut self, spec: &TrialSpec) -> Result<(), BrainError> {
        if let Some(i) = self.recording {
            return Err(BrainError::TrialInProgress(self.trials[i].0.name.clone()));
        }
        if self.trials.iter().any(|(t, _)| t.name == spec.name) {
            return Err(BrainError::TrialExists(spec.name.clone()));
        }
        self.trials.push((
            TrialInfo {
                name: spec.name.clone(),
                labels: spec.labels.clone(),
                samples: 0,
                seconds: 0.0,
                recording: true,
            },
            vec![],
        ));
        self.recording = Some(self.trials.len() - 1);
        Ok(())
    }
    fn record_sample(&mut self, sample: &CollectedSample) -> Result<(), BrainError> {
        let i = self.recording.ok_or(BrainError::NoTrial)?;
        let (info, samples) = &mut self.trials[i];
        samples.push(sample.clone());
        info.samples = samples.len();
        info.seconds = samples.last().map(|l| l.t - samples[0].t).unwrap_or(0.0);
        Ok(())
    }
    fn finish_trial(&mut self) -> Result<TrialInfo, BrainError> {
        let i = self.recording.take().ok_or(BrainError::NoTrial)?;
        self.trials[i].0.recording = false;
        Ok(self.trials[i].0.clone())
    }
    fn trials(&self) -> Vec<TrialInfo> {
        self.trials.iter().map(|(t, _)| t.clone()).collect()
    }
    fn prepare_training(&mut self, req: &TrainRequest) -> Result<TrainingRun, BrainError> {
        let chosen: Vec<&(TrialInfo, Vec<CollectedSample>)> = self
            .trials
            .iter()
            .filter(|(t, _)| !t.recording && (req.trials.is_empty() || req.trials.contains(&t.name)))
            .collect();
        if chosen.is_empty() {
            return Err(BrainError::NoTrial);
        }
        let pbs: Vec<TrainedPb> = chosen
            .iter()
            .enumerate()
            .map(|(k, (t, s))| TrainedPb {
                trial: t.name.clone(),
                labels: t.labels.clone(),
                p: vec![k as f32, s.len() as f32 / 1000.0],
            })
            .collect();
        let names: Vec<String> = pbs.iter().map(|p| p.trial.clone()).collect();
        self.pending.insert(req.name.clone(), pbs);
        let (name, epochs, epoch_time) = (req.name.clone(), req.epochs.unwrap_or(3), self.epoch_time);
        Ok(Box::new(move |progress: Progress<'_>| {
            let start = Instant::now();
            let mut loss = 1.0;
            for epoch in 1..=epochs {
                std::thread::sleep(epoch_time);
                loss *= 0.5;
                if progress(&TrainProgress { epoch, epochs, loss }).is_break() {
                    return Err(BrainError::Cancelled);
                }
            }
            Ok(TrainOutcome { name, trials: names, final_loss: loss, duration_s: start.elapsed().as_secs_f64() })
        }))
    }
    fn trained(&mut self, model: &TrainOutcome) -> Result<(), BrainError> {
        let pbs = self.pending.remove(&model.name).unwrap_or_default();
        self.models.insert(model.name.clone(), pbs);
        Ok(())
    }
    fn flush(&mut self) -> Result<(), BrainError> {
        self.flushed.store(true, Ordering::SeqCst);
        Ok(())
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// A planner for the double: the object whose name's text embedding is closest to q,
/// aimed at by kinematics in the world's present state.
pub fn kinematic_planner(
    world: SharedWorld,
    cfg: &Config,
) -> impl FnMut(&[f32]) -> Result<[f64; 4], BrainError> + Send {
    let scene = world.lock().unwrap().scene.clone();
    let mut vlm = OracleVlm::new(&scene, cfg.vlm.oracle.clone()).unwrap();
    let names = scene.object_names();
    let refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let embeddings = vlm.embed_texts(&refs).unwrap();
    let limits = cfg.arm.limits.clone();
    move |q| {
        let best = (0..names.len()).max_by(|&a, &b| dot(q, &embeddings[a]).total_cmp(&dot(q, &embeddings[b]))).unwrap();
        let w = world.lock().unwrap();
        let center = w
            .object_center(&names[best])
            .ok_or_else(|| BrainError::Failed(format!("{} is not in the room", names[best])))?;
        Ok(aim_at(&w.model, &limits, &center).0)
    }
}

/// An arm that can be switched offline (a test double around the simulated arm).
pub struct SwitchableArm {
    pub inner: SimArm,
    pub offline: Arc<AtomicBool>,
}

impl Arm for SwitchableArm {
    fn name(&self) -> String {
        "sim (switchable)".into()
    }
    fn set_power(&mut self, on: bool) -> Result<(), ArmError> {
        self.inner.set_power(on)
    }
    fn send_target(&mut self, target: &JointTarget, speed: u8) -> Result<(), ArmError> {
        if self.offline.load(Ordering::SeqCst) {
            return Err(ArmError::Offline("unplugged by the test".into()));
        }
        self.inner.send_target(target, speed)
    }
    fn read_angles(&mut self) -> Result<[f64; 6], ArmError> {
        if self.offline.load(Ordering::SeqCst) {
            return Err(ArmError::Offline("unplugged by the test".into()));
        }
        self.inner.read_angles()
    }
    fn is_moving(&mut self) -> Result<bool, ArmError> {
        self.inner.is_moving()
    }
    fn stop(&mut self) -> Result<(), ArmError> {
        self.inner.stop()
    }
    fn status(&self) -> ArmStatus {
        if self.offline.load(Ordering::SeqCst) {
            ArmStatus::Offline("unplugged by the test".into())
        } else {
            ArmStatus::Online
        }
    }
}

/// A camera that can be switched offline (a test double around the simulated camera).
pub struct SwitchableCamera {
    pub inner: SimCamera,
    pub offline: Arc<AtomicBool>,
}

impl Camera for SwitchableCamera {
    fn name(&self) -> String {
        "sim (switchable)".into()
    }
    fn capture(&mut self) -> Result<Frame, CameraError> {
        if self.offline.load(Ordering::SeqCst) {
            return Err(CameraError::Offline("unplugged by the test".into()));
        }
        self.inner.capture()
    }
    fn status(&self) -> CameraStatus {
        if self.offline.load(Ordering::SeqCst) {
            CameraStatus::Offline("unplugged by the test".into())
        } else {
            CameraStatus::Online
        }
    }
}

/// The test configuration: basic scene, a fast arm and short settling so the suite is
/// quick, port 0.
pub fn test_config() -> Config {
    let mut cfg = Config::default();
    cfg.server.bind = "127.0.0.1:0".into();
    cfg.arm.speed = 100;
    cfg.sim.physics.top_speed_deg_s = 600.0;
    cfg.sim.physics.damping_ratio = 0.6;
    cfg.service.settle_ms = 300;
    cfg.service.camera_fps = 10.0;
    cfg.server.stream_fps = 10.0;
    cfg.server.ws_state_hz = 10.0;
    cfg.model.train_on_start = false;
    cfg
}

/// Options of a test daemon.
pub struct Options {
    pub cfg: Config,
    pub brain: Option<MakeBrain>,
    /// Another arm than the switchable simulated one (e.g. the MyCobot driver against the
    /// firmware emulator); the simulated camera still renders the simulated world.
    pub arm: Option<Box<dyn Arm>>,
}

impl Default for Options {
    fn default() -> Self {
        Options { cfg: test_config(), brain: None, arm: None }
    }
}

/// A daemon on a free port, with the handles a test looks behind.
pub struct App {
    pub base: String,
    pub addr: std::net::SocketAddr,
    pub world: SharedWorld,
    pub core: Arc<Core>,
    /// The whole configuration the daemon started with (`core.cfg` holds the service's
    /// sections only).
    pub cfg: Config,
    pub arm_offline: Arc<AtomicBool>,
    pub camera_offline: Arc<AtomicBool>,
    pub flushed: Arc<AtomicBool>,
    pub http: ureq::Agent,
    rt: Option<tokio::runtime::Runtime>,
    daemon: Option<Daemon>,
    _dir: tempfile::TempDir,
}

/// Starts a daemon with the default test options.
pub fn spawn_app() -> App {
    spawn_with(Options::default())
}

/// Starts a daemon with `opts`.
pub fn spawn_with(opts: Options) -> App {
    let mut cfg = opts.cfg;
    // The model folder (and the looks kept in it) of this daemon alone, unless the test
    // chose one.
    let dir = tempfile::tempdir().unwrap();
    if cfg.model.dir == Config::default().model.dir {
        cfg.model.dir = dir.path().join("models");
    }
    let world = SimWorld::new(&cfg.sim, Arc::new(WallClock::new())).unwrap().shared();
    let arm_offline = Arc::new(AtomicBool::new(false));
    let camera_offline = Arc::new(AtomicBool::new(false));
    let scene = world.lock().unwrap().scene.clone();
    let brain = match opts.brain {
        Some(make) => make(world.clone(), &cfg),
        None => DoubleBrain::new(kinematic_planner(world.clone(), &cfg)),
    };
    let flushed = brain.flushed.clone();
    let parts = ServiceParts {
        arm: opts.arm.unwrap_or_else(|| {
            Box::new(SwitchableArm {
                inner: SimArm::new(world.clone(), cfg.arm.limits.clone()),
                offline: arm_offline.clone(),
            })
        }),
        camera: Box::new(SwitchableCamera { inner: SimCamera::new(world.clone()), offline: camera_offline.clone() }),
        vlm: Box::new(OracleVlm::new(&scene, cfg.vlm.oracle.clone()).unwrap()),
        brain: Box::new(brain),
        arm_model: ArmModel::default(),
        sim: Some(world.clone()),
    };
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let daemon = rt.block_on(Daemon::start(cfg.clone(), parts)).expect("daemon starts");
    let core = daemon.core();
    let http = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .into();
    let app = App {
        base: daemon.url(),
        addr: daemon.addr,
        world,
        core,
        cfg,
        arm_offline,
        camera_offline,
        flushed,
        http,
        rt: Some(rt),
        daemon: Some(daemon),
        _dir: dir,
    };
    app.wait_until("the first frame", Duration::from_secs(10), || app.core.camera.latest().is_some());
    app
}

/// A reply: status, headers we care about, body.
pub struct Reply {
    pub status: u16,
    pub content_type: String,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }
    /// The error code of an error reply (and checks the error shape).
    pub fn code(&self) -> String {
        let v = self.json();
        assert!(v["error"]["message"].as_str().is_some_and(|m| !m.is_empty()), "no message in {v}");
        v["error"]["code"].as_str().unwrap_or_else(|| panic!("no error code in {v}")).to_string()
    }
}

impl App {
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn reply(resp: Result<ureq::http::Response<ureq::Body>, ureq::Error>) -> Reply {
        let mut resp = resp.expect("request reaches the daemon");
        let status = resp.status().as_u16();
        let content_type = resp.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
        let body = resp.body_mut().with_config().limit(64 * 1024 * 1024).read_to_vec().unwrap();
        Reply { status, content_type, body }
    }

    pub fn get(&self, path: &str) -> Reply {
        Self::reply(self.http.get(&self.url(path)).call())
    }

    pub fn get_with(&self, path: &str, headers: &[(&str, &str)]) -> Reply {
        let mut r = self.http.get(&self.url(path));
        for (k, v) in headers {
            r = r.header(*k, *v);
        }
        Self::reply(r.call())
    }

    pub fn patch(&self, path: &str, body: &Value) -> Reply {
        Self::reply(
            self.http
                .patch(&self.url(path))
                .header("content-type", "application/json")
                .send(&serde_json::to_vec(body).unwrap()),
        )
    }

    pub fn delete(&self, path: &str) -> Reply {
        Self::reply(self.http.delete(&self.url(path)).call())
    }

    pub fn post(&self, path: &str, body: &Value) -> Reply {
        self.post_raw(path, "application/json", &serde_json::to_vec(body).unwrap(), &[])
    }

    pub fn post_raw(&self, path: &str, content_type: &str, body: &[u8], headers: &[(&str, &str)]) -> Reply {
        let mut r = self.http.post(&self.url(path)).header("content-type", content_type);
        for (k, v) in headers {
            r = r.header(*k, *v);
        }
        Self::reply(r.send(body))
    }

    /// Polls `cond` every 20 ms; panics after `limit`.
    pub fn wait_until(&self, what: &str, limit: Duration, mut cond: impl FnMut() -> bool) {
        let start = Instant::now();
        while !cond() {
            assert!(start.elapsed() < limit, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Polls a job until it ends; returns it.
    pub fn wait_job(&self, id: u64, limit: Duration) -> Value {
        let start = Instant::now();
        loop {
            let j = self.get(&format!("/api/v1/jobs/{id}")).json();
            if matches!(j["status"].as_str(), Some("done" | "failed" | "cancelled")) {
                return j;
            }
            assert!(start.elapsed() < limit, "job {id} did not end: {j}");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Distance (mm) from an object's centre to the actual camera's line of sight, and the
    /// same for every object of the scene.
    pub fn sight_distances(&self) -> Vec<(String, f64)> {
        self.world.lock().unwrap().sight_distances()
    }

    /// Stops the daemon and reports whether the stop was orderly.
    pub fn stop(mut self) -> Result<(), String> {
        let d = self.daemon.take().unwrap();
        let r = self.rt.as_ref().unwrap().block_on(d.stop()).map_err(|e| e.to_string());
        r
    }
}

impl Drop for App {
    fn drop(&mut self) {
        if let (Some(d), Some(rt)) = (self.daemon.take(), self.rt.as_ref()) {
            let _ = rt.block_on(d.stop());
        }
        if let Some(rt) = self.rt.take() {
            rt.shutdown_timeout(Duration::from_secs(5));
        }
    }
}

/// A reply read off a raw socket.
#[derive(Debug)]
pub struct RawReply {
    pub status: u16,
    /// Header names in lower case.
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl RawReply {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
    }
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }
    /// The error code (and checks the error shape).
    pub fn code(&self) -> String {
        let v = self.json();
        assert!(v["error"]["message"].as_str().is_some_and(|m| !m.is_empty()), "no message in {v}");
        v["error"]["code"].as_str().unwrap_or_else(|| panic!("no error code in {v}")).to_string()
    }
}

/// Reads one HTTP/1.1 response (head, then a body of `content-length` bytes, or none when
/// it has no length: a 101 or a stream) from `s`.
pub fn read_reply(s: &mut std::net::TcpStream) -> std::io::Result<RawReply> {
    use std::io::Read;
    let mut head = Vec::new();
    let mut byte = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        if s.read(&mut byte)? == 0 {
            return Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "closed before a reply"));
        }
        head.push(byte[0]);
    }
    let text = String::from_utf8_lossy(&head).to_string();
    let mut lines = text.split("\r\n");
    let status = lines.next().and_then(|l| l.split(' ').nth(1)).and_then(|c| c.parse().ok()).unwrap_or(0);
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    let len = headers.iter().find(|(k, _)| k == "content-length").and_then(|(_, v)| v.parse().ok()).unwrap_or(0);
    let mut body = vec![0; len];
    s.read_exact(&mut body)?;
    Ok(RawReply { status, headers, body })
}

impl App {
    /// Sends `request` as it is over a new connection and reads the reply (10 s at most).
    pub fn raw(&self, request: &str) -> RawReply {
        use std::io::Write;
        let mut s = std::net::TcpStream::connect(self.addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        s.write_all(request.as_bytes()).unwrap();
        read_reply(&mut s).unwrap_or_else(|e| panic!("no reply to {request:?}: {e}"))
    }

    /// The `Host` header a client of this daemon sends.
    pub fn host(&self) -> String {
        self.addr.to_string()
    }

    /// The value of one series of `/metrics`, 0 when it is not there yet (with the daemon's
    /// token, if it has one: a token protects reads).
    pub fn metric(&self, series: &str) -> f64 {
        let auth = self.cfg.server.token.as_ref().map(|t| format!("Bearer {t}"));
        let headers: Vec<(&str, &str)> = auth.iter().map(|a| ("authorization", a.as_str())).collect();
        let t = String::from_utf8(self.get_with("/api/v1/metrics", &headers).body).unwrap();
        t.lines().find_map(|l| l.strip_prefix(series).and_then(|v| v.trim().parse().ok())).unwrap_or(0.0)
    }

    /// Whether the arm has been sent anywhere since the start.
    pub fn arm_commanded(&self) -> bool {
        self.core.arm.snapshot().commanded.is_some()
    }
}
