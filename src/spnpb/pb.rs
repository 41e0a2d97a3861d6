//! The online PB updater: W frozen, only p changes, from the last N_max samples.
//!
//! This is the procedure: the ring buffer, the momentum-SGD steps on p, the bound, the
//! acceptance and evidence rules. The loss and its gradient with respect to p come from a
//! [`fast::PbPass`] chosen when the updater is made (`precision`, what the CPU has): a
//! hand-written backward pass over detached weight copies ([`super::net::Frozen`]), so W
//! takes part in no autograd graph and its gradients are never computed, let alone
//! applied. Losses the rules compare are always the fp32 reference's.

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use super::{fast, Spnpb, SpnpbError};
use crate::store::{Sample, N_TAU, N_U};

/// Settings of the online PB update. Paper: N_max = 200, N_thre = 100, 3 epochs, momentum
/// SGD; it gives neither the learning rate nor the momentum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PbConfig {
    /// Ring-buffer size N_max: older samples are dropped. Default 200.
    pub n_max: usize,
    /// Updates run once the buffer holds more than N_thre samples. Default 100.
    pub n_thre: usize,
    /// Gradient steps per update, each over the whole buffer. Default 3.
    pub epochs: usize,
    /// SGD learning rate on p (loss = mean NLL over samples and sensor dimensions).
    /// Default 0.05, our choice: the largest of {0.05, 0.1, 0.2, 0.5} with which updates
    /// from p = 0 on every training trial's own samples stay steady and end at that trial's
    /// p_k, for the models of both simulated experiments (`examples/pb_landscape.rs`; at 0.5
    /// the advanced model's p jumps about and 7 of 8 trials end elsewhere).
    pub learning_rate: f64,
    /// Momentum (PyTorch semantics: `b ← μ·b + g`, `p ← p − lr·b`), kept across updates
    /// and cleared by a reset. Default 0.9.
    pub momentum: f64,
    /// How far p may go beyond the trained p_k, per dimension, as a fraction of their
    /// spread (at least 0.1): after each step p is projected into
    /// `[min_k p_k − m·spread, max_k p_k + m·spread]` and the momentum of a clamped
    /// dimension is cleared. Not in the paper: outside the trained PB the network only
    /// extrapolates, and in a new room the gradient can keep pushing p outward without end
    /// (measured in the advanced experiment without the bound: p reached (−53, +52) while
    /// every trained |p_k| < 0.6). Default 0.5; `inf` disables it.
    pub bound_margin: f64,
    /// Largest gradient norm a step uses (a longer gradient is scaled down to it). Not in
    /// the paper: the NLL's gradient in p grows as the learned variances shrink, and on a
    /// model that fits its data tightly the first steps from p = 0 overshoot into a wrong
    /// basin (measured on the two-trial synthetic model of `tests/model/spnpb_core.rs`: without
    /// the clip p ended 0.84 from its trial's p_k, with it 0.04). Default 1; `inf`
    /// disables it.
    pub max_grad_norm: f64,
    /// How many trajectory points are kept (oldest dropped). Default 10000.
    pub max_trajectory: usize,
    /// Precision of the matrix products. Default `bf16`: on CPUs with AMX it is several
    /// times faster, and its gradient agrees with fp32 to within a few per mille
    /// (`tests::bf16_gradient_is_close_to_f32`). CPUs without native bf16 (AVX2-only x86_64,
    /// aarch64) run the fp32 reference whatever this says.
    pub precision: PbPrecision,
    /// Threads of the bf16 update: the buffer's rows are split between them (each thread
    /// runs single-threaded products on its share). Default 2, the reference machine's
    /// cores; with fewer than ~100 buffered rows one thread does all.
    pub threads: usize,
    /// Most samples the buffer keeps of one pose (commanded u within
    /// `pose_tolerance_deg` on every joint); a further one replaces the oldest of them.
    /// Not in the paper, whose random motion never rests: a daemon's arm rests at a view
    /// for minutes, and without a cap its one view would fill the buffer and pull p to
    /// whatever explains that view best. Default 3, the most the training collection
    /// takes per pose (1–3); 0 = no cap (the paper's ring buffer).
    pub max_per_pose: usize,
    /// Two commanded poses closer than this on every joint count as one, degrees.
    /// Default 0.5.
    pub pose_tolerance_deg: f64,
    /// Updates run only while the buffer spans at least this many distinct poses (and
    /// holds more than N_thre samples). Default 30: N_thre = 100 samples at the cap of 3.
    pub min_poses: usize,
    /// Keep an update's new p only when it lowers the loss over the buffer; otherwise p
    /// stays and the momentum is cleared. Not in the paper. Default true.
    pub accept_only_lower: bool,
    /// Evidence for another state: when the newest `evidence_window` samples (from at
    /// least `evidence_poses` poses) are explained better by a trained p_k than by the
    /// present p, by more than `evidence_margin` (mean NLL per sensor value, nats), p
    /// jumps to that p_k and the samples older than the window are dropped (they describe
    /// the room as it was). This is also how p is found at a start without a stored p.
    /// Not in the paper. Default 24; 0 turns it off.
    pub evidence_window: usize,
    /// Distinct poses the evidence window must span. Default 6.
    pub evidence_poses: usize,
    /// See `evidence_window`. Chosen on the training trials (`examples/pb_evidence.rs`).
    pub evidence_margin: f64,
}

impl Default for PbConfig {
    fn default() -> Self {
        PbConfig {
            n_max: 200,
            n_thre: 100,
            epochs: 3,
            learning_rate: 0.05,
            momentum: 0.9,
            bound_margin: 0.5,
            max_grad_norm: 1.0,
            max_trajectory: 10_000,
            precision: PbPrecision::Bf16,
            threads: 2,
            max_per_pose: 3,
            pose_tolerance_deg: 0.5,
            min_poses: 30,
            accept_only_lower: true,
            evidence_window: 24,
            evidence_poses: 6,
            evidence_margin: 0.02,
        }
    }
}

impl PbConfig {
    /// The paper's update as `gaze eval` runs it: a plain ring buffer, every step taken, no
    /// jumps between trained states (the guards of [`PbConfig::default`] for the daemon's
    /// resting arm are off).
    pub fn paper(self) -> PbConfig {
        PbConfig { max_per_pose: 0, min_poses: 0, accept_only_lower: false, evidence_window: 0, ..self }
    }
}

impl PbConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<(), SpnpbError> {
        let bad = |m: &str| Err(SpnpbError::Config(m.to_string()));
        if self.n_max == 0 || self.n_thre >= self.n_max {
            return bad("pb: need 0 ≤ n_thre < n_max and n_max ≥ 1");
        }
        if self.epochs == 0 {
            return bad("pb: epochs must be at least 1");
        }
        if self.max_grad_norm.is_nan() || self.max_grad_norm <= 0.0 {
            return bad("pb: max_grad_norm must be positive (inf disables the clip)");
        }
        if self.bound_margin.is_nan() || self.bound_margin < 0.0 {
            return bad("pb: bound_margin must be ≥ 0 (inf disables the bound)");
        }
        if !(1..=8).contains(&self.threads) {
            return bad("pb: threads must be within 1–8");
        }
        if !(self.learning_rate > 0.0 && (0.0..1.0).contains(&self.momentum)) {
            return bad("pb: learning_rate must be positive and momentum in [0, 1)");
        }
        if !(self.pose_tolerance_deg >= 0.0 && self.pose_tolerance_deg.is_finite()) {
            return bad("pb: pose_tolerance_deg must be a finite number ≥ 0");
        }
        if self.evidence_window > self.n_max {
            return bad("pb: evidence_window must be at most n_max");
        }
        if self.evidence_margin.is_nan() || self.evidence_margin < 0.0 {
            return bad("pb: evidence_margin must be ≥ 0 (inf turns the evidence rule off)");
        }
        Ok(())
    }
}

/// Why a trajectory point was recorded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PbEvent {
    Update,
    Reset,
    /// p jumped to a trained p_k on the evidence of the newest samples.
    Evidence,
}

/// p at one moment.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PbPoint {
    /// Timestamp of the newest buffered sample at that moment (the collector's clock).
    pub t: f64,
    pub p: Vec<f32>,
    pub event: PbEvent,
}

/// What one update did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UpdateReport {
    pub t: f64,
    /// p after the update.
    pub p: Vec<f32>,
    /// Loss at the first and at the last epoch (before its step), as the pass computes it;
    /// with `accept_only_lower` the first is the fp32 reference's, the one the rule
    /// compares with `loss_after`.
    pub loss_first: f64,
    pub loss_last: f64,
    /// Samples in the batch.
    pub n_data: usize,
    /// Whether the step was kept (see `accept_only_lower`); p is unchanged when not.
    pub accepted: bool,
    /// Loss over the buffer at the p the update ended with (NaN when not evaluated).
    pub loss_after: f64,
    pub elapsed: Duration,
}

/// A jump of p to a trained p_k on the evidence of the newest samples.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvidenceReport {
    pub t: f64,
    /// The training trial whose p_k explains the newest samples best.
    pub trial: String,
    pub p: Vec<f32>,
    /// Mean NLL of the window at the previous p and at the chosen p_k.
    pub loss_before: f64,
    pub loss_after: f64,
    /// Samples in the window; older ones were dropped from the buffer.
    pub window: usize,
}

/// What [`PbUpdater::observe`] did with a sample.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Observed {
    pub evidence: Option<EvidenceReport>,
    pub update: Option<UpdateReport>,
}

/// One buffered sample's bookkeeping: its commanded u (deg) and its age.
#[derive(Debug, Clone, Copy)]
struct RowMeta {
    u: [f32; N_U],
    seq: u64,
    t: f64,
}

/// The online PB updater for one model.
pub struct PbUpdater {
    cfg: PbConfig,
    model_id: u64,
    n_s: usize,
    u_buf: Tensor,
    s_buf: Tensor,
    /// Per buffered row (rows `0..len` are filled, in no particular order).
    rows: Vec<RowMeta>,
    len: usize,
    next_seq: u64,
    p: Vec<f32>,
    velocity: Vec<f32>,
    last_t: f64,
    trajectory: std::collections::VecDeque<PbPoint>,
    /// The fp32 reference pass: the losses the acceptance and evidence rules compare.
    exact: Box<dyn fast::PbPass>,
    /// The pass the update steps with (the reference itself for `precision = f32`).
    pass: Box<dyn fast::PbPass>,
    /// Per dimension of p, the box of `bound_margin`.
    bounds: Vec<(f32, f32)>,
}

impl PbUpdater {
    /// An updater with p = 0 and an empty buffer. Fails for a model without PB.
    pub fn new(model: &Spnpb, cfg: PbConfig) -> Result<PbUpdater, SpnpbError> {
        Self::with_backend(model, cfg, fast::Backend::detect())
    }

    /// [`PbUpdater::new`] with the pass's code chosen by the caller (tests run every
    /// backend on every machine).
    pub fn with_backend(model: &Spnpb, cfg: PbConfig, backend: fast::Backend) -> Result<PbUpdater, SpnpbError> {
        cfg.validate()?;
        if !model.net_config().parametric_bias {
            return Err(SpnpbError::NoParametricBias("the PB updater"));
        }
        let n_s = model.n_s();
        let n_p = model.n_p() as i64;
        // The fp32 pass that judges losses: on the kernels where this CPU has them (then the
        // same arithmetic as an fp32 update's own pass), libtorch's products elsewhere.
        let exact = fast::pb_pass(model, PbPrecision::F32, cfg.n_max, cfg.threads, backend);
        let pass = fast::pb_pass(model, cfg.precision, cfg.n_max, cfg.threads, backend);
        let table = &model.pb_table().values;
        let bounds = (0..n_p as usize)
            .map(|d| {
                let (lo, hi) =
                    table.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), p| (a.min(p[d]), b.max(p[d])));
                if !(lo.is_finite() && hi.is_finite()) || cfg.bound_margin.is_infinite() {
                    return (f32::NEG_INFINITY, f32::INFINITY);
                }
                let m = (cfg.bound_margin * f64::from(hi - lo).max(0.1)) as f32;
                (lo - m, hi + m)
            })
            .collect();
        Ok(PbUpdater {
            exact,
            pass,
            bounds,
            u_buf: Tensor::zeros([cfg.n_max as i64, N_U as i64], (Kind::Float, tch::Device::Cpu)),
            s_buf: Tensor::zeros([cfg.n_max as i64, n_s as i64], (Kind::Float, tch::Device::Cpu)),
            cfg,
            model_id: model.id(),
            n_s,
            rows: Vec::new(),
            len: 0,
            next_seq: 0,
            p: vec![0.0; n_p as usize],
            velocity: vec![0.0; n_p as usize],
            last_t: f64::NAN,
            trajectory: Default::default(),
        })
    }

    fn check_model(&self, model: &Spnpb) -> Result<(), SpnpbError> {
        if model.id() != self.model_id {
            return Err(SpnpbError::Input("this PB updater was built for another model; build a new one".into()));
        }
        Ok(())
    }

    pub fn config(&self) -> &PbConfig {
        &self.cfg
    }
    /// Which implementation of the pass the update steps with (`torch_f32`,
    /// `lanes_bf16_torch`, `lanes_bf16_amx`): chosen from `precision` and the CPU.
    pub fn implementation(&self) -> &'static str {
        self.pass.name()
    }
    /// Samples in the buffer.
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Whether the buffer holds enough samples (more than N_thre, from at least
    /// `min_poses` poses) to update.
    pub fn ready(&self) -> bool {
        self.len > self.cfg.n_thre && (self.cfg.min_poses == 0 || self.distinct_poses() >= self.cfg.min_poses)
    }

    fn same_pose(&self, a: &[f32; N_U], b: &[f32; N_U]) -> bool {
        let tol = self.cfg.pose_tolerance_deg as f32;
        a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
    }

    /// Distinct commanded poses among the rows `rows` (greedy clustering at the pose
    /// tolerance).
    fn distinct_among(&self, rows: impl Iterator<Item = usize>) -> usize {
        let mut seen: Vec<[f32; N_U]> = Vec::new();
        for r in rows {
            let u = self.rows[r].u;
            if !seen.iter().any(|s| self.same_pose(s, &u)) {
                seen.push(u);
            }
        }
        seen.len()
    }

    /// Distinct commanded poses in the buffer.
    pub fn distinct_poses(&self) -> usize {
        self.distinct_among(0..self.len)
    }
    /// The current p.
    pub fn p(&self) -> Vec<f32> {
        self.p.clone()
    }
    /// p after every update and reset, oldest first.
    pub fn trajectory(&self) -> impl ExactSizeIterator<Item = &PbPoint> {
        self.trajectory.iter()
    }

    fn record(&mut self, event: PbEvent) {
        if self.trajectory.len() >= self.cfg.max_trajectory.max(1) {
            self.trajectory.pop_front();
        }
        let p = self.p();
        self.trajectory.push_back(PbPoint { t: self.last_t, p, event });
    }

    /// Adds a sample to the ring buffer (dropping the oldest beyond N_max).
    pub fn push(&mut self, model: &Spnpb, s: &Sample) -> Result<(), SpnpbError> {
        self.check_model(model)?;
        if s.v.len() + N_TAU != self.n_s {
            return Err(SpnpbError::Input(format!(
                "sample embedding has {} values, the model expects {}",
                s.v.len(),
                self.n_s - N_TAU
            )));
        }
        let n = model.normalization();
        let u: Vec<f32> = s.u.iter().zip(n.u_mean.iter().zip(&n.u_std)).map(|(x, (m, d))| (x - m) / d).collect();
        let sv: Vec<f32> =
            s.v.iter().chain(&s.tau).zip(n.s_mean.iter().zip(&n.s_std)).map(|(x, (m, d))| (x - m) / d).collect();
        if u.iter().chain(&sv).any(|x| !x.is_finite()) {
            return Err(SpnpbError::Input("sample has a non-finite value".into()));
        }
        let meta = RowMeta { u: s.u, seq: self.next_seq, t: s.t };
        self.next_seq += 1;
        let oldest = |rows: &mut dyn Iterator<Item = usize>| rows.min_by_key(|&r| self.rows[r].seq);
        let same: Vec<usize> = if self.cfg.max_per_pose > 0 {
            (0..self.len).filter(|&r| self.same_pose(&self.rows[r].u, &s.u)).collect()
        } else {
            Vec::new()
        };
        let row = if self.cfg.max_per_pose > 0 && same.len() >= self.cfg.max_per_pose {
            oldest(&mut same.into_iter()).expect("a row of this pose")
        } else if self.len < self.cfg.n_max {
            self.len += 1;
            self.rows.push(meta);
            self.len - 1
        } else {
            oldest(&mut (0..self.len)).expect("a full buffer")
        };
        self.rows[row] = meta;
        self.u_buf.get(row as i64).copy_(&Tensor::from_slice(&u));
        self.s_buf.get(row as i64).copy_(&Tensor::from_slice(&sv));
        self.last_t = s.t;
        Ok(())
    }

    /// Empties the buffer (p is kept).
    pub fn clear_buffer(&mut self) {
        self.len = 0;
        self.rows.clear();
    }

    /// Keeps only the rows `keep` (indices into the filled rows), moving them to the front.
    fn retain_rows(&mut self, keep: &[usize]) {
        let _g = tch::no_grad_guard();
        let idx = Tensor::from_slice(&keep.iter().map(|&r| r as i64).collect::<Vec<_>>());
        let (u, s) = (self.u_buf.index_select(0, &idx), self.s_buf.index_select(0, &idx));
        let n = keep.len() as i64;
        self.u_buf.narrow(0, 0, n).copy_(&u);
        self.s_buf.narrow(0, 0, n).copy_(&s);
        self.rows = keep.iter().map(|&r| self.rows[r]).collect();
        self.len = keep.len();
    }

    /// Mean NLL (or MSE) of the buffered rows `rows` at `p`, in fp32.
    fn loss_of_rows(&self, model: &Spnpb, rows: &[usize], p: &[f32]) -> f64 {
        let _g = tch::no_grad_guard();
        let idx = Tensor::from_slice(&rows.iter().map(|&r| r as i64).collect::<Vec<_>>());
        let (u, s) = (self.u_buf.index_select(0, &idx), self.s_buf.index_select(0, &idx));
        self.exact.fp32_loss(model, &u, &s, p).expect("an fp32 pass")
    }

    /// Mean NLL (or MSE) of the whole buffer at `p`, in fp32 (the loss the update lowers).
    pub fn loss_at(&self, model: &Spnpb, p: &[f32]) -> Result<f64, SpnpbError> {
        self.check_model(model)?;
        model.check_p(p)?;
        if self.len == 0 {
            return Err(SpnpbError::Input("the buffer is empty".into()));
        }
        Ok(self.loss_of_rows(model, &(0..self.len).collect::<Vec<_>>(), p))
    }

    /// Mean NLL (or MSE) of `samples` at `p`, in fp32, as [`PbUpdater::loss_at`] gives it
    /// for a buffer holding exactly these samples (every one counts, none is dropped as a
    /// repeat of its pose).
    pub fn loss_of_samples(model: &Spnpb, cfg: &PbConfig, samples: &[Sample], p: &[f32]) -> Result<f64, SpnpbError> {
        if samples.is_empty() {
            return Err(SpnpbError::Input("no samples".into()));
        }
        let cfg = PbConfig {
            n_max: samples.len(),
            n_thre: 0,
            max_per_pose: 0,
            evidence_window: 0,
            min_poses: 0,
            ..cfg.clone()
        };
        let mut u = PbUpdater::with_backend(model, cfg, fast::Backend::Reference)?;
        for s in samples {
            u.push(model, s)?;
        }
        u.loss_at(model, p)
    }

    /// The newest `n` rows, newest first.
    fn newest_rows(&self, n: usize) -> Vec<usize> {
        let mut r: Vec<usize> = (0..self.len).collect();
        r.sort_by_key(|&i| std::cmp::Reverse(self.rows[i].seq));
        r.truncate(n);
        r
    }

    /// The trained p_k that explains the buffered rows `rows` best: (trial, p_k, loss).
    fn best_trained(&self, model: &Spnpb, rows: &[usize]) -> Option<(String, Vec<f32>, f64)> {
        let t = model.pb_table();
        t.names
            .iter()
            .zip(&t.values)
            .filter(|(_, v)| v.len() == self.p.len())
            .map(|(n, v)| (n.clone(), v.clone(), self.loss_of_rows(model, rows, v)))
            .min_by(|a, b| a.2.total_cmp(&b.2))
    }

    /// The evidence rule (see `PbConfig::evidence_window`): jumps p to the trained p_k
    /// that explains the newest samples clearly better than p does.
    pub fn check_evidence(&mut self, model: &Spnpb) -> Result<Option<EvidenceReport>, SpnpbError> {
        self.check_model(model)?;
        let m = self.cfg.evidence_window;
        if m == 0 || self.len < m || !self.cfg.evidence_margin.is_finite() {
            return Ok(None);
        }
        let window = self.newest_rows(m);
        if self.distinct_among(window.iter().copied()) < self.cfg.evidence_poses {
            return Ok(None);
        }
        let here = self.loss_of_rows(model, &window, &self.p);
        let Some((trial, pk, best)) = self.best_trained(model, &window) else { return Ok(None) };
        // NaN losses never count as evidence.
        if best.partial_cmp(&(here - self.cfg.evidence_margin)) != Some(std::cmp::Ordering::Less) {
            return Ok(None);
        }
        self.retain_rows(&window);
        self.p = pk.clone();
        self.velocity.fill(0.0);
        self.record(PbEvent::Evidence);
        Ok(Some(EvidenceReport { t: self.last_t, trial, p: pk, loss_before: here, loss_after: best, window: m }))
    }

    /// The trained p_k ranked by how well they explain the newest `n` samples (best
    /// first): (trial, p_k, mean NLL).
    pub fn rank_trained(&self, model: &Spnpb, n: usize) -> Result<Vec<(String, Vec<f32>, f64)>, SpnpbError> {
        self.check_model(model)?;
        let rows = self.newest_rows(n);
        if rows.is_empty() {
            return Ok(Vec::new());
        }
        let t = model.pb_table();
        let mut r: Vec<(String, Vec<f32>, f64)> = t
            .names
            .iter()
            .zip(&t.values)
            .filter(|(_, v)| v.len() == self.p.len())
            .map(|(n, v)| (n.clone(), v.clone(), self.loss_of_rows(model, &rows, v)))
            .collect();
        r.sort_by(|a, b| a.2.total_cmp(&b.2));
        Ok(r)
    }

    /// Mean NLL of the newest `n` samples at the present p.
    pub fn recent_loss(&self, model: &Spnpb, n: usize) -> Result<f64, SpnpbError> {
        self.check_model(model)?;
        let rows = self.newest_rows(n);
        if rows.is_empty() {
            return Err(SpnpbError::Input("the buffer is empty".into()));
        }
        Ok(self.loss_of_rows(model, &rows, &self.p))
    }

    /// Sets p to trial `trial`'s p_k on outside evidence (a view planned under it showed
    /// what was asked for) and drops the samples older than `since_t`, which describe the
    /// room as it was.
    pub fn adopt_trained(&mut self, model: &Spnpb, trial: &str, since_t: f64) -> Result<Vec<f32>, SpnpbError> {
        self.check_model(model)?;
        let pk = model.pb_table().get(trial).ok_or_else(|| SpnpbError::NoSuchTrial(trial.to_string()))?.to_vec();
        let keep: Vec<usize> = (0..self.len).filter(|&r| self.rows[r].t >= since_t).collect();
        self.retain_rows(&keep);
        self.p = pk.clone();
        self.velocity.fill(0.0);
        self.record(PbEvent::Evidence);
        Ok(pk)
    }

    /// Sets p to the trained p_k that explains the whole buffer best, whatever the margin:
    /// the estimate of p at a start with none stored, from a short exploration. `None`
    /// with an empty buffer.
    pub fn adopt_best_trained(&mut self, model: &Spnpb) -> Result<Option<EvidenceReport>, SpnpbError> {
        self.check_model(model)?;
        if self.len == 0 {
            return Ok(None);
        }
        let rows: Vec<usize> = (0..self.len).collect();
        let here = self.loss_of_rows(model, &rows, &self.p);
        let Some((trial, pk, best)) = self.best_trained(model, &rows) else { return Ok(None) };
        if best < here {
            self.p = pk.clone();
            self.velocity.fill(0.0);
            self.record(PbEvent::Evidence);
        }
        Ok(Some(EvidenceReport {
            t: self.last_t,
            trial,
            p: self.p.clone(),
            loss_before: here,
            loss_after: best,
            window: self.len,
        }))
    }

    /// Buffers a sample, applies the evidence rule, and updates p when the buffer is
    /// ready: the daemon's online step.
    pub fn observe(&mut self, model: &Spnpb, s: &Sample) -> Result<Observed, SpnpbError> {
        self.push(model, s)?;
        let evidence = self.check_evidence(model)?;
        let update = self.update(model)?;
        Ok(Observed { evidence, update })
    }

    /// Sets p to 0 and clears the momentum.
    pub fn reset_zero(&mut self) {
        self.p.fill(0.0);
        self.velocity.fill(0.0);
        self.record(PbEvent::Reset);
    }

    /// Sets p to the learned p_k of a training trial and clears the momentum.
    pub fn reset_to_trial(&mut self, model: &Spnpb, trial: &str) -> Result<(), SpnpbError> {
        self.check_model(model)?;
        let pk = model.pb_table().get(trial).ok_or_else(|| SpnpbError::NoSuchTrial(trial.to_string()))?;
        self.p = pk.to_vec();
        self.velocity.fill(0.0);
        self.record(PbEvent::Reset);
        Ok(())
    }

    /// Sets p to any value and clears the momentum.
    pub fn set_p(&mut self, model: &Spnpb, p: &[f32]) -> Result<(), SpnpbError> {
        self.check_model(model)?;
        model.check_p(p)?;
        self.p = p.to_vec();
        self.velocity.fill(0.0);
        self.record(PbEvent::Reset);
        Ok(())
    }

    /// Runs one update (batch = the whole buffer, `epochs` momentum-SGD steps on p) if the
    /// buffer holds more than N_thre samples; `Ok(None)` otherwise.
    pub fn update(&mut self, model: &Spnpb) -> Result<Option<UpdateReport>, SpnpbError> {
        self.check_model(model)?;
        if !self.ready() {
            return Ok(None);
        }
        let start = Instant::now();
        let _g = tch::no_grad_guard();
        let n = self.len as i64;
        let u = self.u_buf.narrow(0, 0, n);
        let s = self.s_buf.narrow(0, 0, n);
        let (mut first, mut last) = (f64::NAN, f64::NAN);
        let before = self.p.clone();
        let pass = &mut self.pass;
        let mut loss_and_grad = |p: &[f32]| pass.loss_and_grad(model, &u, &s, p);
        for e in 0..self.cfg.epochs {
            let (loss, g) = loss_and_grad(&self.p);
            if e == 0 {
                first = loss;
            }
            last = loss;
            // b ← μ·b + g;  p ← p − lr·b
            let norm = g.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
            let scale = if norm > self.cfg.max_grad_norm { (self.cfg.max_grad_norm / norm) as f32 } else { 1.0 };
            let g: Vec<f32> = g.iter().map(|x| x * scale).collect();
            for (((p, b), g), (lo, hi)) in self.p.iter_mut().zip(&mut self.velocity).zip(&g).zip(&self.bounds) {
                *b = self.cfg.momentum as f32 * *b + g;
                *p -= self.cfg.learning_rate as f32 * *b;
                if *p < *lo || *p > *hi {
                    *p = p.clamp(*lo, *hi);
                    *b = 0.0;
                }
            }
        }
        if !self.p.iter().all(|x| x.is_finite()) {
            return Err(SpnpbError::Input("the PB update diverged (p is not finite); lower pb.learning_rate".into()));
        }
        let (mut accepted, mut loss_after) = (true, f64::NAN);
        if self.cfg.accept_only_lower {
            // Judged on fp32 losses, whatever the pass: the bf16 pass's loss is off by up to
            // ~1e-2 near a minimum (examples/pb_recovery.rs), as much as a converged
            // update's gain, so the decision would depend on the CPU. Where the update's pass
            // is the judging pass itself, its first loss is the one at `before`.
            if self.pass.name() != self.exact.name() {
                first = self.exact.fp32_loss(model, &u, &s, &before).expect("an fp32 pass");
            }
            loss_after = self.exact.fp32_loss(model, &u, &s, &self.p).expect("an fp32 pass");
            if loss_after.partial_cmp(&first) != Some(std::cmp::Ordering::Less) {
                accepted = false;
                loss_after = first;
                self.p = before;
                self.velocity.fill(0.0);
            }
        }
        if accepted {
            self.record(PbEvent::Update);
        }
        Ok(Some(UpdateReport {
            t: self.last_t,
            p: self.p(),
            loss_first: first,
            loss_last: last,
            n_data: self.len,
            accepted,
            loss_after,
            elapsed: start.elapsed(),
        }))
    }
}

/// Precision of the PB update's matrix products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PbPrecision {
    /// fp32 throughout.
    F32,
    /// bf16 inputs to the matrix products (fp32 accumulation, AMX where the CPU has it);
    /// activations, loss and gradient arithmetic stay fp32.
    Bf16,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spnpb::synthetic::SyntheticWorld;
    use crate::spnpb::{train, TrainConfig};

    fn two_trial_model(c: f32, n: usize, seed: u64) -> (SyntheticWorld, crate::store::Dataset, Spnpb) {
        tch::set_num_threads(1);
        let world = SyntheticWorld::new(64);
        let data = world.dataset(&[("a", -c), ("b", c)], n, seed);
        let cfg = TrainConfig { max_epochs: 10, val_fraction: 0.0, ..TrainConfig::default() };
        let m = train(&data, &cfg, |_| {}).unwrap().model;
        (world, data, m)
    }

    /// Splitting the buffer's rows over lanes (threads) changes only the order of sums
    /// (and the blocking of the products): loss and p agree with one lane's.
    #[test]
    fn lanes_agree_with_one_lane() {
        let (_, data, m) = two_trial_model(1.0, 300, 5);
        let mut ups: Vec<PbUpdater> = [1, 2, 3]
            .iter()
            .map(|&threads| {
                let cfg = PbConfig { threads, ..PbConfig::default() };
                PbUpdater::with_backend(&m, cfg, fast::Backend::Portable).unwrap()
            })
            .collect();
        for s in &data.trials[1].samples[..200] {
            ups.iter_mut().for_each(|u| u.push(&m, s).unwrap());
        }
        let reports: Vec<UpdateReport> = ups.iter_mut().map(|u| u.update(&m).unwrap().unwrap()).collect();
        for r in &reports[1..] {
            assert!((r.loss_first - reports[0].loss_first).abs() < 1e-6 * reports[0].loss_first.abs().max(1.0));
            for (a, b) in r.p.iter().zip(&reports[0].p) {
                assert!((a - b).abs() <= 1e-4 * b.abs().max(1e-3), "{:?} vs {:?}", r.p, reports[0].p);
            }
        }
        assert!(reports[0].p.iter().any(|x| *x != 0.0), "the update moved p");
    }

    /// The bf16 update and the fp32 reference update take nearly the same step.
    #[test]
    fn bf16_update_steps_like_the_f32_update() {
        let (_, data, m) = two_trial_model(1.0, 300, 5);
        let mut ups: Vec<PbUpdater> = [PbPrecision::F32, PbPrecision::Bf16]
            .iter()
            .map(|&precision| {
                // The pass's own losses (the acceptance rule's are the fp32 reference's).
                let cfg = PbConfig { precision, accept_only_lower: false, ..PbConfig::default() };
                PbUpdater::with_backend(&m, cfg, fast::Backend::Portable).unwrap()
            })
            .collect();
        for s in &data.trials[1].samples[..200] {
            ups.iter_mut().for_each(|u| u.push(&m, s).unwrap());
        }
        let r: Vec<UpdateReport> = ups.iter_mut().map(|u| u.update(&m).unwrap().unwrap()).collect();
        assert!((r[0].loss_first - r[1].loss_first).abs() < 5e-3 * r[0].loss_first.abs().max(1.0));
        let step = r[0].p.iter().map(|x| x * x).sum::<f32>().sqrt();
        let diff = r[0].p.iter().zip(&r[1].p).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
        assert!(step > 0.0 && diff < 0.05 * step, "f32 {:?} vs bf16 {:?}", r[0].p, r[1].p);
    }

    /// The acceptance rule judges a bf16 update's step on the fp32 reference's losses, so
    /// that whether a step is kept does not depend on the CPU.
    #[test]
    fn the_acceptance_rule_compares_fp32_losses_on_every_backend() {
        let (_, data, m) = two_trial_model(1.0, 300, 5);
        for backend in fast::Backend::runnable() {
            let mut up = PbUpdater::with_backend(&m, PbConfig::default(), backend).unwrap();
            up.set_p(&m, m.pb_table().get("a").unwrap()).unwrap();
            for s in &data.trials[1].samples[..200] {
                up.push(&m, s).unwrap();
            }
            let before = up.p();
            let r = up.update(&m).unwrap().unwrap();
            assert_eq!(r.loss_first, up.loss_at(&m, &before).unwrap(), "{backend:?}");
            assert_eq!(r.loss_after, up.loss_at(&m, &up.p()).unwrap(), "{backend:?}");
            assert!(r.accepted && r.loss_after < r.loss_first, "{backend:?}: {r:?}");
        }
    }

    /// However hard the data pushes, p stays in the box around the trained p_k.
    #[test]
    fn p_stays_within_the_bound() {
        let (world, _, m) = two_trial_model(0.5, 200, 6);
        let pb = PbConfig { learning_rate: 50.0, bound_margin: 0.5, ..PbConfig::default() };
        let mut up = PbUpdater::new(&m, pb).unwrap();
        let far = world.dataset(&[("far", 8.0)], 300, 7);
        let t = m.pb_table();
        for s in &far.trials[0].samples {
            up.push(&m, s).unwrap();
            if let Some(r) = up.update(&m).unwrap() {
                for (d, x) in r.p.iter().enumerate() {
                    let (lo, hi) = (t.values[0][d].min(t.values[1][d]), t.values[0][d].max(t.values[1][d]));
                    let m = 0.5 * (hi - lo).max(0.1) + 1e-6;
                    assert!(*x >= lo - m && *x <= hi + m, "p {:?} left the box of {:?}", r.p, t.values);
                }
            }
        }
    }
}
