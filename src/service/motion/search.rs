//! The search of a look that missed: when every attempt's view failed to show what was
//! asked for (`found` false after `spnpb.control.max_attempts`), the daemon scans a set
//! of views that covers what the arm can see (`kinematics::ArmModel::coverage_views` at
//! the working limits and the camera's field of view), the likeliest first — where the
//! memory last saw it (a [`SearchPrior`]), then by the score the model predicts for each
//! view and the instruction — until one is found, by the same calibration as every
//! attempt's, or the budget (`spnpb.control.search`: views, seconds) ends.
//!
//! Every view is visited as an attempt is (`super::visit`: its sample feeds the PB buffer
//! and the live data, and it is scored against the instruction) and listed in the look's
//! `attempts` with `search: true`. A search gives way at once: to a look, pose or view
//! that arrives meanwhile (the look ends with the best view seen, `found` false), to a
//! stop (the look answers `stopped`), to privacy mode (the look answers `privacy_mode`).
//! Its progress is on the event stream: `search_started`, `search_view` (n of m),
//! `search_found`, `search_not_found`.

use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;
use tokio::time::Instant;
use utoipa::ToSchema;

use crate::arm::N_CONTROLLED;
use crate::service::actors::arm::MotionReport;
use crate::service::actors::camera::Captured;
use crate::service::events::Event;
use crate::service::{Core, ServiceError};
use crate::spnpb::SearchConfig;

use super::{Attempt, Predicted};

/// Where the search should look first: the memory's "last seen at" for an instruction.
/// The search visits these views, in the order given, before the coverage views (those
/// within a third of the field of view of one of them are left out). Set one with
/// [`super::MotionQueue::set_search_prior`].
pub trait SearchPrior: Send + Sync {
    /// Joints 1–4 of views where what `instruction` (text embedding `q`) names was seen,
    /// the likeliest first (at most a few: each costs a view of the budget).
    fn last_seen(&self, instruction: &str, q: &[f32]) -> Vec<[f64; N_CONTROLLED]>;
}

/// A fixed "last seen at" list (tests, and a memory that has its answer already).
impl SearchPrior for Vec<[f64; N_CONTROLLED]> {
    fn last_seen(&self, _instruction: &str, _q: &[f32]) -> Vec<[f64; N_CONTROLLED]> {
        self.clone()
    }
}

/// How a search ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SearchEnd {
    /// A view showed it: the camera is left there.
    Found,
    /// Every view of the coverage was visited.
    Covered,
    /// `max_views` views were visited.
    MaxViews,
    /// `max_s` seconds passed.
    MaxSeconds,
    /// A look, pose or view arrived: the search gave way to it.
    GaveWay,
}

impl SearchEnd {
    fn as_str(self) -> &'static str {
        match self {
            SearchEnd::Found => "found",
            SearchEnd::Covered => "every view of the coverage seen",
            SearchEnd::MaxViews => "the most views (control.search.max_views) seen",
            SearchEnd::MaxSeconds => "the most seconds (control.search.max_s) passed",
            SearchEnd::GaveWay => "gave way to a new request",
        }
    }
}

/// What a look's search did (`LookResult::search`; absent when the attempts found it or
/// the search is off).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct SearchReport {
    /// Views visited (each is in `attempts`, with `search` true).
    pub views: usize,
    /// Views the search planned: the memory's first, then the coverage's, at most
    /// `max_views`.
    pub planned: usize,
    /// Of the planned views, how many came from the memory ("last seen at").
    pub from_memory: usize,
    /// Which attempt showed it (an index into `attempts`), if one did.
    pub found_at: Option<usize>,
    pub ended: SearchEnd,
    /// Seconds the search took.
    pub seconds: f64,
}

/// One view the search will visit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannedView {
    pub u: [f64; N_CONTROLLED],
    /// The model's predicted score q·v̂ there (NaN where there is none).
    pub score: f64,
    pub from_memory: bool,
}

/// The camera's field of view the coverage is built for: the configured one, else the
/// simulated camera's with the simulated arm, else 60 × 45°.
pub fn field_of_view(core: &Core) -> [f64; 2] {
    let s = &core.cfg.spnpb.control.search;
    if let Some(f) = s.fov_deg {
        return f;
    }
    if core.cfg.arm.kind == crate::arm::ArmKind::Sim {
        let c = &core.cfg.sim.camera;
        let h = c.hfov_deg;
        let v = 2.0 * ((h.to_radians() / 2.0).tan() * c.height as f64 / c.width as f64).atan().to_degrees();
        return [h, v];
    }
    [60.0, 45.0]
}

/// The coverage views of the working limits, by the arm's kinematics.
pub fn coverage(core: &Core) -> Vec<crate::kinematics::CoverageView> {
    let limits = core.arm.limits();
    let ranges = std::array::from_fn(|j| (limits.working[j].min, limits.working[j].max));
    core.arm_model.coverage_views(&ranges, limits.hold, field_of_view(core), core.cfg.spnpb.control.search.overlap)
}

/// Orders the views of a search: the memory's (`prior`, within the `limits`, away from the
/// views `tried`) first, then the coverage views by the model's predicted `scores`
/// (descending; the coverage's order where there are none), those whose optical axis is
/// within a third of the field of view `fov` of a view tried or from the memory last (in
/// the same order); at most `max_views`.
#[allow(clippy::too_many_arguments)]
pub fn plan(
    model: &crate::kinematics::ArmModel,
    limits: &crate::arm::JointLimits,
    fov: [f64; 2],
    prior: &[[f64; N_CONTROLLED]],
    views: &[crate::kinematics::CoverageView],
    scores: &[f64],
    tried: &[[f64; N_CONTROLLED]],
    max_views: usize,
) -> Vec<PlannedView> {
    let near = fov[0].min(fov[1]) / 3.0;
    let hold = limits.hold;
    let mut seen: Vec<(f64, f64)> = tried.iter().map(|u| model.axis_direction(u, hold)).collect();
    let mut out = Vec::new();
    let n_tried = seen.len();
    for u in prior {
        // Left out: outside the limits, listed already, or where an attempt just looked.
        let d = model.axis_direction(u, hold);
        if limits.check(u).is_err()
            || out.iter().any(|p: &PlannedView| p.u == *u)
            || seen[..n_tried].iter().any(|s| crate::kinematics::axis_angle_deg(*s, d) < near)
        {
            continue;
        }
        out.push(PlannedView { u: *u, score: f64::NAN, from_memory: true });
        seen.push(d);
    }
    let mut order: Vec<usize> = (0..views.len()).collect();
    if scores.len() == views.len() {
        order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    }
    // Views along a direction already looked at come last: an attempt that missed there
    // may have framed the object badly (from another distance, or at the frame's edge).
    let mut later = Vec::new();
    for k in order {
        let v = &views[k];
        let d = (v.azimuth_deg, v.elevation_deg);
        let score = scores.get(k).copied().unwrap_or(f64::NAN);
        let view = PlannedView { u: v.u, score, from_memory: false };
        if seen.iter().any(|s| crate::kinematics::axis_angle_deg(*s, d) < near) {
            later.push(view);
        } else {
            out.push(view);
        }
    }
    out.extend(later);
    out.truncate(max_views);
    out
}

/// A view the search visited.
pub(super) type Visited = (Attempt, MotionReport, Arc<Captured>);

/// What a search came to.
pub(super) struct Outcome {
    pub visited: Vec<Visited>,
    pub report: SearchReport,
}

/// Sends `search_not_found` if the search is dropped before it ends (a stop or shutdown
/// ended the look around it).
struct Unfinished<'a> {
    core: &'a Core,
    id: u64,
    of: usize,
    views: usize,
    start: Instant,
    done: bool,
}

impl Drop for Unfinished<'_> {
    fn drop(&mut self) {
        if !self.done {
            self.core.events.send(Event::SearchNotFound {
                id: self.id,
                views: self.views,
                of: self.of,
                seconds: self.start.elapsed().as_secs_f64(),
                reason: "stopped before it ended (a stop request or shutdown)".into(),
            });
        }
    }
}

/// What interrupts a search: privacy mode (an error) or another request (the search ends).
enum Interrupt {
    Privacy,
    GaveWay,
}

/// Resolves when the search must give way: privacy mode turned on, or another request
/// arrived (the queue's give-way counter moved, or something waits).
async fn interrupted(core: &Core, give_way: &mut tokio::sync::watch::Receiver<u64>) -> Interrupt {
    loop {
        if core.privacy.is_on() {
            return Interrupt::Privacy;
        }
        if core.motion.waiting() > 0 {
            return Interrupt::GaveWay;
        }
        // A change wakes it at once; the poll catches a flag set without one (and goes on
        // should the counter's sender be gone).
        if let Ok(Err(_)) = tokio::time::timeout(Duration::from_millis(50), give_way.changed()).await {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

fn privacy_error() -> ServiceError {
    ServiceError::Privacy(
        "privacy mode turned on while this look searched: the search ended, the view was not checked".into(),
    )
}

/// Where the visual memory last saw what `instruction` (embedding `q`) names: the joints of
/// the newest remembered frames that count as having seen it (the calibration of `found`),
/// at most `n` distinct poses (a degree apart in some joint). Empty when the memory is off
/// or empty, or has not seen it.
async fn last_seen_in_memory(core: &Core, id: u64, instruction: &str, q: &[f32], n: usize) -> Vec<[f64; N_CONTROLLED]> {
    if core.memory.db().is_err() {
        return Vec::new();
    }
    let answer = match crate::service::memory::query(core, instruction, q.to_vec(), 8 * n, 0.0).await {
        Ok(a) => a,
        Err(e) => {
            tracing::debug!("look {id}: the search does not start from the memory: {e}");
            return Vec::new();
        }
    };
    let mut out: Vec<[f64; N_CONTROLLED]> = Vec::new();
    for m in answer.frames.iter().filter(|m| m.seen) {
        let u = m.joints.commanded;
        if !out.iter().any(|o| o.iter().zip(&u).all(|(a, b)| (a - b).abs() < 1.0)) {
            out.push(u);
        }
        if out.len() >= n {
            break;
        }
    }
    out
}

/// Runs the search of look `id` after its attempts missed (`tried`: their joints).
pub(super) async fn run(
    core: &Core,
    id: u64,
    instruction: &str,
    q: &[f32],
    tried: &[[f64; N_CONTROLLED]],
    cfg: &SearchConfig,
) -> Result<Outcome, ServiceError> {
    let start = Instant::now();
    let mut give_way = core.motion.give_way_watch();
    give_way.borrow_and_update();
    let mut prior = core.motion.search_prior().map(|p| p.last_seen(instruction, q)).unwrap_or_default();
    if prior.is_empty() && cfg.memory_views > 0 {
        prior = last_seen_in_memory(core, id, instruction, q, cfg.memory_views).await;
    }
    let views = coverage(core);
    let us: Vec<[f64; N_CONTROLLED]> = views.iter().map(|v| v.u).collect();
    let qq = q.to_vec();
    let t0 = std::time::Instant::now();
    let scores = match core.brain.call(move |b| b.score_views(&qq, &us)).await? {
        Ok(s) => s,
        Err(e) => {
            tracing::debug!("look {id}: the search's views are not ordered by the model: {e}");
            Vec::new()
        }
    };
    let order_ms = t0.elapsed().as_secs_f64() * 1e3;
    let limits = core.arm.limits();
    let mut planned = plan(&core.arm_model, limits, field_of_view(core), &prior, &views, &scores, tried, usize::MAX);
    let cut = planned.len() > cfg.max_views;
    planned.truncate(cfg.max_views);
    let of = planned.len();
    let from_memory = planned.iter().filter(|p| p.from_memory).count();
    core.events.send(Event::SearchStarted {
        id,
        instruction: instruction.to_string(),
        views: of,
        from_memory,
        max_s: cfg.max_s,
    });
    let mut guard = Unfinished { core, id, of, views: 0, start, done: false };
    let mut visited: Vec<Visited> = Vec::new();
    let mut ended = SearchEnd::Covered;
    for (n, view) in planned.iter().enumerate() {
        if start.elapsed().as_secs_f64() >= cfg.max_s {
            ended = SearchEnd::MaxSeconds;
            break;
        }
        core.jobs.running(id, format!("searching: view {}/{of}", n + 1));
        let r = tokio::select! {
            r = super::visit(core, instruction, crate::service::memory::Source::Search, q, view.u) => r,
            i = interrupted(core, &mut give_way) => match i {
                Interrupt::Privacy => Err(privacy_error()),
                Interrupt::GaveWay => { ended = SearchEnd::GaveWay; break; }
            },
        };
        let (report, shot, seen) = match r {
            Ok(x) => x,
            Err(e) => {
                guard.done = true;
                core.events.send(Event::SearchNotFound {
                    id,
                    views: visited.len(),
                    of,
                    seconds: start.elapsed().as_secs_f64(),
                    reason: format!("ended: {e}"),
                });
                return Err(e);
            }
        };
        let a = Attempt {
            commanded: view.u,
            predicted: Predicted { score: view.score, sigma: f64::NAN, loss: f64::NAN },
            seen,
            // p as the view was scored (its sample may have moved it).
            pb: core.brain.view().pb.p,
            hypothesis: None,
            seen_at_s: core.uptime(shot.requested),
            optimization_ms: if n == 0 { order_ms } else { 0.0 },
            method: if view.from_memory { "search: last seen here".into() } else { "search: coverage view".into() },
            cached: false,
            motion_ms: report.seconds * 1e3,
            search: true,
        };
        guard.views = n + 1;
        core.events.send(Event::SearchView {
            id,
            n: n + 1,
            of,
            joints: view.u,
            found: seen.found,
            confidence: seen.confidence,
        });
        visited.push((a, report, shot));
        if seen.found {
            ended = SearchEnd::Found;
            break;
        }
    }
    if ended == SearchEnd::Covered && cut {
        ended = SearchEnd::MaxViews;
    }
    guard.done = true;
    let seconds = start.elapsed().as_secs_f64();
    let found_at = (ended == SearchEnd::Found).then(|| visited.len() - 1);
    match found_at {
        Some(k) => core.events.send(Event::SearchFound {
            id,
            n: k + 1,
            of,
            joints: visited[k].0.commanded,
            confidence: visited[k].0.seen.confidence,
            seconds,
        }),
        None => core.events.send(Event::SearchNotFound {
            id,
            views: visited.len(),
            of,
            seconds,
            reason: ended.as_str().into(),
        }),
    }
    let report = SearchReport { views: visited.len(), planned: of, from_memory, found_at, ended, seconds };
    Ok(Outcome { visited, report })
}
