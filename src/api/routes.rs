//! The handlers of `/api/v1`. Each one validates its input, calls the service and shapes
//! the reply; the OpenAPI document is generated from their `#[utoipa::path]` attributes.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Extension, Path, RawQuery, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::error::{ApiError, AppJson, ErrorBody, OptionalJson};
use super::server::ServerConfig;
use super::types::*;
use crate::arm::ArmStatus;
use crate::camera::CameraStatus;
use crate::service::brain::TrainRequest;
use crate::service::jobs::{Job, JobKind};
use crate::service::motion::{LookResult, PoseResult};
use crate::service::ops::{self, Pending, Via, Waited};
use crate::service::{Core, ServiceError};

type S = State<Arc<Core>>;

fn device(online: bool, detail: Option<String>) -> DeviceStatus {
    DeviceStatus { online, detail }
}

/// How long a waiting request waits before it hands the client a job to follow instead
/// (a little under the request timeout, so the client gets an answer, not a timeout).
fn wait_budget(server: &ServerConfig) -> Duration {
    Duration::from_secs_f64((server.request_timeout_s - 1.0).max(0.5))
}

/// The `[server]` section, as the router hands it to the handlers that read it.
type Server = Extension<Arc<ServerConfig>>;

/// A queued motion's reply: at once with its job (`wait` false), or its result when it
/// ends within the wait budget, else its job to follow.
async fn answer<T: serde::Serialize>(
    server: &ServerConfig,
    pending: Pending<T>,
    wait: bool,
) -> Result<Response, ApiError> {
    let (id, kind, position) = (pending.id, pending.kind, pending.position);
    if !wait {
        return Ok((StatusCode::ACCEPTED, Json(JobAccepted::new(id, kind, Some(position), "queued"))).into_response());
    }
    match pending.wait(Some(wait_budget(server))).await? {
        Waited::Done(r) => Ok(Json(r).into_response()),
        Waited::Running { id, kind, position } => Ok((
            StatusCode::ACCEPTED,
            Json(JobAccepted::new(id, kind, Some(position), "still running; follow the job at status_url")),
        )
            .into_response()),
    }
}

/// Points the camera where the instruction says.
#[utoipa::path(post, path = "/look", tag = "view",
    request_body = LookRequest,
    responses(
        (status = 200, description = "The arm looks there now (`resolved_as`: the VLM, a preset, a relative move or back); a memory question (\"where did you last see …?\"): the memory's answer (`MemoryRecalled`, `resolved_as` \"memory\"), the arm does not move", body = LookResult),
        (status = 201, description = "\"Save this view as …\": the view was saved as a preset (`PresetSaved`); \"tell me when …\": a watch started (`WatchStarted`)", body = PresetSaved),
        (status = 202, description = "Accepted (wait = false, or still running): follow the job", body = JobAccepted),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 404, description = "\"back\" or \"again\" with nothing to go back to or repeat", body = ErrorBody),
        (status = 409, description = "The arm is exploring, or no model is active", body = ErrorBody),
        (status = 413, description = "Body too large", body = ErrorBody),
        (status = 422, description = "Invalid instruction, preset name or fields", body = ErrorBody),
        (status = 423, description = "Privacy mode is on", body = ErrorBody),
        (status = 429, description = "The motion queue is full, or the most presets are saved", body = ErrorBody),
        (status = 503, description = "Arm or camera offline", body = ErrorBody),
    ))]
pub async fn look(
    State(core): S,
    Extension(server): Server,
    AppJson(req): AppJson<LookRequest>,
) -> Result<Response, ApiError> {
    use crate::service::ops::{instruct, Instructed};
    let pending = match instruct(&core, Via::Http, &req.instruction, req.inline_jpeg).await? {
        Instructed::Look(p) => p,
        Instructed::Saved { preset, replaced } => return Ok(saved(preset, replaced)),
        Instructed::Watching(watch) => {
            let started = WatchStarted { resolved_as: "watch".into(), watch };
            return Ok((StatusCode::CREATED, Json(started)).into_response());
        }
        Instructed::Recalled(answer) => {
            return Ok(Json(MemoryRecalled { resolved_as: "memory".into(), answer }).into_response());
        }
    };
    answer(&server, pending, req.wait).await
}

/// Moves the arm to joint angles.
#[utoipa::path(post, path = "/pose", tag = "arm",
    request_body = PoseRequest,
    responses(
        (status = 200, description = "The arm is there", body = PoseResult),
        (status = 202, description = "Accepted: follow the job", body = JobAccepted),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 409, description = "The arm is exploring", body = ErrorBody),
        (status = 422, description = "Angles out of range or not numbers", body = ErrorBody),
        (status = 423, description = "Privacy mode is on", body = ErrorBody),
        (status = 429, description = "The motion queue is full", body = ErrorBody),
        (status = 503, description = "Arm offline", body = ErrorBody),
    ))]
pub async fn pose(
    State(core): S,
    Extension(server): Server,
    AppJson(req): AppJson<PoseRequest>,
) -> Result<Response, ApiError> {
    let pending = ops::pose(&core, Via::Http, req.joints)?;
    answer(&server, pending, req.wait).await
}

/// Moves at random for a while; the samples feed the PB updater.
#[utoipa::path(post, path = "/explore", tag = "arm",
    request_body = ExploreRequest,
    responses(
        (status = 202, description = "Exploring: follow the job", body = JobAccepted),
        (status = 409, description = "The arm is busy", body = ErrorBody),
        (status = 422, description = "seconds out of range", body = ErrorBody),
        (status = 423, description = "Privacy mode is on", body = ErrorBody),
        (status = 503, description = "Arm offline", body = ErrorBody),
    ))]
pub async fn explore(State(core): S, AppJson(req): AppJson<ExploreRequest>) -> Result<Response, ApiError> {
    let id = ops::explore(&core, Via::Http, req.seconds)?;
    Ok((StatusCode::ACCEPTED, Json(JobAccepted::new(id, JobKind::Explore, None, "exploring"))).into_response())
}

/// Ends an exploration or trial, cancels the looks and poses running or waiting (each
/// answers 409 `stopped`), and stops the arm where it is.
#[utoipa::path(post, path = "/stop", tag = "arm",
    responses(
        (status = 200, description = "Stopped", body = StopResponse),
        (status = 503, description = "Arm offline", body = ErrorBody),
    ))]
pub async fn stop(State(core): S) -> Result<Json<StopResponse>, ApiError> {
    let s = ops::stop(&core, Via::Http).await?;
    Ok(Json(StopResponse { ended_exploration: s.ended_exploration, cancelled: s.cancelled }))
}

/// Joints, arm and camera status, current p, buffer fill, model name.
#[utoipa::path(get, path = "/state", tag = "state", responses((status = 200, body = StateResponse)))]
pub async fn state(State(core): S) -> Json<StateResponse> {
    Json(state_of(&core))
}

/// The state as `GET /state` and the WebSocket show it.
pub fn state_of(core: &Core) -> StateResponse {
    let arm = core.arm.snapshot();
    let (cam_status, cam_name) = core.camera.status();
    let latest = core.camera.latest();
    let view = core.brain.view();
    let mode = core.motion.mode().borrow().clone();
    let (online, detail) = match &arm.status {
        ArmStatus::Online => (true, None),
        ArmStatus::Offline(d) => (false, Some(d.clone())),
    };
    let (cam_online, cam_detail) = match cam_status {
        CameraStatus::Online => (true, None),
        CameraStatus::Offline(d) => (false, Some(d)),
    };
    StateResponse {
        arm: ArmState {
            name: arm.name.clone(),
            status: device(online, detail),
            moving: arm.moving,
            commanded: arm.commanded,
            measured: arm.measured,
            reading_age_ms: arm.measured_at.map(|t| t.elapsed().as_secs_f64() * 1e3),
            limits: core.arm.limits().into(),
        },
        camera: CameraStateOut {
            name: cam_name,
            status: device(cam_online, cam_detail),
            frame_seq: latest.as_ref().map(|c| c.frame.seq),
            frame_age_ms: latest.as_ref().map(|c| c.requested.elapsed().as_secs_f64() * 1e3),
            hfov_deg: match core.cfg.camera.kind {
                crate::camera::CameraKind::Sim => Some(core.cfg.sim.camera.hfov_deg),
                _ => core.cfg.camera.hfov_deg,
            },
        },
        brain: BrainStateOut {
            model: view.model,
            training: core.brain.is_training(),
            pb: view.pb.p,
            buffer_len: view.pb.buffer_len,
            buffer_capacity: view.pb.buffer_capacity,
            vlm: core.vlm.name().to_string(),
            room: core.room.borrow().clone(),
        },
        motion: MotionStateOut {
            busy: core.motion.busy(),
            waiting: core.motion.waiting(),
            capacity: core.motion.capacity(),
            exploring: mode.exploring,
            recording_trial: mode.trial,
        },
        uptime_s: core.uptime(tokio::time::Instant::now()),
    }
}

fn jpeg(bytes: axum::body::Bytes) -> Response {
    ([(header::CONTENT_TYPE, "image/jpeg"), (header::CACHE_CONTROL, "no-store")], bytes).into_response()
}

/// The camera's latest frame.
#[utoipa::path(get, path = "/snapshot.jpg", tag = "camera",
    responses(
        (status = 200, description = "JPEG", content_type = "image/jpeg", body = Vec<u8>),
        (status = 503, description = "No frame: camera offline", body = ErrorBody),
    ))]
pub async fn snapshot(State(core): S) -> Result<Response, ApiError> {
    Ok(jpeg(ops::camera_frame(&core)?))
}

/// The frame a look took after the arm settled.
#[utoipa::path(get, path = "/looks/{id}/snapshot.jpg", tag = "view",
    params(("id" = u64, Path, description = "The look's id")),
    responses(
        (status = 200, description = "JPEG", content_type = "image/jpeg", body = Vec<u8>),
        (status = 404, description = "No such look (or it is too old)", body = ErrorBody),
        (status = 423, description = "Privacy mode is on: frames stored before it are withheld", body = ErrorBody),
    ))]
pub async fn look_snapshot(State(core): S, Path(id): Path<String>) -> Result<Response, ApiError> {
    let n: u64 = id.parse().map_err(|_| ApiError::not_found(format!("look id \"{id}\" is not a number")))?;
    let bytes = core.look_jpeg(n)?.ok_or_else(|| {
        ApiError::not_found(format!(
            "no snapshot of look {n}: it does not exist, has not finished, or is older than the last {} looks",
            core.cfg.service.keep_snapshots.max(core.cfg.service.keep_looks)
        ))
    })?;
    Ok(jpeg(bytes))
}

/// The recent looks, newest first, a page at a time; kept across restarts (the last
/// `service.keep_looks`).
#[utoipa::path(get, path = "/looks", tag = "view",
    params(
        ("limit" = Option<usize>, Query, description = "Looks per page, 1–100 (default 20)"),
        ("before" = Option<u64>, Query, description = "Only looks older than this id: the previous page's `next_before`"),
    ),
    responses(
        (status = 200, body = LooksResponse),
        (status = 422, description = "limit or before is not a number in range", body = ErrorBody),
    ))]
pub async fn looks(State(core): S, RawQuery(query): RawQuery) -> Result<Json<LooksResponse>, ApiError> {
    let (mut limit, mut before) = (20usize, None);
    for (k, v) in form_urlencoded::parse(query.unwrap_or_default().as_bytes()) {
        match k.as_ref() {
            "limit" => {
                limit = v.parse().ok().filter(|n| (1..=100).contains(n)).ok_or_else(|| {
                    ApiError::invalid("out_of_range", format!("limit \"{v}\" must be a whole number within 1–100"))
                })?
            }
            "before" => {
                before = Some(v.parse::<u64>().map_err(|_| {
                    ApiError::invalid("invalid_field", format!("before \"{v}\" must be a look id (a whole number)"))
                })?)
            }
            _ => {}
        }
    }
    let (looks, total) = core.looks.page(before, limit);
    let next_before = match looks.last() {
        Some(last) if core.looks.page(Some(last.id), 1).0.len() == 1 => Some(last.id),
        _ => None,
    };
    Ok(Json(LooksResponse { looks, next_before, total, keep: core.cfg.service.keep_looks }))
}

/// Whether a token is needed, and whether the one sent (if any) is right: a client can
/// check a token before it relies on it, whatever `server.public_reads` says.
#[utoipa::path(get, path = "/auth", tag = "state",
    responses(
        (status = 200, description = "No token needed, none sent, or the right one", body = AuthResponse),
        (status = 401, description = "The token sent is wrong", body = ErrorBody),
    ))]
pub async fn auth(
    Extension(server): Server,
    headers: axum::http::HeaderMap,
    RawQuery(query): RawQuery,
) -> Result<Json<AuthResponse>, ApiError> {
    let token_required = server.token.is_some();
    let given = super::request_token(&headers, query.as_deref(), true);
    let authorized = match (server.token.as_deref(), given) {
        (None, _) => true,
        (Some(_), None) => false,
        (Some(expected), Some(t)) if super::same_secret(&t, expected) => true,
        (Some(_), Some(_)) => {
            return Err(ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", "the bearer token is wrong"));
        }
    };
    Ok(Json(AuthResponse { token_required, protect_reads: server.reads_need_token(), authorized }))
}

/// Resets p to 0 (empty body) or to a training trial's p_k.
#[utoipa::path(post, path = "/pb/reset", tag = "pb",
    request_body(content = PbResetRequest, description = "Optional"),
    responses(
        (status = 200, body = PbResetResponse),
        (status = 404, description = "Unknown trial", body = ErrorBody),
        (status = 409, description = "Training or no model", body = ErrorBody),
    ))]
pub async fn pb_reset(
    State(core): S,
    OptionalJson(req): OptionalJson<PbResetRequest>,
) -> Result<Json<PbResetResponse>, ApiError> {
    let p = ops::reset_pb(&core, Via::Http, req.trial).await?;
    Ok(Json(PbResetResponse { p }))
}

/// Trained p_k with trial names, current p and its trajectory.
#[utoipa::path(get, path = "/pb", tag = "pb", responses((status = 200, body = PbResponse)))]
pub async fn pb(State(core): S) -> Json<PbResponse> {
    let v = core.brain.view();
    Json(PbResponse { model: v.model, trained: v.trained, online: v.pb })
}

/// Starts recording a trial: random motion for `seconds` at the collector's rate.
#[utoipa::path(post, path = "/trials", tag = "training",
    request_body = TrialRequest,
    responses(
        (status = 202, description = "Recording: follow the job", body = JobAccepted),
        (status = 409, description = "The arm is busy or the name is taken", body = ErrorBody),
        (status = 422, description = "Invalid name, labels or seconds", body = ErrorBody),
        (status = 503, description = "Arm or camera offline", body = ErrorBody),
    ))]
pub async fn start_trial(State(core): S, AppJson(req): AppJson<TrialRequest>) -> Result<Response, ApiError> {
    let id = ops::record_trial(&core, Via::Http, req.name, req.labels, req.seconds)?;
    Ok((StatusCode::ACCEPTED, Json(JobAccepted::new(id, JobKind::Trial, None, "recording"))).into_response())
}

/// Every recorded trial.
#[utoipa::path(get, path = "/trials", tag = "training", responses((status = 200, body = TrialsResponse)))]
pub async fn trials(State(core): S) -> Json<TrialsResponse> {
    Json(TrialsResponse { trials: core.brain.view().trials })
}

/// Trains a new model from recorded trials, in the background.
#[utoipa::path(post, path = "/train", tag = "training",
    request_body = TrainBody,
    responses(
        (status = 202, description = "Training: follow the job", body = JobAccepted),
        (status = 404, description = "Unknown trial", body = ErrorBody),
        (status = 409, description = "Already training", body = ErrorBody),
        (status = 422, description = "Invalid name or epochs", body = ErrorBody),
    ))]
pub async fn train(State(core): S, AppJson(req): AppJson<TrainBody>) -> Result<Response, ApiError> {
    let request = TrainRequest { name: req.name, trials: req.trials, epochs: req.epochs };
    let id = ops::train(&core, Via::Http, request)?;
    Ok((StatusCode::ACCEPTED, Json(JobAccepted::new(id, JobKind::Train, None, "training"))).into_response())
}

/// A job and its progress.
#[utoipa::path(get, path = "/jobs/{id}", tag = "jobs",
    params(("id" = u64, Path, description = "The job's id")),
    responses((status = 200, body = Job), (status = 404, description = "No such job", body = ErrorBody)))]
pub async fn job(State(core): S, Path(id): Path<String>) -> Result<Json<Job>, ApiError> {
    let n: u64 = id.parse().map_err(|_| ApiError::not_found(format!("job id \"{id}\" is not a number")))?;
    core.jobs.get(n).map(Json).ok_or_else(|| {
        ApiError::not_found(format!(
            "no job {n}: it never existed or is older than the last {} jobs",
            core.cfg.service.keep_jobs
        ))
    })
}

/// Cancels a job where that can be done: a training run ends as `cancelled` after the
/// epoch under way (nothing is saved); a trial or exploration ends at once, as with
/// `POST /stop`, keeping what it recorded. Looks and poses cannot be cancelled.
#[utoipa::path(post, path = "/jobs/{id}/cancel", tag = "jobs",
    params(("id" = u64, Path, description = "The job's id")),
    responses(
        (status = 202, description = "Cancelling: the job shows how it ended", body = Job),
        (status = 404, description = "No such job", body = ErrorBody),
        (status = 409, description = "The job has ended, or cannot be cancelled", body = ErrorBody),
    ))]
pub async fn cancel_job(State(core): S, Path(id): Path<String>) -> Result<Response, ApiError> {
    let n: u64 = id.parse().map_err(|_| ApiError::not_found(format!("job id \"{id}\" is not a number")))?;
    let job = core.jobs.get(n).ok_or_else(|| ApiError::not_found(format!("no job {n}")))?;
    let conflict = |code: &str, message: String| ApiError::new(StatusCode::CONFLICT, code, message);
    if job.status.finished() {
        let status = serde_json::to_value(job.status).ok().and_then(|v| v.as_str().map(str::to_string));
        return Err(conflict("job_finished", format!("job {n} has ended already ({})", status.unwrap_or_default())));
    }
    match job.kind {
        JobKind::Train => core.jobs.request_cancel(n),
        JobKind::Trial | JobKind::Explore if core.motion.long_job() == Some(n) => {
            core.motion.cancel_long();
            core.jobs.request_cancel(n);
        }
        JobKind::Trial | JobKind::Explore => {
            return Err(conflict("not_cancellable", format!("job {n} is not running yet; try again in a moment")));
        }
        JobKind::Look | JobKind::Pose => {
            return Err(conflict(
                "not_cancellable",
                format!("job {n} is a motion, which cannot be cancelled; POST {}/stop stops the arm", super::PREFIX),
            ));
        }
    }
    Ok((StatusCode::ACCEPTED, Json(core.jobs.get(n).unwrap_or(job))).into_response())
}

/// The models that can be activated.
#[utoipa::path(get, path = "/models", tag = "training", responses((status = 200, body = ModelsResponse)))]
pub async fn models(State(core): S) -> Json<ModelsResponse> {
    let v = core.brain.view();
    let versions = crate::service::brain::models::versions(&core.cfg.model.dir, v.model.as_deref(), &v.models);
    Json(ModelsResponse { active: v.model, models: v.models, versions, retrain: core.retrain.status(&core) })
}

/// Makes a trained model the active one (p restarts at 0).
#[utoipa::path(post, path = "/models/{name}/activate", tag = "training",
    params(("name" = String, Path, description = "Model name")),
    responses(
        (status = 200, body = ActivateResponse),
        (status = 404, description = "Unknown model", body = ErrorBody),
        (status = 409, description = "Training", body = ErrorBody),
    ))]
pub async fn activate(State(core): S, Path(name): Path<String>) -> Result<Json<ActivateResponse>, ApiError> {
    ops::activate(&core, Via::Http, &name, "asked (POST /models/{name}/activate)").await?;
    Ok(Json(ActivateResponse { model: name }))
}

/// Makes the model that was active before the present one active again.
#[utoipa::path(post, path = "/models/rollback", tag = "training",
    responses(
        (status = 200, body = ActivateResponse),
        (status = 404, description = "No earlier model (that still exists)", body = ErrorBody),
        (status = 409, description = "Training", body = ErrorBody),
    ))]
pub async fn rollback(State(core): S) -> Result<Json<ActivateResponse>, ApiError> {
    let name = ops::rollback(&core, Via::Http, "rollback (POST /models/rollback)").await?;
    Ok(Json(ActivateResponse { model: name }))
}

/// Starts a guarded retraining now: a candidate trained on the recorded and live trials,
/// promoted only if it passes the gate (`GET /models` shows the decision; the job's result
/// has the figures). Training never moves the arm.
#[utoipa::path(post, path = "/models/retrain", tag = "training",
    responses(
        (status = 202, description = "Training the candidate: follow the job", body = RetrainAccepted),
        (status = 409, description = "A training runs already", body = ErrorBody),
    ))]
pub async fn retrain(State(core): S) -> Result<Response, ApiError> {
    let id = ops::retrain(&core, Via::Http, "asked (POST /models/retrain)")?;
    Ok((StatusCode::ACCEPTED, Json(RetrainAccepted { job: id })).into_response())
}

/// Liveness and readiness in one: 200 whenever the daemon runs.
#[utoipa::path(get, path = "/healthz", tag = "state", responses((status = 200, body = Health)))]
pub async fn healthz(State(core): S) -> Json<Health> {
    let arm_online = core.arm.snapshot().online();
    let camera_online = core.camera.status().0 == CameraStatus::Online;
    let model = core.brain.view().model;
    let ok = arm_online && camera_online && model.is_some();
    Json(Health {
        status: if ok { "ok" } else { "degraded" }.into(),
        arm_online,
        camera_online,
        model,
        version: env!("CARGO_PKG_VERSION").into(),
    })
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", tag = "state",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain", body = String)))]
pub async fn metrics(
    State(core): S,
    connections: Option<axum::Extension<Arc<super::server::Connections>>>,
) -> Response {
    let mut text = core.metrics.render(&core.gauges());
    if let Some(axum::Extension(c)) = connections {
        c.render(&mut text);
    }
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], text).into_response()
}

/// The simulated room and body (simulator only).
#[utoipa::path(get, path = "/sim/state", tag = "simulator",
    responses((status = 200, body = SimStateResponse), (status = 404, description = "Not simulated", body = ErrorBody)))]
pub async fn sim_state(State(core): S) -> Result<Json<SimStateResponse>, ApiError> {
    sim_state_of(&core).map(Json)
}

fn sim_state_of(core: &Core) -> Result<SimStateResponse, ApiError> {
    let world =
        core.sim.as_ref().ok_or_else(|| ApiError::not_found("the arm is not simulated; /sim is the simulator's"))?;
    let w =
        world.lock().map_err(|_| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", "sim world poisoned"))?;
    Ok(SimStateResponse {
        objects: w.scene.object_names(),
        scene: w.scene.spec.name.clone(),
        env: w.env.env.clone(),
        body: w.body.clone(),
        envs: w.scene.env_names(),
        bodies: core.cfg.sim.bodies.keys().cloned().collect(),
    })
}

/// Changes the simulated room (environment state) or body state, as the paper's trials do.
#[utoipa::path(post, path = "/sim/state", tag = "simulator",
    request_body = SimStateRequest,
    responses(
        (status = 200, body = SimStateResponse),
        (status = 404, description = "Not simulated", body = ErrorBody),
        (status = 422, description = "Unknown env or body", body = ErrorBody),
    ))]
pub async fn set_sim_state(
    State(core): S,
    AppJson(req): AppJson<SimStateRequest>,
) -> Result<Json<SimStateResponse>, ApiError> {
    let world =
        core.sim.as_ref().ok_or_else(|| ApiError::not_found("the arm is not simulated; /sim is the simulator's"))?;
    {
        let mut w = world
            .lock()
            .map_err(|_| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", "sim world poisoned"))?;
        let body = match &req.body {
            Some(b) => Some(core.cfg.sim.body_state(b).map_err(|e| ApiError::invalid("invalid_field", e.to_string()))?),
            None => None,
        };
        if let Some(env) = &req.env {
            w.set_env(env).map_err(|e| ApiError::invalid("invalid_field", e.to_string()))?;
        }
        if let (Some(name), Some(b)) = (&req.body, body) {
            w.sync();
            w.set_body(name, b);
        }
    }
    sim_state_of(&core).map(Json)
}

fn saved(preset: crate::service::views::Preset, replaced: bool) -> Response {
    (StatusCode::CREATED, Json(PresetSaved { resolved_as: "save_preset".into(), preset, replaced })).into_response()
}

/// The saved views, in the order they were saved.
#[utoipa::path(get, path = "/presets", tag = "views",
    responses((status = 200, description = "The presets", body = PresetsResponse)))]
pub async fn presets(State(core): S) -> Json<PresetsResponse> {
    Json(PresetsResponse { presets: core.presets.list() })
}

/// Saves the present view under a name (replacing a preset of that name).
#[utoipa::path(post, path = "/presets", tag = "views",
    request_body = PresetRequest,
    responses(
        (status = 201, description = "Saved", body = PresetSaved),
        (status = 422, description = "Invalid name", body = ErrorBody),
        (status = 423, description = "Privacy mode is on", body = ErrorBody),
        (status = 429, description = "The most presets are saved", body = ErrorBody),
        (status = 503, description = "Arm or camera offline", body = ErrorBody),
    ))]
pub async fn save_preset(State(core): S, AppJson(req): AppJson<PresetRequest>) -> Result<Response, ApiError> {
    let (preset, replaced) = ops::save_preset(&core, Via::Http, &req.name).await?;
    Ok(saved(preset, replaced))
}

/// Goes to a preset (like the instruction "look at <name>").
#[utoipa::path(post, path = "/presets/{name}/go", tag = "views",
    params(("name" = String, Path, description = "The preset's name")),
    request_body(content = PresetGo, description = "Optional"),
    responses(
        (status = 200, description = "The arm is at the preset", body = LookResult),
        (status = 202, description = "Accepted: follow the job", body = JobAccepted),
        (status = 404, description = "No such preset (the message names the known ones)", body = ErrorBody),
        (status = 409, description = "The arm is exploring", body = ErrorBody),
        (status = 423, description = "Privacy mode is on", body = ErrorBody),
        (status = 429, description = "The motion queue is full", body = ErrorBody),
        (status = 503, description = "Arm offline", body = ErrorBody),
    ))]
pub async fn go_preset(
    State(core): S,
    Extension(server): Server,
    Path(name): Path<String>,
    OptionalJson(req): OptionalJson<PresetGo>,
) -> Result<Response, ApiError> {
    let pending = ops::go_preset(&core, Via::Http, &name, req.inline_jpeg)?;
    answer(&server, pending, req.wait != Some(false)).await
}

/// Turns the view by angles through the camera's own axes (the control page's tap on the
/// picture): as the relative moves ("a little more to the left") turn, clamped to the
/// working range, and answered like a look (`resolved_as: relative`, the `action` says
/// what was done and which joint stopped at its limit).
#[utoipa::path(post, path = "/turn", tag = "arm",
    request_body = TurnRequest,
    responses(
        (status = 200, description = "The arm turned the view", body = LookResult),
        (status = 202, description = "Accepted: follow the job", body = JobAccepted),
        (status = 409, description = "The arm is exploring, or a stop cancelled it", body = ErrorBody),
        (status = 422, description = "An angle out of ±90°", body = ErrorBody),
        (status = 423, description = "Privacy mode is on", body = ErrorBody),
        (status = 429, description = "The motion queue is full", body = ErrorBody),
        (status = 503, description = "Arm offline", body = ErrorBody),
    ))]
pub async fn turn(
    State(core): S,
    Extension(server): Server,
    AppJson(req): AppJson<TurnRequest>,
) -> Result<Response, ApiError> {
    let pending = ops::turn(&core, Via::Http, req.right_deg, req.up_deg, req.inline_jpeg)?;
    answer(&server, pending, req.wait != Some(false)).await
}

/// Renames a preset.
#[utoipa::path(patch, path = "/presets/{name}", tag = "views",
    params(("name" = String, Path, description = "The preset's name")),
    request_body = PresetRename,
    responses(
        (status = 200, description = "Renamed", body = crate::service::views::Preset),
        (status = 404, description = "No such preset", body = ErrorBody),
        (status = 409, description = "The new name is taken", body = ErrorBody),
        (status = 422, description = "Invalid name", body = ErrorBody),
    ))]
pub async fn rename_preset(
    State(core): S,
    Path(name): Path<String>,
    AppJson(req): AppJson<PresetRename>,
) -> Result<Json<crate::service::views::Preset>, ApiError> {
    Ok(Json(ops::rename_preset(&core, Via::Http, &name, &req.name)?))
}

/// Deletes a preset.
#[utoipa::path(delete, path = "/presets/{name}", tag = "views",
    params(("name" = String, Path, description = "The preset's name")),
    responses(
        (status = 200, description = "Deleted; the preset as it was", body = crate::service::views::Preset),
        (status = 404, description = "No such preset", body = ErrorBody),
    ))]
pub async fn delete_preset(
    State(core): S,
    Path(name): Path<String>,
) -> Result<Json<crate::service::views::Preset>, ApiError> {
    Ok(Json(ops::delete_preset(&core, Via::Http, &name)?))
}

/// The view a preset was saved with.
#[utoipa::path(get, path = "/presets/{name}/thumbnail.jpg", tag = "views",
    params(("name" = String, Path, description = "The preset's name")),
    responses(
        (status = 200, description = "JPEG", content_type = "image/jpeg"),
        (status = 404, description = "No such preset", body = ErrorBody),
        (status = 423, description = "Privacy mode is on: frames stored before it are withheld", body = ErrorBody),
    ))]
pub async fn preset_thumbnail(State(core): S, Path(name): Path<String>) -> Result<Response, ApiError> {
    Ok(jpeg(core.preset_thumbnail(&name)?))
}

/// Whether privacy mode is on, and the privacy hours that switch it.
#[utoipa::path(get, path = "/privacy", tag = "views",
    responses((status = 200, description = "The stored state and the privacy hours", body = PrivacyStatus)))]
pub async fn privacy(State(core): S) -> Json<PrivacyStatus> {
    let s = core.privacy.state();
    Json(PrivacyStatus {
        on: s.on,
        since: s.since,
        by_schedule: s.by_schedule,
        warning: s.warning,
        hours: core.cfg.service.privacy_hours.clone(),
    })
}

/// Turns privacy mode on (park the arm, cover the camera, refuse looks) or off.
#[utoipa::path(post, path = "/privacy", tag = "views",
    request_body = PrivacyRequest,
    responses(
        (status = 200, description = "Done", body = crate::service::views::PrivacyReply),
        (status = 422, description = "Invalid body", body = ErrorBody),
    ))]
pub async fn set_privacy(
    State(core): S,
    AppJson(req): AppJson<PrivacyRequest>,
) -> Result<Json<crate::service::views::PrivacyReply>, ApiError> {
    Ok(Json(ops::set_privacy(&core, Via::Http, req.on).await?))
}

/// The watches ("tell me when …"), active and recently ended.
#[utoipa::path(get, path = "/watches", tag = "views",
    responses((status = 200, description = "The watches", body = WatchesResponse)))]
pub async fn watches(State(core): S) -> Json<WatchesResponse> {
    Json(WatchesResponse { watches: core.watches.list() })
}

/// Starts a watch: look where `instruction` says, then check every `every_s` seconds
/// whether the view shows `condition`; a `watch_fired` event when it comes true.
#[utoipa::path(post, path = "/watches", tag = "views",
    request_body = crate::service::schedule::watches::WatchSpec,
    responses(
        (status = 201, description = "Watching", body = crate::service::schedule::watches::Watch),
        (status = 422, description = "Invalid fields (every_s below 2 s, …)", body = ErrorBody),
        (status = 423, description = "Privacy mode is on", body = ErrorBody),
        (status = 429, description = "The most watches are active", body = ErrorBody),
    ))]
pub async fn add_watch(
    State(core): S,
    AppJson(spec): AppJson<crate::service::schedule::watches::WatchSpec>,
) -> Result<Response, ApiError> {
    let w = ops::add_watch(&core, Via::Http, spec)?;
    Ok((StatusCode::CREATED, Json(w)).into_response())
}

fn watch_id(id: &str) -> Result<u64, ServiceError> {
    id.parse().map_err(|_| ServiceError::NotFound(format!("there is no watch {id}")))
}

/// Cancels a watch.
#[utoipa::path(delete, path = "/watches/{id}", tag = "views",
    params(("id" = u64, Path, description = "The watch's id")),
    responses(
        (status = 200, description = "Cancelled; the watch as it was", body = crate::service::schedule::watches::Watch),
        (status = 404, description = "No such watch", body = ErrorBody),
    ))]
pub async fn cancel_watch(
    State(core): S,
    Path(id): Path<String>,
) -> Result<Json<crate::service::schedule::watches::Watch>, ApiError> {
    let id = watch_id(&id)?;
    Ok(Json(ops::cancel_watch(&core, Via::Http, id)?))
}

/// The frame of a watch's last firing.
#[utoipa::path(get, path = "/watches/{id}/snapshot.jpg", tag = "views",
    params(("id" = u64, Path, description = "The watch's id")),
    responses(
        (status = 200, description = "JPEG", content_type = "image/jpeg"),
        (status = 404, description = "No such watch, or it has not fired", body = ErrorBody),
        (status = 423, description = "Privacy mode is on: frames stored before it are withheld", body = ErrorBody),
    ))]
pub async fn watch_snapshot(State(core): S, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = watch_id(&id)?;
    Ok(jpeg(core.watch_snapshot(id)?))
}

/// The patrols and how their last runs went.
#[utoipa::path(get, path = "/patrols", tag = "views",
    responses((status = 200, description = "The patrols", body = PatrolsResponse)))]
pub async fn patrols(State(core): S) -> Json<PatrolsResponse> {
    let (snapshots, snapshot_bytes) = core.patrols.history_size();
    Json(PatrolsResponse { patrols: core.patrols.list(), snapshots, snapshot_bytes })
}

/// Makes a patrol: a round of views (preset names or instructions), each held `dwell_s`
/// and photographed, run every `every_min` minutes and/or at the local times `at` (or only
/// when asked: `POST /patrols/{name}/run`).
#[utoipa::path(post, path = "/patrols", tag = "views",
    request_body = crate::service::schedule::patrols::PatrolSpec,
    responses(
        (status = 201, description = "Made", body = crate::service::schedule::patrols::Patrol),
        (status = 409, description = "A patrol of that name exists", body = ErrorBody),
        (status = 422, description = "Invalid fields (every_min below 1, a stop that is not a view, …)", body = ErrorBody),
        (status = 423, description = "Privacy mode is on", body = ErrorBody),
        (status = 429, description = "The most patrols are made", body = ErrorBody),
    ))]
pub async fn add_patrol(
    State(core): S,
    AppJson(spec): AppJson<crate::service::schedule::patrols::PatrolSpec>,
) -> Result<Response, ApiError> {
    let p = ops::add_patrol(&core, Via::Http, spec)?;
    Ok((StatusCode::CREATED, Json(p)).into_response())
}

/// One patrol.
#[utoipa::path(get, path = "/patrols/{name}", tag = "views",
    params(("name" = String, Path, description = "The patrol's name")),
    responses(
        (status = 200, description = "The patrol", body = crate::service::schedule::patrols::Patrol),
        (status = 404, description = "No such patrol (the message names the known ones)", body = ErrorBody),
    ))]
pub async fn patrol(
    State(core): S,
    Path(name): Path<String>,
) -> Result<Json<crate::service::schedule::patrols::Patrol>, ApiError> {
    Ok(Json(core.patrols.get(&name)?))
}

/// Deletes a patrol; a run in progress ends at its next stop. Its snapshots stay in the
/// history until they age out.
#[utoipa::path(delete, path = "/patrols/{name}", tag = "views",
    params(("name" = String, Path, description = "The patrol's name")),
    responses(
        (status = 200, description = "Deleted; the patrol as it was", body = crate::service::schedule::patrols::Patrol),
        (status = 404, description = "No such patrol", body = ErrorBody),
    ))]
pub async fn delete_patrol(
    State(core): S,
    Path(name): Path<String>,
) -> Result<Json<crate::service::schedule::patrols::Patrol>, ApiError> {
    Ok(Json(ops::delete_patrol(&core, Via::Http, &name)?))
}

/// Runs a patrol now (after the one running, if any).
#[utoipa::path(post, path = "/patrols/{name}/run", tag = "views",
    params(("name" = String, Path, description = "The patrol's name")),
    responses(
        (status = 202, description = "Queued: `patrol_started`, `patrol_snapshot` and `patrol_finished` events follow", body = crate::service::schedule::patrols::Patrol),
        (status = 404, description = "No such patrol", body = ErrorBody),
        (status = 409, description = "It is running or queued already", body = ErrorBody),
        (status = 423, description = "Privacy mode is on", body = ErrorBody),
    ))]
pub async fn run_patrol(State(core): S, Path(name): Path<String>) -> Result<Response, ApiError> {
    let p = ops::run_patrol(&core, Via::Http, &name)?;
    Ok((StatusCode::ACCEPTED, Json(p)).into_response())
}

/// A patrol's snapshots, newest first.
#[utoipa::path(get, path = "/patrols/{name}/snapshots", tag = "views",
    params(
        ("name" = String, Path, description = "The patrol's name"),
        ("limit" = Option<usize>, Query, description = "At most this many (1–1000, default 100)"),
    ),
    responses(
        (status = 200, description = "The snapshots", body = PatrolSnapshotsResponse),
        (status = 404, description = "No such patrol, and no snapshots of one by that name", body = ErrorBody),
        (status = 422, description = "limit is not a number in range", body = ErrorBody),
    ))]
pub async fn patrol_snapshots(
    State(core): S,
    Path(name): Path<String>,
    RawQuery(query): RawQuery,
) -> Result<Json<PatrolSnapshotsResponse>, ApiError> {
    let mut limit = 100usize;
    for (k, v) in form_urlencoded::parse(query.unwrap_or_default().as_bytes()) {
        if k == "limit" {
            limit = v.parse().ok().filter(|n| (1..=1000).contains(n)).ok_or_else(|| {
                ApiError::invalid("out_of_range", format!("limit \"{v}\" must be a whole number within 1–1000"))
            })?;
        }
    }
    Ok(Json(PatrolSnapshotsResponse { snapshots: core.patrols.snapshots(&name, limit)? }))
}

/// One snapshot of a patrol.
#[utoipa::path(get, path = "/patrols/{name}/snapshots/{id}", tag = "views",
    params(
        ("name" = String, Path, description = "The patrol's name"),
        ("id" = u64, Path, description = "The snapshot's id"),
    ),
    responses(
        (status = 200, description = "JPEG", content_type = "image/jpeg"),
        (status = 404, description = "No such snapshot (or it aged out of the history)", body = ErrorBody),
        (status = 423, description = "Privacy mode is on: frames stored before it are withheld", body = ErrorBody),
    ))]
pub async fn patrol_snapshot(State(core): S, Path((name, id)): Path<(String, String)>) -> Result<Response, ApiError> {
    let id: u64 = id.parse().map_err(|_| ServiceError::NotFound(format!("patrol \"{name}\" has no snapshot {id}")))?;
    Ok(jpeg(core.patrol_snapshot(&name, id)?))
}

/// The live data: the samples of normal use kept for continual learning, by trial.
#[utoipa::path(get, path = "/live", tag = "training",
    responses((status = 200, description = "What is kept", body = crate::service::brain::live::LiveStatus)))]
pub async fn live(State(core): S) -> Json<crate::service::brain::live::LiveStatus> {
    Json(core.live.status())
}

/// Turns keeping the samples of normal use on or off (stored; what is kept stays).
#[utoipa::path(post, path = "/live", tag = "training",
    request_body = LiveRequest,
    responses(
        (status = 200, description = "Done", body = crate::service::brain::live::LiveStatus),
        (status = 422, description = "Invalid body", body = ErrorBody),
    ))]
pub async fn set_live(
    State(core): S,
    AppJson(req): AppJson<LiveRequest>,
) -> Result<Json<crate::service::brain::live::LiveStatus>, ApiError> {
    Ok(Json(ops::set_live(&core, Via::Http, req.keep)?))
}

// ---- the visual memory ---------------------------------------------------------------

/// Asks the visual memory: the remembered frames that best match `query` (the sure
/// sightings newest first, then the other frames that count as having seen it newest
/// first, then the rest by score).
#[utoipa::path(get, path = "/memory", tag = "memory",
    params(
        ("query" = String, Query, description = "What to look for, in words (\"my keys\", \"the mug on the desk\")"),
        ("limit" = Option<usize>, Query, description = "Frames in the answer, 1–100 (default 10)"),
    ),
    responses(
        (status = 200, description = "The best-matching frames", body = crate::service::memory::MemoryAnswer),
        (status = 409, description = "The memory is off (`memory.enabled`)", body = ErrorBody),
        (status = 422, description = "No query, or limit out of range, or a query the VLM cannot embed", body = ErrorBody),
        (status = 423, description = "Privacy mode is on: remembered frames are withheld", body = ErrorBody),
    ))]
pub async fn memory(
    State(core): S,
    RawQuery(query): RawQuery,
) -> Result<Json<crate::service::memory::MemoryAnswer>, ApiError> {
    let (mut text, mut limit) = (None, 10usize);
    for (k, v) in form_urlencoded::parse(query.unwrap_or_default().as_bytes()) {
        match k.as_ref() {
            "query" | "q" => text = Some(v.into_owned()),
            "limit" => {
                limit = v.parse().ok().filter(|n| (1..=ops::MAX_RECALL_LIMIT).contains(n)).ok_or_else(|| {
                    ApiError::invalid(
                        "out_of_range",
                        format!("limit \"{v}\" must be a whole number within 1–{}", ops::MAX_RECALL_LIMIT),
                    )
                })?
            }
            _ => {}
        }
    }
    let text = text.ok_or_else(|| {
        ApiError::invalid("invalid_field", "say what to look for: GET /api/v1/memory?query=my+keys (GET /api/v1/memory/status says what the memory holds)")
    })?;
    Ok(Json(ops::recall(&core, Via::Http, &text, limit).await?))
}

/// What the visual memory holds: frames, bytes, the file's size, its bounds.
#[utoipa::path(get, path = "/memory/status", tag = "memory",
    responses((status = 200, description = "The memory's counts and bounds", body = crate::service::memory::MemoryStatus)))]
pub async fn memory_status(State(core): S) -> Json<crate::service::memory::MemoryStatus> {
    Json(core.memory.status())
}

/// Forgets remembered frames: all of them, or (`before`) those seen before a time.
#[utoipa::path(delete, path = "/memory", tag = "memory",
    params(("before" = Option<String>, Query, description = "Only frames seen before this time: Unix seconds or RFC 3339 (2026-12-24T18:00:00Z)")),
    responses(
        (status = 200, description = "Forgotten", body = crate::service::ops::Forgotten),
        (status = 409, description = "The memory is off", body = ErrorBody),
        (status = 422, description = "before is not a time", body = ErrorBody),
    ))]
pub async fn forget_memory(
    State(core): S,
    RawQuery(query): RawQuery,
) -> Result<Json<crate::service::ops::Forgotten>, ApiError> {
    let mut before = None;
    for (k, v) in form_urlencoded::parse(query.unwrap_or_default().as_bytes()) {
        if k == "before" {
            before = Some(
                crate::service::memory::parse_time(&v)
                    .map_err(|e| ApiError::invalid("invalid_field", format!("before: {e}")))?,
            );
        }
    }
    Ok(Json(ops::forget_memory(&core, Via::Http, before)?))
}

fn memory_id(id: &str) -> Result<i64, ApiError> {
    id.parse().map_err(|_| ApiError::not_found(format!("remembered frame id \"{id}\" is not a number")))
}

/// A remembered frame's thumbnail.
#[utoipa::path(get, path = "/memory/{id}/thumbnail.jpg", tag = "memory",
    params(("id" = i64, Path, description = "The frame's id")),
    responses(
        (status = 200, description = "JPEG", content_type = "image/jpeg", body = Vec<u8>),
        (status = 404, description = "No such frame (forgotten, or never seen)", body = ErrorBody),
        (status = 409, description = "The memory is off", body = ErrorBody),
        (status = 423, description = "Privacy mode is on: remembered frames are withheld", body = ErrorBody),
    ))]
pub async fn memory_thumbnail(State(core): S, Path(id): Path<String>) -> Result<Response, ApiError> {
    let n = memory_id(&id)?;
    core.privacy.refuse_stored()?;
    let db = core.memory.db()?;
    let t = db
        .thumbnail(n)
        .map_err(|e| ServiceError::Internal(e.to_string()))?
        .ok_or_else(|| ApiError::not_found(format!("there is no remembered frame {n} (forgotten, or never seen)")))?;
    Ok(jpeg(t.into()))
}

/// "Go there": moves the arm to a remembered frame's joints (through the motion queue).
#[utoipa::path(post, path = "/memory/{id}/go", tag = "memory",
    params(("id" = i64, Path, description = "The frame's id")),
    request_body(content = PresetGo, description = "Optional"),
    responses(
        (status = 200, description = "The arm is at the frame's view (`resolved_as` \"memory\")", body = LookResult),
        (status = 202, description = "Accepted: follow the job", body = JobAccepted),
        (status = 404, description = "No such frame", body = ErrorBody),
        (status = 409, description = "The arm is exploring, or the memory is off", body = ErrorBody),
        (status = 422, description = "The frame's joints are outside the arm's limits now", body = ErrorBody),
        (status = 423, description = "Privacy mode is on", body = ErrorBody),
        (status = 429, description = "The motion queue is full", body = ErrorBody),
        (status = 503, description = "Arm offline", body = ErrorBody),
    ))]
pub async fn memory_go(
    State(core): S,
    Extension(server): Server,
    Path(id): Path<String>,
    OptionalJson(req): OptionalJson<PresetGo>,
) -> Result<Response, ApiError> {
    let pending = ops::memory_go(&core, Via::Http, memory_id(&id)?, req.inline_jpeg)?;
    answer(&server, pending, req.wait != Some(false)).await
}
