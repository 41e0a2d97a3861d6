//! Training: W and every trial's p_k (initialized at 0) optimized together with Adam on
//! the Gaussian NLL (or the squared error, for the non-stochastic ablations).

use std::collections::HashMap;
use std::time::{Duration, Instant};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use super::net::{Calibration, StochasticLoss};
use super::{net, NetConfig, Normalization, PbTable, Spnpb, SpnpbError};
use crate::store::{Dataset, N_TAU, N_U};

/// Held while libtorch's process-wide generator is seeded and drawn from.
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Training settings. The paper gives only the network and the loss; every other value
/// here is our choice, documented at its field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Network shape and ablation switches.
    pub net: NetConfig,
    /// Upper bound on epochs. Default 400 (on the bench's 6000 synthetic samples the held-out
    /// loss still creeps down at 400; a learning rate of 3e-3 stops early near 220 epochs with
    /// a worse loss).
    pub max_epochs: usize,
    /// Mini-batch size. Default 200.
    pub batch_size: usize,
    /// Adam learning rate of the weights W. Default 1e-3.
    pub learning_rate: f64,
    /// Adam learning rate of the PB table p_k. Default 1e-2: each p_k sees only its own
    /// trial's samples, so it gets a larger step than the shared weights.
    pub pb_learning_rate: f64,
    /// Fraction of every trial held out for early stopping: its last samples in time.
    /// Default 0.1; 0 disables early stopping (all `max_epochs` run).
    pub val_fraction: f64,
    /// Stop after this many epochs without a held-out improvement of `min_delta`; the best
    /// epoch's weights and PB are kept. Default 30.
    pub patience: usize,
    /// What early stopping watches on the held-out split, and so which epoch is kept.
    /// Default `mean_error`; see [`StopOn`].
    pub stop_on: StopOn,
    /// Smallest held-out loss decrease that counts as an improvement. Default 1e-4.
    pub min_delta: f64,
    /// Seed of weight initialization, the held-out split and shuffling. Default 0.
    pub seed: u64,
    /// Precision of the training batches' matrix products (weights, gradients and the
    /// optimizer stay fp32; the held-out loss is always evaluated in fp32). Default
    /// `bf16`: on the 2-core reference machine (AMX) an epoch of 6000 samples takes 246 ms
    /// against 326 ms in fp32 at 1 thread, and 400 epochs take 88 s (held-out loss −1.460)
    /// against fp32's 115 s for 391 epochs to an early stop (−1.466) (`cargo bench --bench
    /// spnpb`, session 3). On CPUs without native bf16 (`crate::cpu::native_bf16`:
    /// AVX2-only x86_64, aarch64) training runs in fp32 whatever this says, unless a
    /// backend is forced ([`train_on`], `GAZE_SPNPB_BACKEND`).
    pub precision: super::PbPrecision,
    /// The loss of the stochastic variants (PB+ST, ST). Default `faithful`; `nll` is the
    /// paper's and what [`TrainConfig::paper`] sets. See [`StochasticLoss`] and
    /// docs/results.md ("The stochastic model's loss") for how the default was chosen.
    pub loss: StochasticLoss,
    /// β of [`StochasticLoss::BetaNll`], in [0, 1]. Default 0.5 (Seitzer et al. 2022).
    pub beta: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            net: NetConfig::default(),
            max_epochs: 400,
            batch_size: 200,
            learning_rate: 1e-3,
            pb_learning_rate: 1e-2,
            val_fraction: 0.1,
            patience: 30,
            stop_on: StopOn::MeanError,
            min_delta: 1e-4,
            seed: 0,
            precision: super::PbPrecision::Bf16,
            loss: StochasticLoss::Faithful,
            beta: 0.5,
        }
    }
}

impl TrainConfig {
    /// The paper's pipeline as `gaze eval` runs it: the Gaussian NLL, early stopping on
    /// the held-out loss.
    pub fn paper(self) -> TrainConfig {
        TrainConfig { stop_on: StopOn::Loss, loss: StochasticLoss::Nll, ..self }
    }

    /// Checks the values.
    pub fn validate(&self) -> Result<(), SpnpbError> {
        self.net.validate()?;
        let bad = |m: &str| Err(SpnpbError::Config(m.to_string()));
        if self.max_epochs == 0 {
            return bad("max_epochs must be at least 1");
        }
        if self.batch_size == 0 {
            return bad("batch_size must be at least 1");
        }
        if !(self.learning_rate > 0.0 && self.pb_learning_rate > 0.0) {
            return bad("learning_rate and pb_learning_rate must be positive");
        }
        if !(0.0..0.9).contains(&self.val_fraction) {
            return bad("val_fraction must be in [0, 0.9)");
        }
        if !(0.0..=1.0).contains(&self.beta) {
            return bad("beta must be in [0, 1] (0 is the paper's NLL)");
        }
        Ok(())
    }
}

/// The held-out figure early stopping watches.
///
/// Training always minimizes the paper's loss (the Gaussian NLL with ST, the squared error
/// without). The held-out NLL bottoms out early (epochs 10–60 on the basic experiment's
/// training trials, seeds 0, 21, 22, 23) while the held-out error of the mean ŝ still falls
/// for 100–200 epochs: the variance head turns overconfident on poses it has not seen.
/// Which epoch is better depends on what uses the model (docs/results.md):
/// - the daemon (trained p_k ranked by the evidence rule and room hypotheses, views chosen
///   by ŝ): the mean error's epoch framed 97.1 % of the live benchmark's looks against
///   96.0 %, and p reached its state's p_k after 25 switches of 25 against 24;
/// - the paper's online update from p = 0 (`gaze eval`): the NLL's epoch ended nearest its
///   own state's p_k in 28 of 30 runs at seeds 0–9, the mean error's in 20.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopOn {
    /// The held-out squared error of the predicted mean ŝ (the default: the daemon's).
    MeanError,
    /// The held-out training loss (what `loss` minimizes; the NLL with ST in the paper's
    /// pipeline, `gaze eval`'s, [`TrainConfig::paper`]).
    Loss,
}

/// What one epoch did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpochReport {
    /// 1-based epoch number.
    pub epoch: usize,
    pub max_epochs: usize,
    /// Mean training loss over the epoch's batches.
    pub train_loss: f64,
    /// Held-out loss after the epoch (`None` without a held-out split).
    pub val_loss: Option<f64>,
    /// Held-out loss of the best epoch so far (by `stop_on`: the epoch that would be kept).
    pub best_val_loss: Option<f64>,
    /// Held-out mean squared error of the predicted mean ŝ alone (what view control uses;
    /// for the variants without ST it equals `val_loss`).
    pub val_mean_error: Option<f64>,
    /// Time since training started.
    pub elapsed: Duration,
}

/// The epoch early stopping would keep, with its weights and PB.
struct Best {
    watched: f64,
    val_loss: f64,
    epoch: usize,
    snap: HashMap<String, Tensor>,
}

/// The result of [`train`].
#[derive(Debug)]
pub struct TrainedModel {
    pub model: Spnpb,
    pub history: Vec<EpochReport>,
    /// The epoch whose weights were kept (the last one without early stopping).
    pub best_epoch: usize,
    /// Whether training stopped before `max_epochs`.
    pub stopped_early: bool,
    pub elapsed: Duration,
    /// The kept epoch on the held-out split (`None` without one).
    pub held_out: Option<HeldOut>,
}

/// How the kept weights do on the held-out split (normalized units, means per sensor
/// dimension).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeldOut {
    /// Squared error of the predicted mean ŝ.
    pub mean_error: f64,
    /// Gaussian NLL (stochastic variants only).
    pub nll: Option<f64>,
    /// Share of residuals within 1σ̂ and 2σ̂ (stochastic variants only).
    pub calibration: Option<Calibration>,
}

/// A fresh network (VarStore holding only the weights, under `net`).
pub(crate) fn fresh_net(cfg: &NetConfig, n_s: usize) -> (nn::VarStore, net::Net) {
    let vs = nn::VarStore::new(Device::Cpu);
    let net = net::Net::new(&(vs.root() / "net"), cfg.n_in(), &cfg.hidden, cfg.n_out(n_s));
    (vs, net)
}

struct Tensors {
    u: Tensor,
    s: Tensor,
    trial: Tensor,
}

fn gather(data: &Dataset, norm: &Normalization, rows: &[(usize, usize)]) -> Tensors {
    let n_s = data.n_v + N_TAU;
    let mut u = Vec::with_capacity(rows.len() * N_U);
    let mut s = Vec::with_capacity(rows.len() * n_s);
    let mut k = Vec::with_capacity(rows.len());
    for &(ti, si) in rows {
        let smp = &data.trials[ti].samples[si];
        u.extend(smp.u.iter().zip(norm.u_mean.iter().zip(&norm.u_std)).map(|(x, (m, sd))| (x - m) / sd));
        let sv = smp.v.iter().chain(&smp.tau);
        s.extend(sv.zip(norm.s_mean.iter().zip(&norm.s_std)).map(|(x, (m, sd))| (x - m) / sd));
        k.push(ti as i64);
    }
    let n = rows.len() as i64;
    Tensors {
        u: Tensor::from_slice(&u).view([n, N_U as i64]),
        s: Tensor::from_slice(&s).view([n, n_s as i64]),
        trial: Tensor::from_slice(&k),
    }
}

fn input(cfg: &NetConfig, u: &Tensor, pb: Option<&Tensor>, trial: &Tensor) -> Tensor {
    match (cfg.parametric_bias, pb) {
        (true, Some(pb)) => Tensor::cat(&[u.shallow_clone(), pb.index_select(0, trial)], 1),
        _ => u.shallow_clone(),
    }
}

/// Moves the trained PB table's origin to its centroid: every p_k loses the table's mean p̄
/// and the first layer's bias gains `W_p · p̄`, so `h(u, p_k − p̄)` after is `h(u, p_k)`
/// before (the first layer sees `W_u·u + W_p·p + b`; only the coordinates of p change).
///
/// Why: the paper starts the online update at p = 0 ("the initial value of p is 0"), and
/// training starts every p_k at 0 too, but the p_k move off together while the weights
/// learn, so after training 0 can lie outside the region they span. There the network only
/// extrapolates: on the two-condition model of `tests/model/spnpb_core.rs` trained in bf16 both
/// p_k have p₀ > 0.37, p = 0 lies 0.15 beyond the update's bound, the gradient at it points
/// to a basin of the extrapolation at p₀ < 0 (without the bound all 20 updates of
/// `examples/pb_recovery.rs` ended there), and the bounded update slid along the bound's
/// wall into its corner for 5 of 20 buffers in fp32; which way it went was decided by
/// differences as small as a product's rounding (the bf16 update's miss that failed the
/// suite on an AVX512-BF16 CPU ended in that corner, while emulated bf16 on an AVX2 CPU
/// passed the same draw). Started from the centroid, none of the 20 missed; centred, none
/// missed either, for fp32 and bf16 training at training seeds 0 and 1. Centred, p = 0
/// is the centroid and the paper's start is inside the trained region whatever the run.
fn center_pb(vs: &nn::VarStore, values: &mut [Vec<f32>]) {
    let Some(n_p) = values.first().map(Vec::len).filter(|&n| n > 0) else { return };
    let mean: Vec<f32> = (0..n_p)
        .map(|d| values.iter().map(|v| f64::from(v[d])).sum::<f64>() / values.len() as f64)
        .map(|m| m as f32)
        .collect();
    for v in values.iter_mut() {
        v.iter_mut().zip(&mean).for_each(|(x, m)| *x -= m);
    }
    let _g = tch::no_grad_guard();
    let vars = vs.variables();
    let w = &vars["net.l0.weight"];
    let mut b = vars["net.l0.bias"].shallow_clone();
    let shift = w.narrow(1, N_U as i64, n_p as i64).mv(&Tensor::from_slice(&mean));
    b += shift;
}

/// Computes the normalization statistics of u and s over every sample of `data`.
pub fn normalization(data: &Dataset) -> Normalization {
    let all = data.trials.iter().flat_map(|t| &t.samples);
    let u: Vec<f32> = all.clone().flat_map(|s| s.u).collect();
    let s: Vec<f32> = all.flat_map(|s| s.v.iter().chain(&s.tau).copied()).collect();
    let (u_mean, u_std) = Normalization::stats(&u, N_U);
    let (s_mean, s_std) = Normalization::stats(&s, data.n_v + N_TAU);
    Normalization { u_mean, u_std, s_mean, s_std }
}

/// Trains a model on every trial of `data` (each trial gets its own p_k); `progress` is
/// called after every epoch.
pub fn train(data: &Dataset, cfg: &TrainConfig, progress: impl FnMut(EpochReport)) -> Result<TrainedModel, SpnpbError> {
    train_on(data, cfg, super::Backend::detect(), progress)
}

/// [`train`] with the products' code chosen by the caller: `cfg.precision = bf16` runs
/// bf16 batches on any backend but [`Backend::Reference`](super::Backend) (emulated, and
/// slow, on a CPU without native bf16: tests force it there to check the bf16 path).
pub fn train_on(
    data: &Dataset,
    cfg: &TrainConfig,
    backend: super::Backend,
    mut progress: impl FnMut(EpochReport),
) -> Result<TrainedModel, SpnpbError> {
    cfg.validate()?;
    data.validate()?;
    if data.n_v == 0 {
        return Err(SpnpbError::Data("the dataset's embedding dimension is 0".into()));
    }
    if let Some(t) = data.trials.iter().find(|t| t.samples.is_empty()) {
        return Err(SpnpbError::Data(format!("trial {:?} has no samples; record some or leave it out", t.name)));
    }
    if data.trials.is_empty() {
        return Err(SpnpbError::Data("the dataset has no trials".into()));
    }
    let start = Instant::now();
    let n_s = data.n_v + N_TAU;
    let norm = normalization(data);

    // Held-out split per trial (so that every p_k has training samples): the last samples
    // of each trial in time, not a random subset. Consecutive samples come from the same
    // held pose, so a random subset would have near-copies in the training rows and early
    // stopping would never see the model memorize poses.
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let (mut train_rows, mut val_rows) = (Vec::new(), Vec::new());
    for (ti, t) in data.trials.iter().enumerate() {
        let mut idx: Vec<usize> = (0..t.samples.len()).collect();
        idx.sort_by(|&a, &b| t.samples[a].t.total_cmp(&t.samples[b].t));
        let n_val = ((t.samples.len() as f64 * cfg.val_fraction).floor() as usize).min(t.samples.len() - 1);
        let split = t.samples.len() - n_val;
        train_rows.extend(idx[..split].iter().map(|&i| (ti, i)));
        val_rows.extend(idx[split..].iter().map(|&i| (ti, i)));
    }
    let tr = gather(data, &norm, &train_rows);
    let va = (!val_rows.is_empty()).then(|| gather(data, &norm, &val_rows));

    // libtorch's generator is the process's: held while it is seeded and drawn from, so
    // that runs on other threads (`gaze eval … --jobs`) do not draw from it in between.
    let (vs, net) = {
        let _rng = TORCH_RNG.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        tch::manual_seed(cfg.seed as i64);
        fresh_net(&cfg.net, n_s)
    };
    let pb = cfg
        .net
        .parametric_bias
        .then(|| (vs.root() / "pb").set_group(1).zeros("table", &[data.trials.len() as i64, cfg.net.n_p as i64]));
    let params = vs
        .variables()
        .into_iter()
        .map(|(name, t)| (t, if name.starts_with("pb.") { cfg.pb_learning_rate } else { cfg.learning_rate }))
        .collect();
    let mut opt = super::fast::adam::Adam::new(params);

    // bf16 only where the backend takes it (by default where the CPU has it: emulated, it
    // is many times slower than fp32).
    let kind = match cfg.precision {
        super::PbPrecision::Bf16 if backend.bf16() => Kind::BFloat16,
        _ => Kind::Float,
    };
    let n_train = train_rows.len();
    let mut order: Vec<i64> = (0..n_train as i64).collect();
    let mut history = Vec::new();
    let mut best: Option<Best> = None;
    let mut stopped_early = false;
    for epoch in 1..=cfg.max_epochs {
        order.shuffle(&mut rng);
        let perm = Tensor::from_slice(&order);
        let (mut sum, mut batches) = (0.0, 0usize);
        for b0 in (0..n_train).step_by(cfg.batch_size) {
            let len = cfg.batch_size.min(n_train - b0) as i64;
            let idx = perm.narrow(0, b0 as i64, len);
            let x = input(&cfg.net, &tr.u.index_select(0, &idx), pb.as_ref(), &tr.trial.index_select(0, &idx));
            let out = net.forward_train(&x, kind, cfg.loss, n_s as i64);
            let loss = net::objective(&cfg.net, cfg.loss, cfg.beta, &out, &tr.s.index_select(0, &idx));
            opt.backward_step(&loss);
            sum += loss.double_value(&[]);
            batches += 1;
        }
        let train_loss = sum / batches as f64;
        if !train_loss.is_finite() {
            return Err(SpnpbError::Data(format!(
                "training diverged at epoch {epoch} (loss {train_loss}); lower learning_rate"
            )));
        }
        let held_out = va.as_ref().map(|va| {
            let _g = tch::no_grad_guard();
            let x = input(&cfg.net, &va.u, pb.as_ref(), &va.trial);
            let out = net.forward(&x);
            let (mean, _) = net::split_output(&cfg.net, &out, va.s.size()[1]);
            let mean_error = (mean - &va.s).square().mean(Kind::Float).double_value(&[]);
            (net::objective(&cfg.net, cfg.loss, cfg.beta, &out, &va.s).double_value(&[]), mean_error)
        });
        let val_loss = held_out.map(|h| h.0);
        let mut stop = false;
        if let Some((vl, me)) = held_out {
            let watched = match cfg.stop_on {
                StopOn::MeanError => me,
                StopOn::Loss => vl,
            };
            let improved = best.as_ref().is_none_or(|b| watched < b.watched - cfg.min_delta);
            if improved {
                let snap = vs.variables().into_iter().map(|(k, v)| (k, v.detach().copy())).collect();
                best = Some(Best { watched, val_loss: vl, epoch, snap });
            } else if epoch - best.as_ref().map_or(0, |b| b.epoch) >= cfg.patience {
                stop = true;
            }
        }
        let report = EpochReport {
            epoch,
            max_epochs: cfg.max_epochs,
            train_loss,
            val_loss,
            best_val_loss: best.as_ref().map(|b| b.val_loss),
            val_mean_error: held_out.map(|h| h.1),
            elapsed: start.elapsed(),
        };
        history.push(report.clone());
        progress(report);
        if stop {
            stopped_early = epoch < cfg.max_epochs;
            break;
        }
    }
    let best_epoch = match &best {
        Some(b) => {
            let _g = tch::no_grad_guard();
            for (k, mut v) in vs.variables() {
                v.copy_(&b.snap[&k]);
            }
            b.epoch
        }
        None => history.len(),
    };
    let held_out = va.as_ref().map(|va| {
        let _g = tch::no_grad_guard();
        let out = net.forward(&input(&cfg.net, &va.u, pb.as_ref(), &va.trial));
        let (mean, lv) = net::split_output(&cfg.net, &out, va.s.size()[1]);
        HeldOut {
            mean_error: (&mean - &va.s).square().mean(Kind::Float).double_value(&[]),
            nll: lv.map(|lv| net::gaussian_nll(&mean, &lv, &va.s).mean(Kind::Float).double_value(&[])),
            calibration: net::calibration(&cfg.net, &out, &va.s),
        }
    });

    let mut values: Vec<Vec<f32>> = match &pb {
        Some(pb) => {
            let flat: Vec<f32> = Vec::try_from(pb.detach().to_kind(Kind::Float).reshape([-1]))?;
            flat.chunks(cfg.net.n_p).map(<[f32]>::to_vec).collect()
        }
        None => vec![Vec::new(); data.trials.len()],
    };

    // The model keeps a VarStore with only the network's weights.
    let (vs2, net2) = fresh_net(&cfg.net, n_s);
    {
        let _g = tch::no_grad_guard();
        let src = vs.variables();
        for (k, mut v) in vs2.variables() {
            v.copy_(&src[&k]);
        }
    }
    if pb.is_some() {
        center_pb(&vs2, &mut values);
    }
    let table = PbTable { names: data.trials.iter().map(|t| t.name.clone()).collect(), values };
    let model = Spnpb::assemble(data.n_v, cfg.net.clone(), cfg.clone(), vs2, net2, table, norm);
    Ok(TrainedModel { model, history, best_epoch, stopped_early, elapsed: start.elapsed(), held_out })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Centring the PB table changes p's coordinates, not the network's function at the
    /// trained p_k, and leaves the table's mean at 0.
    #[test]
    fn centring_the_pb_keeps_the_function_at_every_p_k() {
        tch::manual_seed(3);
        let cfg = NetConfig::default();
        let (vs, net) = fresh_net(&cfg, 12);
        let mut values = vec![vec![0.9f32, 0.3], vec![0.4, -0.85], vec![1.3, 0.1]];
        let u = Tensor::randn([5, N_U as i64], (Kind::Float, Device::Cpu));
        let at = |p: &[f32]| {
            let _g = tch::no_grad_guard();
            let pv = Tensor::from_slice(p).view([1, -1]).expand([5, p.len() as i64], false);
            net.forward(&Tensor::cat(&[u.shallow_clone(), pv], 1))
        };
        let before: Vec<Tensor> = values.iter().map(|p| at(p)).collect();
        center_pb(&vs, &mut values);
        for d in 0..2 {
            let m: f32 = values.iter().map(|v| v[d]).sum::<f32>() / 3.0;
            assert!(m.abs() < 1e-6, "mean of dimension {d} is {m}");
        }
        assert!((values[0][0] - (0.9 - 2.6 / 3.0)).abs() < 1e-6, "{values:?}");
        for (p, b) in values.iter().zip(&before) {
            let err = (at(p) - b).abs().max().double_value(&[]);
            assert!(err < 1e-5, "output moved by {err}");
        }
    }
}
