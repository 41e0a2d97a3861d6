//! Request and response bodies of the API. Requests refuse unknown fields; the
//! validating constructors turn them into values the service can trust.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::arm::{JointLimits, N_CONTROLLED};
use crate::service::brain::{PbState, TrainedPb, TrialInfo};
use crate::service::jobs::JobKind;

fn yes() -> bool {
    true
}

/// `POST /look`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LookRequest {
    /// What to look at, e.g. "find the mug" (1 to `service.max_instruction_chars` characters).
    pub instruction: String,
    /// Wait for the arm to get there (default); `false` answers 202 with a job to follow.
    #[serde(default = "yes")]
    pub wait: bool,
    /// Also return the snapshot inline, base64 JPEG.
    #[serde(default)]
    pub inline_jpeg: bool,
}

/// `POST /pose`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseRequest {
    /// Joints 1–4, degrees, within the configured working range (5 and 6 are held).
    #[serde(deserialize_with = "four_joints")]
    pub joints: [f64; N_CONTROLLED],
    /// Wait for the arm to get there (default); `false` answers 202 with a job.
    #[serde(default = "yes")]
    pub wait: bool,
}

/// Joints 1–4 from a JSON array of any length, so that five or six angles (as pymycobot
/// takes them) get a message that says what is expected rather than serde's "trailing
/// characters".
fn four_joints<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[f64; N_CONTROLLED], D::Error> {
    let v = Vec::<f64>::deserialize(d)?;
    v.as_slice().try_into().map_err(|_| {
        serde::de::Error::custom(format!(
            "joints takes the {N_CONTROLLED} angles of joints 1–{N_CONTROLLED} in degrees, not {}{}",
            v.len(),
            if v.len() > N_CONTROLLED { "; joints 5 and 6 are held by the daemon (arm.limits.hold)" } else { "" }
        ))
    })
}

/// `POST /explore`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ExploreRequest {
    /// How long to move at random, seconds (0 < seconds ≤ `service.max_explore_s`).
    pub seconds: f64,
}

/// `POST /trials`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrialRequest {
    /// Trial name: 1–64 letters, digits, '.', '_' or '-'.
    pub name: String,
    /// Labels of the condition (e.g. {"env": "E0", "body": "B1"}), at most 16.
    #[serde(default)]
    pub labels: BTreeMap<String, String>,
    /// Length of the random motion, seconds (the paper: 100).
    pub seconds: f64,
}

/// `POST /train`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrainBody {
    /// Name of the new model: 1–64 letters, digits, '.', '_' or '-'.
    pub name: String,
    /// Trials to train on (all when empty or left out).
    #[serde(default)]
    pub trials: Vec<String>,
    /// Epochs (the brain's default when left out), 1–100000.
    #[serde(default)]
    pub epochs: Option<u32>,
}

/// `POST /pb/reset`. An empty body resets p to 0.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PbResetRequest {
    /// Reset to this training trial's p_k instead of 0.
    #[serde(default)]
    pub trial: Option<String>,
}

/// `POST /sim/state`: change the simulated room or body (simulator only).
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SimStateRequest {
    /// Environment state of the scene, e.g. "E1".
    #[serde(default)]
    pub env: Option<String>,
    /// Body state, e.g. "B1".
    #[serde(default)]
    pub body: Option<String>,
}

/// The simulator's present state.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SimStateResponse {
    pub scene: String,
    /// The names of the scene's objects: what an instruction can ask for.
    pub objects: Vec<String>,
    pub env: String,
    pub body: String,
    pub envs: Vec<String>,
    pub bodies: Vec<String>,
}

/// A job was accepted (202): follow it at `status_url`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobAccepted {
    pub job: u64,
    pub kind: JobKind,
    pub status_url: String,
    /// For motion requests: how many were ahead in the queue.
    pub queue_position: Option<usize>,
    pub message: String,
}

impl JobAccepted {
    pub fn new(job: u64, kind: JobKind, queue_position: Option<usize>, message: impl Into<String>) -> JobAccepted {
        JobAccepted { job, kind, status_url: format!("/api/v1/jobs/{job}"), queue_position, message: message.into() }
    }
}

/// Online or offline, with the reason.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct DeviceStatus {
    pub online: bool,
    pub detail: Option<String>,
}

/// The arm's part of `GET /state`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ArmState {
    pub name: String,
    pub status: DeviceStatus,
    pub moving: bool,
    /// Last target of joints 1–4, deg.
    pub commanded: Option<[f64; N_CONTROLLED]>,
    /// Last reading of all six joints, deg; none while the arm is offline and until the
    /// first reading after it came back.
    pub measured: Option<[f64; 6]>,
    /// Age of `measured`, ms.
    pub reading_age_ms: Option<f64>,
    pub limits: JointLimitsOut,
}

/// The working range of joints 1–4.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JointLimitsOut {
    /// [min, max] per joint, deg.
    pub working: Vec<[f64; 2]>,
}

impl From<&JointLimits> for JointLimitsOut {
    fn from(l: &JointLimits) -> Self {
        JointLimitsOut { working: l.working.iter().map(|r| [r.min, r.max]).collect() }
    }
}

/// The camera's part of `GET /state`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct CameraStateOut {
    pub name: String,
    pub status: DeviceStatus,
    /// Counter of the latest frame.
    pub frame_seq: Option<u64>,
    /// Age of the latest frame, ms.
    pub frame_age_ms: Option<f64>,
    /// Horizontal field of view, degrees (`[sim.camera]`, or `camera.hfov_deg` for a real
    /// camera; null when not configured): what a point of the picture is as a turn.
    pub hfov_deg: Option<f64>,
}

/// The brain's part of `GET /state`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct BrainStateOut {
    pub model: Option<String>,
    pub training: bool,
    /// Current parametric bias.
    pub pb: Vec<f32>,
    pub buffer_len: usize,
    pub buffer_capacity: usize,
    pub vlm: String,
    /// The room sensor: nearest trained state, familiarity, the best trained p_k's fit,
    /// the threshold, and whether the room counts as familiar.
    pub room: crate::service::brain::room::RoomState,
}

/// The motion queue's part of `GET /state`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct MotionStateOut {
    pub busy: bool,
    pub waiting: usize,
    pub capacity: usize,
    pub exploring: bool,
    pub recording_trial: Option<String>,
}

/// `GET /state`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StateResponse {
    pub arm: ArmState,
    pub camera: CameraStateOut,
    pub brain: BrainStateOut,
    pub motion: MotionStateOut,
    pub uptime_s: f64,
}

/// `GET /pb`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PbResponse {
    pub model: Option<String>,
    /// The trained p_k of the active model, with their trial names and labels.
    pub trained: Vec<TrainedPb>,
    #[serde(flatten)]
    pub online: PbState,
}

/// `POST /pb/reset`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PbResetResponse {
    pub p: Vec<f32>,
}

/// `GET /trials`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct TrialsResponse {
    pub trials: Vec<TrialInfo>,
}

/// `GET /models`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ModelsResponse {
    pub active: Option<String>,
    pub models: Vec<String>,
    /// Each model with what it was trained on and when and why it was made active.
    pub versions: Vec<crate::service::brain::models::ModelVersion>,
    /// Continual learning: whether a guarded retraining runs or waits, and the last decision.
    pub retrain: crate::service::brain::retrain::RetrainStatus,
}

/// `POST /models/retrain`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RetrainAccepted {
    pub job: u64,
}

/// `POST /models/{name}/activate`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ActivateResponse {
    pub model: String,
}

/// `POST /stop`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StopResponse {
    /// Whether an exploration or trial was ended.
    pub ended_exploration: bool,
    /// Looks and poses cancelled: those waiting in the queue (each answers 409 `stopped`)
    /// and the one that was running.
    pub cancelled: usize,
}

/// `GET /healthz`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Health {
    /// "ok", or "degraded" when the arm or camera is offline or no model is active.
    pub status: String,
    pub arm_online: bool,
    pub camera_online: bool,
    pub model: Option<String>,
    pub version: String,
}

/// `GET /looks`: a page of the recent looks.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct LooksResponse {
    /// Newest first.
    pub looks: Vec<crate::service::motion::looks::LookRecord>,
    /// Pass as `before` for the next (older) page; none on the last page.
    pub next_before: Option<u64>,
    /// Looks kept now.
    pub total: usize,
    /// Most looks kept (`service.keep_looks`).
    pub keep: usize,
}

/// `GET /privacy`: the state in force, and the privacy hours.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PrivacyStatus {
    pub on: bool,
    /// When it last changed, Unix seconds.
    pub since: f64,
    /// Whether privacy hours turned it on (their end turns it off).
    pub by_schedule: bool,
    /// Set while the state in force could not be stored: why, and what a restart would
    /// start with.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub warning: Option<String>,
    /// The privacy hours (`service.privacy_hours`), local time of the daemon, e.g.
    /// `["22:00-07:00"]`; empty: none.
    pub hours: Vec<String>,
}

/// `GET /auth`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct AuthResponse {
    /// Whether the daemon has a token: requests that change something need it.
    pub token_required: bool,
    /// Whether reads need it too.
    pub protect_reads: bool,
    /// Whether this request's token (header or `access_token`) is the right one, or none
    /// is needed.
    pub authorized: bool,
}

/// `POST /presets`: save the present view.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PresetRequest {
    /// 1–40 letters, digits, spaces, '-' or '_'; matched by its words, any case.
    pub name: String,
}

/// `PATCH /presets/{name}`: rename.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PresetRename {
    /// The new name.
    pub name: String,
}

/// `POST /turn`: a turn through the camera's own axes.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct TurnRequest {
    /// Degrees to the right (negative: left), within ±90.
    pub right_deg: f64,
    /// Degrees up (negative: down), within ±90.
    pub up_deg: f64,
    /// Wait for the arm to get there (default); `false` answers 202 with a job.
    pub wait: Option<bool>,
    /// Also return the snapshot inline, base64 JPEG.
    pub inline_jpeg: bool,
}

/// `POST /presets/{name}/go`.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct PresetGo {
    /// Wait for the arm to get there (default); `false` answers 202 with a job.
    pub wait: Option<bool>,
    /// Also return the snapshot inline, base64 JPEG.
    pub inline_jpeg: bool,
}

/// A preset saved (`POST /presets`, or an instruction "save this view as …" to `/look`).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PresetSaved {
    /// Always "save_preset" (for `/look`'s callers).
    pub resolved_as: String,
    pub preset: crate::service::views::Preset,
    /// Whether a preset of that name was replaced.
    pub replaced: bool,
}

/// `GET /presets`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PresetsResponse {
    pub presets: Vec<crate::service::views::Preset>,
}

/// `POST /privacy`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PrivacyRequest {
    /// On: park the arm, cover the camera, refuse every look until it is off.
    pub on: bool,
}

/// `POST /live`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LiveRequest {
    /// Keep the samples of normal use (on), or stop keeping them (off; what is kept stays).
    pub keep: bool,
}

/// `GET /watches`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct WatchesResponse {
    pub watches: Vec<crate::service::schedule::watches::Watch>,
}

/// `GET /patrols`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PatrolsResponse {
    pub patrols: Vec<crate::service::schedule::patrols::Patrol>,
    /// Snapshots in the history (all patrols) and their bytes on disk.
    pub snapshots: usize,
    pub snapshot_bytes: u64,
}

/// `GET /patrols/{name}/snapshots`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PatrolSnapshotsResponse {
    pub snapshots: Vec<crate::service::schedule::patrols::PatrolSnapshot>,
}

/// "Tell me when …" sent to `/look`: the watch it started.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct WatchStarted {
    /// Always "watch".
    pub resolved_as: String,
    pub watch: crate::service::schedule::watches::Watch,
}

/// `POST /look` with a memory question ("where did you last see my keys?"): the visual
/// memory's answer; the arm does not move.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct MemoryRecalled {
    /// Always "memory".
    pub resolved_as: String,
    #[serde(flatten)]
    pub answer: crate::service::memory::MemoryAnswer,
}
