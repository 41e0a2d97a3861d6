//! The online PB updater: W frozen, only p changes, from the last N_max samples.
//!
//! The forward and backward passes are written out by hand over detached weight copies
//! ([`super::net::Frozen`]): W takes part in no autograd graph, so its gradients are never
//! computed, let alone applied; the backward pass stops at the p part of the first layer.

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use super::net::LN_2PI;
use super::{Spnpb, SpnpbError};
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
    /// basin (measured on the two-trial synthetic model of `tests/spnpb_core.rs`: without
    /// the clip p ended 0.84 from its trial's p_k, with it 0.04). Default 1; `inf`
    /// disables it.
    pub max_grad_norm: f64,
    /// How many trajectory points are kept (oldest dropped). Default 10000.
    pub max_trajectory: usize,
    /// Precision of the matrix products. Default `bf16`: on CPUs with AMX it is several
    /// times faster, and its gradient agrees with fp32 to within a few per mille
    /// (`tests::bf16_gradient_is_close_to_f32`); use `f32` on CPUs without bf16 support.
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
    /// Loss at the first and at the last epoch (before its step).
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
    weights: PassWeights,
    fused: Option<FusedBf16>,
    /// Per dimension of p, the box of `bound_margin`.
    bounds: Vec<(f32, f32)>,
}

impl PbUpdater {
    /// An updater with p = 0 and an empty buffer. Fails for a model without PB.
    pub fn new(model: &Spnpb, cfg: PbConfig) -> Result<PbUpdater, SpnpbError> {
        cfg.validate()?;
        if !model.net_config().parametric_bias {
            return Err(SpnpbError::NoParametricBias("the PB updater"));
        }
        let n_s = model.n_s();
        let n_p = model.n_p() as i64;
        let weights = PassWeights::new(model, PbPrecision::F32);
        let fused = (cfg.precision == PbPrecision::Bf16)
            .then(|| FusedBf16::new(model, cfg.n_max, cfg.threads, amx_available()));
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
            weights,
            fused,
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
        loss_and_grad_p(model, &self.weights, &u, &s, &Tensor::from_slice(p)).0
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
        let mut loss_and_grad = |p: &[f32]| match &mut self.fused {
            Some(f) => f.loss_and_grad(model, &u, &s, p),
            None => {
                let (loss, g) = loss_and_grad_p(model, &self.weights, &u, &s, &Tensor::from_slice(p));
                (loss, Vec::try_from(&g).expect("float gradient"))
            }
        };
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
            loss_after = loss_and_grad(&self.p).0;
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

/// The weights one pass uses, in the matmul precision.
pub(crate) struct PassWeights {
    kind: Kind,
    hidden: Vec<(Tensor, Tensor)>,
    hidden_t: Vec<Tensor>,
    w_out: Tensor,
    b_out: Tensor,
    w_out_t: Tensor,
}

impl PassWeights {
    pub(crate) fn new(model: &Spnpb, precision: PbPrecision) -> Self {
        let fz = model.frozen();
        let kind = match precision {
            PbPrecision::F32 => Kind::Float,
            PbPrecision::Bf16 => Kind::BFloat16,
        };
        let cv = |t: &Tensor| if kind == Kind::Float { t.shallow_clone() } else { t.to_kind(kind).contiguous() };
        PassWeights {
            kind,
            hidden: fz.hidden.iter().map(|(w, b)| (cv(w), b.shallow_clone())).collect(),
            hidden_t: fz.hidden_t.iter().map(cv).collect(),
            w_out: cv(&fz.w_out),
            b_out: fz.b_out.shallow_clone(),
            w_out_t: cv(&fz.w_out_t),
        }
    }

    /// `x @ w` with fp32 in and out, the product in this pass's precision.
    fn mm(&self, x: &Tensor, w: &Tensor) -> Tensor {
        if self.kind == Kind::Float {
            x.mm(w)
        } else {
            x.to_kind(self.kind).mm(w).to_kind(Kind::Float)
        }
    }
}

/// The bf16 update pass: bf16 matrix products into preallocated buffers, every
/// elementwise step fused into one pass (`kernels`); activations' derivatives and the loss
/// in fp32. Same maths as [`loss_and_grad_p`]. Each lane runs either on AMX tiles
/// (`pb_amx`, where the CPU has them) or through libtorch's products. The buffer's rows
/// are split into `lanes` that run on their own threads (the first on the caller's), each
/// with its own buffers and its own handles on the shared weights; their loss sums and
/// first-layer column sums are added up.
pub(crate) struct FusedBf16 {
    b1: Vec<f32>,
    /// First layer, p part, row-major [N_p, h1].
    w1p: Vec<f32>,
    /// The caller's lane.
    lane: AnyLane,
    /// The other lanes, each on a thread of its own that lives as long as this pass (a
    /// thread per call would pay libtorch's per-thread set-up every time: measured slower
    /// than one lane).
    workers: Vec<LaneWorker>,
    /// Rows per lane at most.
    lane_rows: usize,
}

/// One lane's job: row blocks of the caller's buffers, read-only, and the pass's constants.
struct LaneJob {
    u: (*const f32, usize),
    s: (*const f32, usize),
    b1p: Vec<f32>,
    ic: f32,
    loss: (f32, f32, bool),
}

// SAFETY: the pointers are row blocks of tensors the caller owns and does not write; the
// caller blocks until every lane has answered, so they outlive the job.
unsafe impl Send for LaneJob {}

struct LaneWorker {
    jobs: Option<std::sync::mpsc::Sender<LaneJob>>,
    results: std::sync::mpsc::Receiver<(f64, Vec<f64>)>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl LaneWorker {
    fn start(mut lane: AnyLane) -> LaneWorker {
        let (jtx, jrx) = std::sync::mpsc::channel::<LaneJob>();
        let (rtx, rrx) = std::sync::mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("gaze-pb-lane".into())
            .spawn(move || {
                // A new thread starts with libtorch's default thread count; the lanes are
                // the parallelism, so each multiplies on its own.
                tch::set_num_threads(1);
                let _g = tch::no_grad_guard();
                while let Some(job) = spin_recv(&jrx) {
                    // SAFETY: see `LaneJob`.
                    let (u, s) = unsafe {
                        (std::slice::from_raw_parts(job.u.0, job.u.1), std::slice::from_raw_parts(job.s.0, job.s.1))
                    };
                    if rtx.send(lane.pass(u, s, &job.b1p, job.ic, job.loss)).is_err() {
                        break;
                    }
                }
            })
            .expect("start a PB lane thread");
        LaneWorker { jobs: Some(jtx), results: rrx, thread: Some(thread) }
    }
}

/// Receives, spinning for a moment first: an update's epochs follow each other within
/// microseconds, and waking a sleeping thread costs more than that (measured on the
/// 2-core reference machine with libtorch lanes: 3.40 ms per update cycle with blocking
/// hand-offs, 3.07 ms with this spin).
fn spin_recv<T>(rx: &std::sync::mpsc::Receiver<T>) -> Option<T> {
    let start = std::time::Instant::now();
    while start.elapsed() < std::time::Duration::from_micros(200) {
        match rx.try_recv() {
            Ok(v) => return Some(v),
            Err(std::sync::mpsc::TryRecvError::Disconnected) => return None,
            Err(std::sync::mpsc::TryRecvError::Empty) => std::hint::spin_loop(),
        }
    }
    rx.recv().ok()
}

impl Drop for LaneWorker {
    fn drop(&mut self) {
        self.jobs.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Whether the PB update can run on AMX tiles here.
fn amx_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        super::kernels::amx::available()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One thread's share of the pass: on AMX tiles where the CPU has them, else through
/// libtorch's products.
enum AnyLane {
    Torch(Box<Lane>),
    #[cfg(target_arch = "x86_64")]
    Amx(Box<super::pb_amx::AmxLane>),
}

impl AnyLane {
    fn pass(&mut self, u: &[f32], s: &[f32], b1p: &[f32], ic: f32, loss: (f32, f32, bool)) -> (f64, Vec<f64>) {
        match self {
            AnyLane::Torch(l) => l.pass(u, s, b1p, ic, loss),
            #[cfg(target_arch = "x86_64")]
            AnyLane::Amx(l) => l.pass(u, s, b1p, ic, loss),
        }
    }
}

/// One thread's share of the pass through libtorch's products.
struct Lane {
    /// First layer, u part, row-major [N_u, h1].
    w1u: Vec<f32>,
    hidden: Vec<(Tensor, Vec<f32>)>,
    hidden_t: Vec<Tensor>,
    w_out: Tensor,
    b_out: Vec<f32>,
    w_out_t: Tensor,
    /// Per hidden layer (widths h1, h2, …): activations (bf16), 1 − t² (fp32), backward
    /// products and backward products × (1 − t²) (bf16).
    h: Vec<Tensor>,
    d: Vec<Vec<f32>>,
    gz: Vec<Tensor>,
    gb: Vec<Tensor>,
    /// Forward products of the hidden layers after the first, and of the output layer.
    z: Vec<Tensor>,
    out: Tensor,
    g_out: Tensor,
}

/// Rows below which a second lane costs more (thread start, a second set of small
/// products) than it saves.
const MIN_LANE_ROWS: usize = 48;

impl FusedBf16 {
    /// `use_amx`: run the lanes on AMX tiles (only where [`amx_available`]).
    fn new(model: &Spnpb, n_max: usize, threads: usize, use_amx: bool) -> Self {
        let use_amx = use_amx && cfg!(target_arch = "x86_64");
        let fz = model.frozen();
        let v = |t: &Tensor| Vec::<f32>::try_from(t.reshape([-1])).expect("float tensor");
        let lanes_n = threads.clamp(1, 8);
        let lane_rows = n_max.div_ceil(lanes_n);
        // The libtorch lanes' bf16 weights (hidden, their transposes, output and its
        // transpose), shared by those lanes; not needed on AMX.
        let bf16 = |t: &Tensor| t.to_kind(Kind::BFloat16).contiguous();
        let torch = (!use_amx).then(|| {
            let hidden: Vec<(Tensor, Vec<f32>)> = fz.hidden.iter().map(|(w, b)| (bf16(w), v(b))).collect();
            let hidden_t: Vec<Tensor> = fz.hidden_t.iter().map(bf16).collect();
            (hidden, hidden_t, bf16(&fz.w_out), bf16(&fz.w_out_t))
        });
        let widths: Vec<i64> =
            std::iter::once(fz.w1u.size()[1]).chain(fz.hidden.iter().map(|(w, _)| w.size()[1])).collect();
        let n = lane_rows as i64;
        let buf = |w: i64| Tensor::zeros([n, w], (Kind::BFloat16, tch::Device::Cpu));
        let n_out = fz.w_out.size()[1];
        #[cfg(target_arch = "x86_64")]
        let amx = use_amx.then(|| std::sync::Arc::new(super::pb_amx::AmxWeights::new(model)));
        let mut lanes = (0..lanes_n).map(|_| {
            #[cfg(target_arch = "x86_64")]
            if let Some(w) = &amx {
                return AnyLane::Amx(Box::new(super::pb_amx::AmxLane::new(w.clone(), lane_rows)));
            }
            let (hidden, hidden_t, w_out, w_out_t) = torch.as_ref().expect("libtorch weights when not on AMX");
            AnyLane::Torch(Box::new(Lane {
                w1u: v(&fz.w1u),
                hidden: hidden.iter().map(|(w, b)| (w.shallow_clone(), b.clone())).collect(),
                hidden_t: hidden_t.iter().map(Tensor::shallow_clone).collect(),
                w_out: w_out.shallow_clone(),
                b_out: v(&fz.b_out),
                w_out_t: w_out_t.shallow_clone(),
                h: widths.iter().map(|&w| buf(w)).collect(),
                d: widths.iter().map(|&w| vec![0.0; (n * w) as usize]).collect(),
                gz: widths.iter().map(|&w| buf(w)).collect(),
                gb: widths.iter().map(|&w| buf(w)).collect(),
                z: widths[1..].iter().map(|&w| buf(w)).collect(),
                out: buf(n_out),
                g_out: buf(n_out),
            }))
        });
        let lane = lanes.next().expect("one lane at least");
        let workers = lanes.map(LaneWorker::start).collect();
        FusedBf16 { b1: v(&fz.b1), w1p: v(fz.w1p.as_ref().expect("PB model")), lane, workers, lane_rows }
    }

    /// Loss and dL/dp for the first `u.size()[0]` rows (`u`, `s` normalized, fp32).
    fn loss_and_grad(&mut self, model: &Spnpb, u: &Tensor, s: &Tensor, p: &[f32]) -> (f64, Vec<f32>) {
        let cfg = model.net_config();
        let n = u.size()[0] as usize;
        let n_s = s.size()[1] as usize;
        let h1 = self.b1.len();
        let b1p: Vec<f32> = (0..h1)
            .map(|j| self.b1[j] + p.iter().enumerate().map(|(i, pi)| pi * self.w1p[i * h1 + j]).sum::<f32>())
            .collect();
        // SAFETY: `u` and `s` are contiguous fp32 CPU buffers only read while these live.
        let (uv, sv) = unsafe {
            (super::kernels::slice_of::<f32>(u, Kind::Float), super::kernels::slice_of::<f32>(s, Kind::Float))
        };
        let count = (n * n_s) as f64;
        let ic = (1.0 / count) as f32;
        let wanted = n.div_ceil(MIN_LANE_ROWS).clamp(1, self.workers.len() + 1);
        let per = n.div_ceil(wanted).min(self.lane_rows);
        let parts = n.div_ceil(per);
        let loss_kind = (cfg.log_var_min as f32, cfg.log_var_max as f32, cfg.stochastic);
        let stochastic = cfg.stochastic;
        let block = |k: usize| (k * per, ((k + 1) * per).min(n));
        let mut sent = 0;
        for (k, w) in self.workers.iter().enumerate().take(parts - 1) {
            let (r0, r1) = block(k + 1);
            let (us, ss) = (&uv[r0 * N_U..r1 * N_U], &sv[r0 * n_s..r1 * n_s]);
            let job = LaneJob {
                u: (us.as_ptr(), us.len()),
                s: (ss.as_ptr(), ss.len()),
                b1p: b1p.clone(),
                ic,
                loss: loss_kind,
            };
            if w.jobs.as_ref().is_none_or(|tx| tx.send(job).is_err()) {
                break;
            }
            sent += 1;
        }
        let (r0, r1) = block(0);
        let mut results = vec![self.lane.pass(&uv[r0 * N_U..r1 * N_U], &sv[r0 * n_s..r1 * n_s], &b1p, ic, loss_kind)];
        // Every job's answer is awaited before `u` and `s` can be touched again.
        for w in &self.workers[..sent] {
            results.push(spin_recv(&w.results).expect("a PB lane thread has stopped"));
        }
        assert_eq!(sent, parts - 1, "a PB lane thread has stopped");
        let mut total = 0.0;
        let mut colsum = vec![0f64; h1];
        for (t, c) in &results {
            total += t;
            colsum.iter_mut().zip(c).for_each(|(a, b)| *a += b);
        }
        let loss = if stochastic { 0.5 * (total / count + super::net::LN_2PI) } else { total / count };
        let gp = (0..p.len())
            .map(|i| colsum.iter().enumerate().map(|(j, c)| c * self.w1p[i * h1 + j] as f64).sum::<f64>() as f32)
            .collect();
        (loss, gp)
    }
}

impl Lane {
    /// Forward and backward over `rows = u.len() / N_U` rows: returns the loss sum (NLL:
    /// Σ (log σ̂² + r²/σ̂²); MSE: Σ r²) and Σ_rows ∂L/∂z₁ (gradients scaled by `ic`).
    fn pass(
        &mut self,
        u: &[f32],
        s: &[f32],
        b1p: &[f32],
        ic: f32,
        (lv_min, lv_max, stochastic): (f32, f32, bool),
    ) -> (f64, Vec<f64>) {
        use super::kernels as k;
        let n = (u.len() / N_U) as i64;
        let m = n as usize;
        let h1 = b1p.len();
        let rows = |t: &Tensor| t.narrow(0, 0, n);
        let mut colsum = vec![0f64; h1];
        // SAFETY (all slices below): every tensor is a contiguous CPU buffer of the stated
        // kind owned by this lane (row blocks of its own buffers), and each is either only
        // read or only written while its slice lives; no two slices alias.
        let total = unsafe {
            let mut h0 = rows(&self.h[0]);
            k::first_layer_fwd(u, &self.w1u, b1p, k::slice_of_mut(&mut h0, Kind::BFloat16), &mut self.d[0][..m * h1]);
            for (l, (w, b)) in self.hidden.iter().enumerate() {
                let z = rows(&self.z[l]);
                let _ = rows(&self.h[l]).mm_out(&z, w);
                let mut h = rows(&self.h[l + 1]);
                let len = m * b.len();
                k::tanh_fwd_bf16(
                    k::slice_of(&z, Kind::BFloat16),
                    b,
                    k::slice_of_mut(&mut h, Kind::BFloat16),
                    &mut self.d[l + 1][..len],
                );
            }
            let last = self.h.len() - 1;
            let out = rows(&self.out);
            let _ = rows(&self.h[last]).mm_out(&out, &self.w_out);
            let mut g_out = rows(&self.g_out);
            let total = if stochastic {
                k::nll_grad(
                    k::slice_of(&out, Kind::BFloat16),
                    &self.b_out,
                    s,
                    lv_min,
                    lv_max,
                    ic,
                    k::slice_of_mut(&mut g_out, Kind::BFloat16),
                )
            } else {
                k::mse_grad(
                    k::slice_of(&out, Kind::BFloat16),
                    &self.b_out,
                    s,
                    ic,
                    k::slice_of_mut(&mut g_out, Kind::BFloat16),
                )
            };
            let _ = g_out.mm_out(&rows(&self.gz[last]), &self.w_out_t);
            for i in (0..=last).rev() {
                let gz = rows(&self.gz[i]);
                let len = gz.numel();
                if i == 0 {
                    k::mul_d_colsum(k::slice_of(&gz, Kind::BFloat16), &self.d[0][..len], &mut colsum);
                } else {
                    let mut gb = rows(&self.gb[i]);
                    k::mul_d_bf16(
                        k::slice_of(&gz, Kind::BFloat16),
                        &self.d[i][..len],
                        k::slice_of_mut(&mut gb, Kind::BFloat16),
                    );
                    let _ = gb.mm_out(&rows(&self.gz[i - 1]), &self.hidden_t[i - 1]);
                }
            }
            total
        };
        (total, colsum)
    }
}

/// The training loss (mean NLL or mean squared error) of `(u, s)` (normalized) at `p`, and
/// its gradient with respect to p, by a hand-written backward pass over frozen weights.
pub(crate) fn loss_and_grad_p(model: &Spnpb, pw: &PassWeights, u: &Tensor, s: &Tensor, p: &Tensor) -> (f64, Tensor) {
    let fz = model.frozen();
    let cfg = model.net_config();
    let w1p = fz.w1p.as_ref().expect("PB model");
    let mut hs = Vec::with_capacity(pw.hidden.len() + 1);
    hs.push(fz.bias1(p).addmm(u, &fz.w1u).tanh_());
    for (w, b) in &pw.hidden {
        let h = (pw.mm(hs.last().expect("first layer"), w) + b).tanh_();
        hs.push(h);
    }
    let out = pw.mm(hs.last().expect("hidden layers"), &pw.w_out) + &pw.b_out;
    let n_s = s.size()[1];
    let count = (s.size()[0] * n_s) as f64;
    let (loss, g_out) = if cfg.stochastic {
        let mean = out.narrow(1, 0, n_s);
        let raw_lv = out.narrow(1, n_s, n_s);
        let lv = raw_lv.clamp(cfg.log_var_min, cfg.log_var_max);
        let r = &mean - s;
        let inv = (-&lv).exp();
        let r2i = &r * &r * &inv;
        let loss = ((&lv + LN_2PI).sum(Kind::Float) + r2i.sum(Kind::Float)).double_value(&[]) * 0.5 / count;
        let g_mean = (&r * &inv) / count;
        // The clamp passes no gradient where it is active.
        let inside = raw_lv.ge(cfg.log_var_min).logical_and(&raw_lv.le(cfg.log_var_max));
        let g_lv = ((1.0 - r2i) * (0.5 / count)) * inside;
        (loss, Tensor::cat(&[g_mean, g_lv], 1))
    } else {
        let r = &out - s;
        let loss = (&r * &r).sum(Kind::Float).double_value(&[]) / count;
        (loss, r * (2.0 / count))
    };
    // Back through the output layer and every tanh: g ← (g·Wᵀ) ⊙ (1 − h²).
    let mut g = pw.mm(&g_out, &pw.w_out_t);
    for (i, h) in hs.iter().enumerate().rev() {
        g *= 1.0 - h * h;
        if i > 0 {
            g = pw.mm(&g, &pw.hidden_t[i - 1]);
        }
    }
    // z1 = u·W1u + b1 + p·W1p for every row, so dL/dp = (Σ_rows g1)·W1pᵀ.
    let gp = g.sum_dim_intlist(0, false, Kind::Float).unsqueeze(0).mm(&w1p.tr()).squeeze_dim(0);
    (loss, gp)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spnpb::synthetic::SyntheticWorld;
    use crate::spnpb::{net, train, TrainConfig};

    /// The hand-written backward pass agrees with autograd through the trainable network.
    #[test]
    fn manual_gradient_matches_autograd() {
        tch::set_num_threads(1);
        let world = SyntheticWorld::new(6);
        let data = world.dataset(&[("a", -1.0), ("b", 1.0)], 60, 2);
        for stochastic in [true, false] {
            let mut cfg = TrainConfig { max_epochs: 2, batch_size: 30, ..TrainConfig::default() };
            cfg.net.stochastic = stochastic;
            let (m, up) = model_and_buffer(&data, &cfg, 1, 50);
            let (u, s) = (up.u_buf.narrow(0, 0, 50), up.s_buf.narrow(0, 0, 50));
            let p = Tensor::from_slice(&[0.3f32, -0.7]);
            let pw = PassWeights::new(&m, PbPrecision::F32);
            let (loss, g) = tch::no_grad(|| loss_and_grad_p(&m, &pw, &u, &s, &p));
            let pv = p.detach().set_requires_grad(true);
            let x = Tensor::cat(&[u.shallow_clone(), pv.view([1, 2]).expand([50, 2], false)], 1);
            let l = net::loss(m.net_config(), &m.net().forward(&x), &s);
            let ga = Tensor::run_backward(&[&l], &[&pv], false, false).pop().unwrap();
            assert!((l.double_value(&[]) - loss).abs() < 1e-5 * loss.abs().max(1.0), "{loss} vs {l:?}");
            let (gm, ga): (Vec<f32>, Vec<f32>) = (Vec::try_from(&g).unwrap(), Vec::try_from(&ga).unwrap());
            for (a, b) in gm.iter().zip(&ga) {
                assert!((a - b).abs() <= 1e-4 * b.abs().max(1e-3), "manual {gm:?} vs autograd {ga:?}");
            }
        }
    }

    /// The fused bf16 pass gives nearly the fp32 loss and gradient, for both losses, on
    /// a model of the paper's size trained until its variances are small.
    #[test]
    fn bf16_gradient_is_close_to_f32() {
        tch::set_num_threads(1);
        let world = SyntheticWorld::new(64);
        let data = world.dataset(&[("a", -1.0), ("b", 1.0)], 300, 4);
        for stochastic in [true, false] {
            let mut cfg = TrainConfig { max_epochs: 40, val_fraction: 0.0, ..TrainConfig::default() };
            cfg.net.stochastic = stochastic;
            let (m, mut up) = model_and_buffer(&data, &cfg, 0, 150);
            let (u, s) = (up.u_buf.narrow(0, 0, 150), up.s_buf.narrow(0, 0, 150));
            let _g = tch::no_grad_guard();
            for p in [[0.0f32, 0.0], [0.5, 0.2], [-1.0, 2.0]] {
                let pt = Tensor::from_slice(&p);
                let (l32, g32) = loss_and_grad_p(&m, &PassWeights::new(&m, PbPrecision::F32), &u, &s, &pt);
                let (l16, b) = up.fused.as_mut().unwrap().loss_and_grad(&m, &u, &s, &p);
                assert!((l32 - l16).abs() < 5e-3 * l32.abs().max(1.0), "{l32} vs {l16}");
                let a: Vec<f32> = Vec::try_from(&g32).unwrap();
                let dot: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
                let (na, nb) =
                    (a.iter().map(|x| x * x).sum::<f32>().sqrt(), b.iter().map(|x| x * x).sum::<f32>().sqrt());
                assert!(
                    dot / (na * nb) > 0.99 && (na - nb).abs() < 0.05 * na,
                    "stochastic {stochastic}, p {p:?}: f32 {a:?} vs bf16 {b:?}"
                );
            }
        }
    }

    /// A PB+ST model (N_v = 64) briefly trained on two synthetic trials at c = ±`c`, with
    /// its world and data.
    /// A model trained with `cfg` on `data`, and an updater holding the first `rows`
    /// samples of trial `trial`.
    fn model_and_buffer(
        data: &crate::store::Dataset,
        cfg: &TrainConfig,
        trial: usize,
        rows: usize,
    ) -> (Spnpb, PbUpdater) {
        let m = train(data, cfg, |_| {}).unwrap().model;
        let mut up = PbUpdater::new(&m, PbConfig::default()).unwrap();
        for s in &data.trials[trial].samples[..rows] {
            up.push(&m, s).unwrap();
        }
        (m, up)
    }

    fn two_trial_model(c: f32, n: usize, seed: u64) -> (SyntheticWorld, crate::store::Dataset, Spnpb) {
        tch::set_num_threads(1);
        let world = SyntheticWorld::new(64);
        let data = world.dataset(&[("a", -c), ("b", c)], n, seed);
        let cfg = TrainConfig { max_epochs: 10, val_fraction: 0.0, ..TrainConfig::default() };
        let m = train(&data, &cfg, |_| {}).unwrap().model;
        (world, data, m)
    }

    /// Splitting the buffer's rows over lanes (threads) changes only the order of sums
    /// (and the blocking of the products): loss and p agree with one lane's to ~1e-5.
    #[test]
    fn amx_lanes_agree_with_libtorch_lanes() {
        if !amx_available() {
            eprintln!("no AMX on this CPU: skipped");
            return;
        }
        for stochastic in [true, false] {
            tch::set_num_threads(1);
            let world = SyntheticWorld::new(64);
            let data = world.dataset(&[("a", -0.3), ("b", 0.3)], 300, 5);
            let mut cfg = TrainConfig { max_epochs: 5, val_fraction: 0.0, ..TrainConfig::default() };
            cfg.net.stochastic = stochastic;
            let (m, up) = model_and_buffer(&data, &cfg, 1, 200);
            for (rows, threads) in [(200, 1), (200, 2), (137, 2), (101, 1)] {
                let (u, s) = (up.u_buf.narrow(0, 0, rows), up.s_buf.narrow(0, 0, rows));
                let p = [0.2f32, -0.1];
                let mut torch = FusedBf16::new(&m, 200, threads, false);
                let mut amx = FusedBf16::new(&m, 200, threads, true);
                let (l1, g1) = torch.loss_and_grad(&m, &u, &s, &p);
                let (l2, g2) = amx.loss_and_grad(&m, &u, &s, &p);
                // Both round to bf16 at the products' inputs; the AMX pass keeps the
                // pre-activations in fp32, so they differ by bf16 rounding, not more.
                assert!((l1 - l2).abs() < 2e-4 * l1.abs().max(1.0), "loss {l1} vs {l2} ({rows} rows)");
                let norm = g1.iter().map(|x| x * x).sum::<f32>().sqrt();
                assert!(norm > 0.0);
                for (a, b) in g1.iter().zip(&g2) {
                    assert!(
                        (a - b).abs() < 0.01 * norm,
                        "gradient {g1:?} vs {g2:?} ({rows} rows, stochastic {stochastic})"
                    );
                }
            }
        }
    }

    #[test]
    fn lanes_agree_with_one_lane() {
        let (_, data, m) = two_trial_model(1.0, 300, 5);
        let mut ups: Vec<PbUpdater> = [1, 2, 3]
            .iter()
            .map(|&threads| PbUpdater::new(&m, PbConfig { threads, ..PbConfig::default() }).unwrap())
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
