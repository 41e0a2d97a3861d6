//! Open-vocabulary view control: `u = argmin L`, `L = −q·v̂ + C_τ‖τ̂‖₂`, by back-propagation
//! to the input.
//!
//! Decisions the paper leaves open:
//! - **Units.** v̂ and τ̂ are de-normalized (embedding space, N·m) before the loss, so `q·v̂`
//!   is in the units of the VLM's image–text similarity and C_τ multiplies N·m. q is
//!   L2-normalized here (a no-op for CLIP and the oracle, which already are); v̂ is not
//!   re-normalized, which keeps `q·v̂` linear in the network output.
//! - **Where u lives.** The search runs on normalized u (the network's input units), so
//!   γ_max = 0.1 is a step in standard deviations of the training data's u. After every
//!   step u is **clamped** to the joint ranges — for a box that is the Euclidean projection.
//!   The returned u is de-normalized, clamped again (rounding) and checked with
//!   [`JointLimits::check`] before it is returned.
//! - **Rates.** `n_rates` learning rates log-spaced over [γ_min, γ_max]; the current u is
//!   kept when no step improves it, so the loss never increases.
//! - **Reading.** `top_k = 1` is reading (a) of `method.md`: the best of the N_init random u,
//!   then N_epoch line-search steps. `top_k = K > 1` runs the line search from the K best
//!   initial u and keeps the best; `top_k = N_init` is reading (b).
//!
//! Two implementations of the same procedure ([`ControlMethod`]):
//! - `Plain`: the whole network on all N_init candidates, autograd for the gradient: the
//!   reference.
//! - `Fast` (default): the hidden activations of the N_init candidates depend only on p, so
//!   they are computed once per p (in bf16, and by default stored as one byte per value,
//!   [`ScreenPrecision`]) and cached; per instruction the output layer folds into a H→5
//!   projection (1 column for q·v̂, 4 for τ̂). The `screen_keep` best candidates of that
//!   screening pass are re-scored exactly in fp32, and the line search runs in fp32 from the
//!   best of those, so the result does not depend on the reduced precision unless the true
//!   best candidate is not among the `screen_keep` screened best. The cache and the exact
//!   fp32 scoring are `fast`'s ([`fast::CandidateCache`], [`fast::Exact`]): which
//!   implementation builds the cache (AMX tiles, libtorch's bf16 products, the fp32
//!   reference) is chosen when the controller is made, and nothing here depends on it.

use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::{fast, Spnpb, SpnpbError};
use crate::arm::{JointLimits, N_CONTROLLED};
use crate::store::{N_TAU, N_U};

/// Which implementation of the control procedure runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlMethod {
    /// The whole network on every candidate; autograd. The reference.
    Plain,
    /// Cached hidden activations, folded output layer, reduced-precision screening.
    Fast,
}

/// Precision of the fast method's screening pass over the N_init candidates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScreenPrecision {
    /// Activations computed in bf16 (on AMX tiles where the CPU has them), then stored as
    /// one byte each (`round(127·h)`, step 1/127 over tanh's [−1, 1]): half the bytes of
    /// `bf16` per screening pass. The dot products are exact integer sums on AVX-512 VNNI;
    /// without VNNI they run portable code, about 4× slower, and `bf16` may be faster.
    Int8,
    /// Activations computed and read in bf16.
    Bf16,
    /// Activations computed and read in fp32.
    F32,
}

/// Which reading of the paper a result used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Reading {
    /// Best random u, then the line search from it.
    A,
    /// Line search from the K best random u.
    TopK(usize),
    /// Line search from every random u.
    B,
}

/// Settings of the view controller. Defaults: the paper's schedule, reading (a).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Random initial u, N_init. Paper: 30000.
    pub n_init: usize,
    /// Learning rates tried per step, N_batch. Paper: 100.
    pub n_rates: usize,
    /// Largest learning rate γ_max. Paper: 0.1.
    pub gamma_max: f64,
    /// Smallest learning rate (the paper says only "log-spaced in (0, γ_max]"). Default 1e-4.
    pub gamma_min: f64,
    /// Line-search steps, N_epoch. Paper: 2.
    pub n_epoch: usize,
    /// Torque weight C_τ (per N·m). Paper: 1e-4.
    pub c_tau: f64,
    /// Line searches from the K best initial u: 1 = reading (a) (default), N_init = (b).
    pub top_k: usize,
    /// Implementation. Default `fast`.
    pub method: ControlMethod,
    /// Precision of the fast method's screening pass. Default `int8`. CPUs without native
    /// bf16 (AVX2-only x86_64, aarch64) screen in fp32 whatever this says.
    pub screen: ScreenPrecision,
    /// Candidates the fast method re-scores exactly after screening. Default 128.
    pub screen_keep: usize,
    /// Seed of the N_init random initial u (drawn once per controller). Default 0.
    pub seed: u64,
    /// Looks of the daemon: views tried per instruction when the view seen does not show
    /// what was asked for (closed-loop confirmation, beyond the paper). Default 3.
    pub max_attempts: usize,
    /// A further attempt's u stays at least this far (Euclidean, degrees over joints 1–4)
    /// from every u tried before for the same instruction. Default 30°, half the simulated
    /// camera's horizontal field of view: a view that far away shows other things.
    pub attempt_separation_deg: f64,
    /// A further attempt may plan under another trained p_k (a room hypothesis) when the
    /// newest this many samples favour it over the present p: after the room changed, the
    /// old p plans the old room. Default 6 (about two looks of samples); 0 turns it off.
    pub hypothesis_window: usize,
    /// Looks of the daemon: the search that scans the room when every attempt missed
    /// (`service::motion::search`).
    pub search: SearchConfig,
}

/// `[spnpb.control.search]`: when every attempt of a look missed (`found` false after
/// `max_attempts`), the daemon scans a set of views that covers what the arm can see (from
/// the kinematics and the camera's field of view at the working limits), the likeliest
/// first, until one shows what was asked for or the budget ends. The defaults were chosen
/// on `gaze eval search` (docs/results.md): the default limits' coverage at 25 % overlap is
/// 45 views (joint 1 stepped by the field of view in every row: a coverage of 33, whose
/// steps widened toward the pole, never showed a tissue box 300 mm from the base); the
/// whole coverage took up to 121 s in the simulator, so the budget covers all of it; with
/// the memory's views first, 135 of 135 looks for moved objects were found over seeds 0–4.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SearchConfig {
    /// Whether a look that missed searches. Default true.
    pub enabled: bool,
    /// Most views one search visits. Default 50 (more than the default limits' whole
    /// coverage, 45 views).
    pub max_views: usize,
    /// Most seconds one search takes; the view under way when it runs out is finished.
    /// Default 150 (the whole coverage took up to 121 s in the simulator).
    pub max_s: f64,
    /// Share of a view's field of view its neighbours in the coverage overlap. Default 0.25.
    pub overlap: f64,
    /// The camera's field of view, horizontal and vertical, degrees. Unset: the simulated
    /// camera's (`sim.camera`) with the simulated arm, else 60 × 45 (a common webcam).
    pub fov_deg: Option<[f64; 2]>,
    /// Most views taken from the visual memory before the coverage: where it last saw what
    /// is asked for (distinct poses, newest first). 0: the memory is not asked. Default 2.
    pub memory_views: usize,
}

impl Default for SearchConfig {
    fn default() -> Self {
        SearchConfig { enabled: true, max_views: 50, max_s: 150.0, overlap: 0.25, fov_deg: None, memory_views: 2 }
    }
}

impl SearchConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<(), SpnpbError> {
        let bad = |m: &str| Err(SpnpbError::Config(format!("control.search: {m}")));
        if !(1..=200).contains(&self.max_views) {
            return bad("max_views must be within 1–200");
        }
        if !(self.max_s > 0.0 && self.max_s <= 3600.0) {
            return bad("max_s must be within (0, 3600] seconds");
        }
        if !(0.0..=0.9).contains(&self.overlap) {
            return bad("overlap must be within 0–0.9");
        }
        if self.memory_views > 10 {
            return bad("memory_views must be within 0–10");
        }
        if let Some(f) = self.fov_deg {
            if !f.iter().all(|d| *d > 1.0 && *d < 180.0) {
                return bad("fov_deg must be two angles within (1, 180) degrees");
            }
        }
        Ok(())
    }
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            n_init: 30_000,
            n_rates: 100,
            gamma_max: 0.1,
            gamma_min: 1e-4,
            n_epoch: 2,
            c_tau: 1e-4,
            top_k: 1,
            method: ControlMethod::Fast,
            screen: ScreenPrecision::Int8,
            screen_keep: 128,
            seed: 0,
            max_attempts: 3,
            attempt_separation_deg: 30.0,
            hypothesis_window: 6,
            search: SearchConfig::default(),
        }
    }
}

impl ControlConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<(), SpnpbError> {
        let bad = |m: &str| Err(SpnpbError::Config(format!("control: {m}")));
        if self.n_init == 0 || self.n_rates == 0 {
            return bad("n_init and n_rates must be at least 1");
        }
        if !(self.gamma_min > 0.0 && self.gamma_min <= self.gamma_max) {
            return bad("need 0 < gamma_min ≤ gamma_max");
        }
        if !(self.c_tau >= 0.0 && self.c_tau.is_finite()) {
            return bad("c_tau must be a finite non-negative number");
        }
        if self.top_k == 0 || self.top_k > self.n_init {
            return bad("top_k must be in 1..=n_init");
        }
        if self.screen_keep < self.top_k {
            return bad("screen_keep must be at least top_k");
        }
        if !(1..=10).contains(&self.max_attempts) {
            return bad("max_attempts must be within 1–10");
        }
        if !(self.attempt_separation_deg >= 0.0 && self.attempt_separation_deg.is_finite()) {
            return bad("attempt_separation_deg must be a finite number ≥ 0");
        }
        self.search.validate()?;
        Ok(())
    }
    /// The reading this configuration runs.
    pub fn reading(&self) -> Reading {
        match self.top_k {
            1 => Reading::A,
            k if k >= self.n_init => Reading::B,
            k => Reading::TopK(k),
        }
    }
}

/// The controller's answer for one instruction.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControlResult {
    /// Target angles of joints 1–4, degrees; inside the joint ranges.
    pub u: [f64; N_CONTROLLED],
    /// `L = −q·v̂ + C_τ‖τ̂‖₂` at `u` (de-normalized units; see the module docs).
    pub loss: f64,
    /// Predicted score `q·v̂` at `u`.
    pub score: f64,
    /// Predicted standard deviation of the score, `sqrt(Σ q_d² σ̂_d)` (independent
    /// dimensions); `None` for a non-stochastic model.
    pub score_std: Option<f64>,
    /// Predicted torques τ̂ at `u`, N·m.
    pub tau: [f64; N_TAU],
    /// Predicted standard deviations of τ, N·m.
    pub tau_std: Option<[f64; N_TAU]>,
    /// Mean predicted standard deviation over all sensor dimensions, in normalized units
    /// (1 = the spread of the training data): one number for "how sure".
    pub sigma_mean: Option<f64>,
    pub method: ControlMethod,
    pub reading: Reading,
    /// Whether the fast method reused the cached hidden activations of the candidates.
    pub cache_hit: bool,
    /// Time spent in `look`.
    pub elapsed: Duration,
    /// Time per step of the procedure.
    pub phases: Vec<Phase>,
}

/// Time one step of `look` took.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Phase {
    /// `candidates` (the fast method's per-p cache; absent on a cache hit), `screen`,
    /// `rescore`, `line_search`, `finish`; `initial` and `line_search` for plain.
    pub name: &'static str,
    pub elapsed: Duration,
}

/// Collects phase timings.
#[derive(Default)]
struct Clock {
    phases: Vec<Phase>,
    last: Option<Instant>,
}

impl Clock {
    fn start() -> Self {
        Clock { phases: Vec::new(), last: Some(Instant::now()) }
    }
    fn lap(&mut self, name: &'static str) {
        let now = Instant::now();
        let elapsed = now - self.last.unwrap_or(now);
        self.phases.push(Phase { name, elapsed });
        self.last = Some(now);
    }
}

/// The fast method's per-p cache of the candidates' last hidden activations.
struct Cache {
    model_id: u64,
    /// The p the cache was built for.
    p: Vec<f32>,
    candidates: Box<dyn fast::CandidateCache>,
}

/// Model-specific state: candidates and bounds in normalized units.
struct ModelState {
    model_id: u64,
    /// The N_init random initial u, normalized [N, 4].
    u0: Tensor,
    /// The same in degrees, row-major [N·4] (for the distance to excluded views).
    u0_deg: Vec<f32>,
    lo: Tensor,
    hi: Tensor,
    /// `lo` and `hi` as values, for the fast line search.
    lo_v: [f32; N_U],
    hi_v: [f32; N_U],
    /// The line search's learning rates, log-spaced over [γ_min, γ_max].
    gammas: Vec<f32>,
}
/// The output layer folded for one instruction: `r = h·w` [B, 5], column 0 the score
/// (minus its offset), columns 1–4 τ̂ (minus their offsets).
struct Folded {
    w: Tensor,
    score0: f64,
    tau0: Tensor,
    c_tau: f64,
}

impl Folded {
    /// The loss of last hidden activations `h` (the tests' reference for [`fast::Exact`]).
    #[cfg(test)]
    fn loss(&self, h: &Tensor) -> Tensor {
        let r = h.mm(&self.w);
        let score = r.narrow(1, 0, 1).squeeze_dim(1) + self.score0;
        let tau = r.narrow(1, 1, N_TAU as i64) + &self.tau0;
        let tn = (tau.square().sum_dim_intlist(1, false, Kind::Float) + 1e-12).sqrt();
        tn * self.c_tau - score
    }
}

/// One start of the fast method's line search: u (normalized) and its loss.
struct Start {
    u: [f32; N_U],
    loss: f32,
}

/// The view controller. Holds the random initial u and the fast method's cache; call
/// [`ViewController::look`] with the model, the instruction's text embedding and the
/// current p.
pub struct ViewController {
    cfg: ControlConfig,
    limits: JointLimits,
    /// Which code the fast method's candidate cache may use (`fast`).
    backend: fast::Backend,
    state: Option<ModelState>,
    cache: Option<Cache>,
}

impl ViewController {
    /// A controller over the joint ranges `limits.working`.
    pub fn new(cfg: ControlConfig, limits: JointLimits) -> Result<ViewController, SpnpbError> {
        Self::with_backend(cfg, limits, fast::Backend::detect())
    }

    /// [`ViewController::new`] with the fast method's code chosen by the caller (tests run
    /// every backend on every machine).
    pub fn with_backend(
        cfg: ControlConfig,
        limits: JointLimits,
        backend: fast::Backend,
    ) -> Result<ViewController, SpnpbError> {
        cfg.validate()?;
        limits.validate().map_err(SpnpbError::Config)?;
        Ok(ViewController { cfg, limits, backend, state: None, cache: None })
    }

    pub fn config(&self) -> &ControlConfig {
        &self.cfg
    }
    pub fn limits(&self) -> &JointLimits {
        &self.limits
    }
    /// Which implementation holds the fast method's candidate cache (`torch_f32`,
    /// `torch_bf16`, `torch_bf16_int8`, `amx_int8`); `None` before the first fast look.
    pub fn implementation(&self) -> Option<&'static str> {
        self.cache.as_ref().map(|c| c.candidates.name())
    }

    /// Drops the cached hidden activations (they are also dropped whenever p or the model
    /// changes).
    pub fn invalidate(&mut self) {
        self.cache = None;
    }

    fn state(&mut self, model: &Spnpb) -> &ModelState {
        if self.state.as_ref().is_none_or(|s| s.model_id != model.id()) {
            self.cache = None;
            let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed);
            let w = &self.limits.working;
            let mut u = Vec::with_capacity(self.cfg.n_init * N_U);
            for _ in 0..self.cfg.n_init {
                u.extend(w.iter().map(|r| rng.gen_range(r.min..=r.max) as f32));
            }
            let _g = tch::no_grad_guard();
            let u0 = model.normalize_u(&Tensor::from_slice(&u).view([self.cfg.n_init as i64, N_U as i64]));
            let bound = |f: fn(&crate::arm::Range) -> f64| {
                let v: Vec<f32> = w.iter().map(|r| f(r) as f32).collect();
                model.normalize_u(&Tensor::from_slice(&v))
            };
            let (lo, hi) = (bound(|r| r.min), bound(|r| r.max));
            let values = |t: &Tensor| {
                let v = Vec::<f32>::try_from(t).expect("float bounds");
                <[f32; N_U]>::try_from(v.as_slice()).expect("one bound per joint")
            };
            let gammas = Tensor::logspace(
                self.cfg.gamma_min.log10(),
                self.cfg.gamma_max.log10(),
                self.cfg.n_rates as i64,
                10.0,
                (Kind::Float, Device::Cpu),
            );
            let gammas = Vec::<f32>::try_from(gammas).expect("float rates");
            self.state = Some(ModelState {
                gammas,
                model_id: model.id(),
                u0,
                u0_deg: u,
                lo_v: values(&lo),
                hi_v: values(&hi),
                lo,
                hi,
            });
        }
        self.state.as_ref().expect("just built")
    }

    /// Chooses u for the instruction embedding `q` (N_v values) under PB `p`.
    pub fn look(&mut self, model: &Spnpb, q: &[f32], p: &[f32]) -> Result<ControlResult, SpnpbError> {
        self.look_excluding(model, q, p, &[])
    }

    /// [`ViewController::look`] with the initial u closer than `attempt_separation_deg` to
    /// any of `exclude` (degrees) left out: the next attempt of a look whose earlier views
    /// did not show what was asked for. The result keeps that distance too (when the line
    /// search would end closer, its start is returned).
    pub fn look_excluding(
        &mut self,
        model: &Spnpb,
        q: &[f32],
        p: &[f32],
        exclude: &[[f64; N_CONTROLLED]],
    ) -> Result<ControlResult, SpnpbError> {
        let start = Instant::now();
        model.check_p(p)?;
        if q.len() != model.n_v() {
            return Err(SpnpbError::Input(format!(
                "instruction embedding has {} values, the model's embedding dimension is {}",
                q.len(),
                model.n_v()
            )));
        }
        let norm = q.iter().map(|x| x * x).sum::<f32>().sqrt();
        if !norm.is_finite() || norm == 0.0 {
            return Err(SpnpbError::Input("instruction embedding is zero or not finite".into()));
        }
        let qn: Vec<f32> = q.iter().map(|x| x / norm).collect();
        if self.cfg.method == ControlMethod::Fast {
            // Wake the helper thread of the fast method's passes now, while the instruction
            // is being prepared.
            fast::wake_helper();
        }
        let _ = self.state(model);
        let allowed = self.allowed(exclude);
        if allowed.as_ref().is_some_and(|a| !a.iter().any(|x| *x)) {
            return Err(SpnpbError::Input("every candidate view is excluded by earlier attempts".into()));
        }
        let mut clock = Clock::start();
        let (u_norm, cache_hit) = {
            let _g = tch::no_grad_guard();
            let qt = Tensor::from_slice(&qn);
            let pt = Tensor::from_slice(p);
            match self.cfg.method {
                ControlMethod::Plain => (self.plain(model, &qt, &pt, allowed.as_deref(), exclude, &mut clock), false),
                ControlMethod::Fast => self.fast(model, &qt, &pt, p, allowed.as_deref(), exclude, &mut clock),
            }
        };
        let mut r = self.finish(model, &qn, p, &u_norm, cache_hit, start)?;
        clock.lap("finish");
        r.phases = clock.phases;
        r.elapsed = start.elapsed();
        Ok(r)
    }

    /// The loss of full network outputs `out` [B, n_out] (normalized), de-normalized.
    fn full_loss(&self, model: &Spnpb, out: &Tensor, q: &Tensor) -> Tensor {
        let nt = model.norm_t();
        let n_v = model.n_v() as i64;
        let mean = out.narrow(1, 0, n_v + N_TAU as i64) * &nt.s_std + &nt.s_mean;
        let score = mean.narrow(1, 0, n_v).mv(q);
        let tau = mean.narrow(1, n_v, N_TAU as i64);
        let tn = (tau.square().sum_dim_intlist(1, false, Kind::Float) + 1e-12).sqrt();
        tn * self.cfg.c_tau - score
    }

    fn plain_input(model: &Spnpb, u: &Tensor, p: &Tensor) -> Tensor {
        if model.n_p() > 0 {
            let n = u.size()[0];
            Tensor::cat(&[u.shallow_clone(), p.view([1, -1]).expand([n, -1], false)], 1)
        } else {
            u.shallow_clone()
        }
    }

    fn gammas(&self) -> Tensor {
        Tensor::from_slice(&self.state.as_ref().expect("state built").gammas)
    }

    /// Per initial u, whether it keeps `attempt_separation_deg` from every excluded view;
    /// `None` when nothing is excluded.
    fn allowed(&self, exclude: &[[f64; N_CONTROLLED]]) -> Option<Vec<bool>> {
        if exclude.is_empty() {
            return None;
        }
        let st = self.state.as_ref().expect("state built");
        Some(st.u0_deg.chunks_exact(N_U).map(|u| self.keeps_away(u, exclude)).collect())
    }

    /// Whether `u` (degrees) keeps `attempt_separation_deg` from every excluded view.
    fn keeps_away(&self, u: &[f32], exclude: &[[f64; N_CONTROLLED]]) -> bool {
        let r2 = self.cfg.attempt_separation_deg.powi(2);
        exclude.iter().all(|e| u.iter().zip(e).map(|(a, b)| (f64::from(*a) - b).powi(2)).sum::<f64>() >= r2)
    }

    /// The normalized u [1, 4] in degrees.
    fn degrees(&self, model: &Spnpb, u_norm: &Tensor) -> Vec<f32> {
        let n = model.normalization();
        let u: Vec<f32> = Vec::try_from(u_norm.reshape([-1])).expect("float u");
        u.iter().zip(n.u_mean.iter().zip(&n.u_std)).map(|(x, (m, d))| x * d + m).collect()
    }

    /// `refined` unless it came closer to an excluded view than allowed; then `start`.
    fn keep_separation(
        &self,
        model: &Spnpb,
        refined: Tensor,
        start: Tensor,
        exclude: &[[f64; N_CONTROLLED]],
    ) -> Tensor {
        if exclude.is_empty() || self.keeps_away(&self.degrees(model, &refined), exclude) {
            refined
        } else {
            start
        }
    }

    /// N_epoch line-search steps from `starts` [K, 4] (normalized) with `loss_of` [B] over
    /// candidates [B, 4]; returns the best final u [1, 4].
    fn line_search(&self, starts: Tensor, start_loss: Tensor, loss_of: impl Fn(&Tensor) -> Tensor) -> Tensor {
        let st = self.state.as_ref().expect("state built");
        let gam = self.gammas();
        let k = starts.size()[0];
        let r = self.cfg.n_rates as i64;
        let (mut u, mut lu) = (starts, start_loss);
        for _ in 0..self.cfg.n_epoch {
            let g = tch::with_grad(|| {
                let x = u.detach().set_requires_grad(true);
                let l = loss_of(&x).sum(Kind::Float);
                Tensor::run_backward(&[l], &[&x], false, false).pop().expect("one gradient")
            });
            // [K, R, 4] candidates u − γ·g, clamped to the joint box.
            let cand = (u.unsqueeze(1) - gam.view([1, r, 1]) * g.unsqueeze(1)).clamp_tensor(Some(&st.lo), Some(&st.hi));
            let lc = loss_of(&cand.view([k * r, N_U as i64])).view([k, r]);
            // Keep the current u when no rate improves it.
            let all_l = Tensor::cat(&[lu.view([k, 1]), lc], 1);
            let all_u = Tensor::cat(&[u.unsqueeze(1), cand], 1);
            let best = all_l.argmin(1, false);
            u = all_u.gather(1, &best.view([k, 1, 1]).expand([k, 1, N_U as i64], false), false).squeeze_dim(1);
            lu = all_l.gather(1, &best.view([k, 1]), false).squeeze_dim(1);
        }
        let i = lu.argmin(0, false).int64_value(&[]);
        u.narrow(0, i, 1)
    }

    /// The reference: the whole network on every candidate.
    fn plain(
        &self,
        model: &Spnpb,
        q: &Tensor,
        p: &Tensor,
        allowed: Option<&[bool]>,
        exclude: &[[f64; N_CONTROLLED]],
        clock: &mut Clock,
    ) -> Tensor {
        let st = self.state.as_ref().expect("state built");
        let net = model.net();
        let loss_of = |u: &Tensor| self.full_loss(model, &net.forward(&Self::plain_input(model, u, p)), q);
        let mut l0 = loss_of(&st.u0);
        let mut k = self.cfg.top_k;
        if let Some(a) = allowed {
            let mask = Tensor::from_slice(&a.iter().map(|&x| if x { 0f32 } else { f32::INFINITY }).collect::<Vec<_>>());
            l0 += mask;
            k = k.min(a.iter().filter(|x| **x).count());
        }
        let (lk, ik) = l0.topk(k as i64, 0, false, true);
        clock.lap("initial");
        let starts = st.u0.index_select(0, &ik);
        let first = starts.narrow(0, 0, 1);
        let u = self.line_search(starts, lk, loss_of);
        clock.lap("line_search");
        self.keep_separation(model, u, first, exclude)
    }

    fn folded(&self, model: &Spnpb, q: &Tensor) -> Folded {
        let fz = model.frozen();
        let nt = model.norm_t();
        let n_v = model.n_v() as i64;
        let sd_v = nt.s_std.narrow(0, 0, n_v);
        let qs = q * &sd_v;
        let w_v = fz.w_out.narrow(1, 0, n_v);
        let (w_t, tau0) = model.tau_head();
        let w = Tensor::cat(&[w_v.mv(&qs).unsqueeze(1), w_t], 1).contiguous();
        let score0 = (fz.b_out.narrow(0, 0, n_v).dot(&qs) + nt.s_mean.narrow(0, 0, n_v).dot(q)).double_value(&[]);
        Folded { w, score0, tau0, c_tau: self.cfg.c_tau }
    }

    /// Cached hidden activations, folded output layer, screening, fp32 refinement.
    #[allow(clippy::too_many_arguments)]
    fn fast(
        &mut self,
        model: &Spnpb,
        q: &Tensor,
        pt: &Tensor,
        p: &[f32],
        allowed: Option<&[bool]>,
        exclude: &[[f64; N_CONTROLLED]],
        clock: &mut Clock,
    ) -> (Tensor, bool) {
        let hit = self.cache.as_ref().is_some_and(|c| c.model_id == model.id() && c.p == p);
        if !hit {
            // Reuse the buffers of the previous p where they fit.
            let mut candidates = match self.cache.take().filter(|c| c.model_id == model.id()) {
                Some(c) => c.candidates,
                None => fast::candidate_cache(model, self.cfg.screen, self.backend),
            };
            candidates.build(model, &self.state.as_ref().expect("state built").u0, pt);
            self.cache = Some(Cache { model_id: model.id(), p: p.to_vec(), candidates });
            clock.lap("candidates");
        }
        let st = self.state.as_ref().expect("state built");
        let cache = self.cache.as_ref().expect("cache built");
        let fz = model.frozen();
        let folded = self.folded(model, q);
        let exact = fast::Exact::new(fz, &folded.w, folded.score0, &folded.tau0, folded.c_tau, &fz.bias1(pt));

        // Screening pass over every candidate from the cache: only q·v̂ depends on the
        // instruction, one dot product per candidate, plus the cached ‖τ̂‖.
        let n_allowed = allowed.map_or(self.cfg.n_init, |a| a.iter().filter(|x| **x).count());
        let keep = self.cfg.screen_keep.min(n_allowed);
        let w_q: Vec<f32> = Vec::try_from(folded.w.narrow(1, 0, 1).reshape([-1])).expect("float weights");
        let tau_norm = cache.candidates.tau_norm();
        let n = tau_norm.len();
        let mut score = vec![0f32; n];
        cache.candidates.scores(&w_q, &mut score);
        let (s0, ct) = (folded.score0 as f32, folded.c_tau as f32);
        let mut loss: Vec<f32> = score.iter().zip(tau_norm).map(|(s, t)| ct * t - (s + s0)).collect();
        if let Some(a) = allowed {
            loss.iter_mut().zip(a).filter(|(_, ok)| !**ok).for_each(|(l, _)| *l = f32::INFINITY);
        }
        let mut ix: Vec<i64> = (0..n as i64).collect();
        if keep < n {
            ix.select_nth_unstable_by(keep - 1, |a, b| loss[*a as usize].total_cmp(&loss[*b as usize]));
            ix.truncate(keep);
        }
        let idx = Tensor::from_slice(&ix);
        clock.lap("screen");
        // Exact fp32 scores of the survivors; the K best start the line search.
        let u_keep = st.u0.index_select(0, &idx);
        let loss = exact.losses_split(&u_keep);
        let mut order: Vec<usize> = (0..loss.len()).collect();
        order.sort_by(|a, b| loss[*a].total_cmp(&loss[*b]));
        let u_rows = Vec::<f32>::try_from(u_keep.reshape([-1])).expect("float u");
        let starts: Vec<Start> = order[..self.cfg.top_k.min(order.len())]
            .iter()
            .map(|&i| {
                let mut u = [0f32; N_U];
                u.copy_from_slice(&u_rows[i * N_U..(i + 1) * N_U]);
                Start { u, loss: loss[i] }
            })
            .collect();
        clock.lap("rescore");
        let first = Tensor::from_slice(&starts[0].u).view([1, N_U as i64]);
        let u = self.refine(fz, &exact, starts);
        clock.lap("line_search");
        (self.keep_separation(model, u, first, exclude), hit)
    }

    /// The fast method's line search: the same steps as [`ViewController::line_search`]
    /// (N_epoch steps, every rate tried, the current u kept when no rate improves it), with
    /// the bookkeeping in plain Rust instead of small tensor ops.
    fn refine(&self, fz: &super::net::Frozen, exact: &fast::Exact, mut starts: Vec<Start>) -> Tensor {
        let st = self.state.as_ref().expect("state built");
        let gam = &st.gammas;
        let (lo, hi) = (&st.lo_v, &st.hi_v);
        let r = gam.len();
        for _ in 0..self.cfg.n_epoch {
            // Candidates u − γ·g, clamped to the joint box, [K·R, 4].
            let u: Vec<f32> = starts.iter().flat_map(|s| s.u).collect();
            let g = exact.grad(fz, &Tensor::from_slice(&u).view([starts.len() as i64, N_U as i64]));
            let g = Vec::<f32>::try_from(g.reshape([-1])).expect("float gradient");
            let mut cand = Vec::with_capacity(starts.len() * r * N_U);
            for (s, g) in starts.iter().zip(g.chunks_exact(N_U)) {
                for gm in gam {
                    for c in 0..N_U {
                        cand.push((s.u[c] - gm * g[c]).max(lo[c]).min(hi[c]));
                    }
                }
            }
            let loss = exact.losses_split(&Tensor::from_slice(&cand).view([(starts.len() * r) as i64, N_U as i64]));
            for (k, s) in starts.iter_mut().enumerate() {
                // The first of the best: the current u wins ties.
                for j in 0..r {
                    let row = k * r + j;
                    if loss[row] < s.loss {
                        s.loss = loss[row];
                        s.u.copy_from_slice(&cand[row * N_U..(row + 1) * N_U]);
                    }
                }
            }
        }
        let mut best = &starts[0];
        for s in &starts[1..] {
            if s.loss < best.loss {
                best = s;
            }
        }
        Tensor::from_slice(&best.u).view([1, N_U as i64])
    }

    /// De-normalizes, clamps and checks u, and predicts score, torques and σ there.
    fn finish(
        &self,
        model: &Spnpb,
        q: &[f32],
        p: &[f32],
        u_norm: &Tensor,
        cache_hit: bool,
        start: Instant,
    ) -> Result<ControlResult, SpnpbError> {
        let nt = model.norm_t();
        let u_deg: Vec<f32> =
            Vec::try_from((u_norm.detach().view([-1]) * &nt.u_std + &nt.u_mean).to_kind(Kind::Float))?;
        let mut u = [0f64; N_CONTROLLED];
        for (i, r) in self.limits.working.iter().enumerate() {
            // De-normalizing can land a rounding error outside a bound the search sat on.
            u[i] = (u_deg[i] as f64).clamp(r.min, r.max);
        }
        self.limits.check(&u)?;
        let u32s = [u[0] as f32, u[1] as f32, u[2] as f32, u[3] as f32];
        let pred = model.predict(&[u32s], p)?.pop().expect("one prediction");
        let score: f64 = pred.v.iter().zip(q).map(|(a, b)| (*a as f64) * (*b as f64)).sum();
        let tau = pred.tau.map(|x| x as f64);
        let loss = -score + self.cfg.c_tau * tau.iter().map(|x| x * x).sum::<f64>().sqrt();
        let score_std = pred
            .v_var
            .as_ref()
            .map(|var| var.iter().zip(q).map(|(v, qd)| (*v as f64) * (*qd as f64).powi(2)).sum::<f64>().sqrt());
        let tau_std = pred.tau_var.map(|v| v.map(|x| (x as f64).sqrt()));
        let sigma_mean = pred.v_var.as_ref().zip(pred.tau_var.as_ref()).map(|(vv, tv)| {
            let sd = &model.normalization().s_std;
            let all = vv.iter().chain(tv.iter());
            all.zip(sd).map(|(v, s)| (*v as f64).sqrt() / *s as f64).sum::<f64>() / sd.len() as f64
        });
        Ok(ControlResult {
            u,
            loss,
            score,
            score_std,
            tau,
            tau_std,
            sigma_mean,
            method: self.cfg.method,
            reading: self.cfg.reading(),
            cache_hit,
            elapsed: start.elapsed(),
            phases: Vec::new(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spnpb::synthetic::SyntheticWorld;
    use crate::spnpb::{train, TrainConfig};

    /// A model of 8-dimensional views, two trials, trained for a few epochs.
    fn small_model(epochs: usize) -> Spnpb {
        let data = SyntheticWorld::new(8).dataset(&[("a", -0.3), ("b", 0.3)], 100, 3);
        train(&data, &TrainConfig { max_epochs: epochs, val_fraction: 0.0, ..TrainConfig::default() }, |_| {})
            .unwrap()
            .model
    }

    #[test]
    fn hand_written_gradient_matches_autograd() {
        tch::set_num_threads(1);
        let m = small_model(3);
        let vc = ViewController::new(ControlConfig::default(), JointLimits::default()).unwrap();
        let q = Tensor::from_slice(&[0.3f32, -0.2, 0.5, 0.1, -0.4, 0.2, 0.6, -0.1]);
        let folded = vc.folded(&m, &(&q / q.norm().double_value(&[])));
        let fz = m.frozen();
        let b1p = fz.bias1(&Tensor::from_slice(&[0.1f32, -0.2]));
        let exact = fast::Exact::new(fz, &folded.w, folded.score0, &folded.tau0, folded.c_tau, &b1p);
        let u = Tensor::randn([40, N_U as i64], (Kind::Float, Device::Cpu));
        let want = tch::with_grad(|| {
            let x = u.detach().set_requires_grad(true);
            let l = folded.loss(exact.hidden(&x).last().unwrap()).sum(Kind::Float);
            Tensor::run_backward(&[l], &[&x], false, false).pop().unwrap()
        });
        let _g = tch::no_grad_guard();
        let got = exact.grad(fz, &u);
        let scale = want.abs().max().double_value(&[]);
        assert!(scale > 1e-6, "a gradient to compare");
        let err = (&got - &want).abs().max().double_value(&[]);
        assert!(err < 1e-5 * scale, "hand-written {got} vs autograd {want}");
        // The batch's losses, split over two threads, are the folded loss of the same rows.
        let l = Vec::<f32>::try_from(folded.loss(exact.hidden(&u).last().unwrap())).unwrap();
        let got = exact.losses_split(&u);
        assert_eq!(got.len(), l.len());
        for (a, b) in got.iter().zip(&l) {
            assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "{a} vs {b}");
        }
    }

    /// Every screen precision finds the view the fp32 reference screen finds on a small
    /// model (the survivors are re-scored exactly in fp32).
    #[test]
    fn every_screen_precision_finds_the_reference_screens_view() {
        tch::set_num_threads(1);
        let m = small_model(5);
        let q = [0.3f32, -0.2, 0.5, 0.1, -0.4, 0.2, 0.6, -0.1];
        let p = [0.1f32, -0.2];
        let look = |screen| {
            let cfg = ControlConfig { n_init: 2000, screen, ..ControlConfig::default() };
            let vc = ViewController::with_backend(cfg, JointLimits::default(), fast::Backend::Portable);
            vc.unwrap().look(&m, &q, &p).unwrap()
        };
        let reference = look(ScreenPrecision::F32);
        for screen in [ScreenPrecision::Bf16, ScreenPrecision::Int8] {
            let r = look(screen);
            assert!((r.loss - reference.loss).abs() < 1e-6 * reference.loss.abs().max(1.0), "{screen:?}: {r:?}");
        }
    }
}
