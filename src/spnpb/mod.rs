//! SPNPB: the stochastic predictive network with parametric bias (Kawaharazuka et al.,
//! Humanoids 2023; every equation and number in `shared/docs/method.md`).
//!
//! - [`Spnpb`]: the trained network `(ŝ, σ̂) = h(u, p)` with its PB table (one learned p_k
//!   per trial), normalization statistics and configuration. Made by [`train`] or loaded
//!   from a checkpoint ([`Spnpb::load`]).
//! - [`PbUpdater`]: the online PB update (W frozen, only p changes).
//! - [`ViewController`]: open-vocabulary view control, `u = argmin −q·v̂ + C_τ‖τ̂‖₂`.
//! - [`OnlineModel`]: one owner of the three, for the thread that owns the tch state (tch tensors
//!   are `Send` but not `Sync`, so all of this lives on one thread).
//!
//! Signals: `u` = commanded angles of joints 1–4 (degrees), `s = (v, τ)` = image embedding
//! (N_v values) followed by the four gravity torques (N·m); N_s = N_v + 4. Inside the
//! network both are normalized with per-dimension mean and standard deviation over all
//! training data (stored with the model); every public input and output is in physical
//! units (degrees, embedding space, N·m).

mod checkpoint;
mod control;
mod fast;
pub mod gate;
pub(crate) mod net;
mod online;
mod pb;
pub mod synthetic;
mod train;

use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};
use tch::{nn, Kind, Tensor};

pub use checkpoint::MODEL_VERSION;
pub use control::{
    ControlConfig, ControlMethod, ControlResult, Phase, Reading, ScreenPrecision, SearchConfig, ViewController,
};
pub use fast::gemm::fma_peak;
pub use fast::{amx_available, set_large_pass_threads, Backend};
pub use net::{gaussian_nll, Calibration, StochasticLoss, LN_2PI};
pub use online::OnlineModel;
pub use pb::{EvidenceReport, Observed, PbConfig, PbEvent, PbPoint, PbPrecision, PbUpdater, UpdateReport};
pub use train::{train, train_on, EpochReport, HeldOut, StopOn, TrainConfig, TrainedModel};

use crate::store::{N_TAU, N_U};

/// Errors of the SPNPB model, training, PB updater and controller.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SpnpbError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("cannot train: {0}")]
    Data(String),
    #[error("checkpoint {path}: {why}")]
    Checkpoint { path: String, why: String },
    #[error("{0}")]
    Input(String),
    #[error("no trial named {0:?} in this model's PB table")]
    NoSuchTrial(String),
    #[error("this model was trained without parametric bias; {0} needs a PB model")]
    NoParametricBias(&'static str),
    #[error("the view controller produced an angle outside the joint ranges: {0}")]
    Limit(#[from] crate::arm::LimitError),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Shape and ablation switches of the network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetConfig {
    /// Dimension of the parametric bias, N_p. Paper: 2.
    pub n_p: usize,
    /// Hidden layer widths. Paper: {100, 300, 500}.
    pub hidden: Vec<usize>,
    /// Whether p is an input (`false`: the "ST"/"None" ablations).
    pub parametric_bias: bool,
    /// Whether the network predicts a variance and trains on the Gaussian NLL (`false`:
    /// no variance head, squared-error loss; the "PB"/"None" ablations).
    pub stochastic: bool,
    /// Lower clamp on the predicted log-variance (normalized units). Not in the paper: it
    /// keeps the NLL bounded on dimensions the network fits exactly (e.g. a torque that is
    /// always zero), where the likelihood would otherwise grow without limit.
    pub log_var_min: f64,
    /// Upper clamp on the predicted log-variance.
    pub log_var_max: f64,
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig {
            n_p: 2,
            hidden: vec![100, 300, 500],
            parametric_bias: true,
            stochastic: true,
            log_var_min: -10.0,
            log_var_max: 10.0,
        }
    }
}

impl NetConfig {
    /// The paper's variant name: "PB+ST", "ST", "PB" or "None".
    pub fn variant(&self) -> &'static str {
        match (self.parametric_bias, self.stochastic) {
            (true, true) => "PB+ST",
            (false, true) => "ST",
            (true, false) => "PB",
            (false, false) => "None",
        }
    }
    /// Network input width: N_u (+ N_p with parametric bias).
    pub fn n_in(&self) -> usize {
        N_U + if self.parametric_bias { self.n_p } else { 0 }
    }
    /// Network output width: 2·N_s (stochastic) or N_s.
    pub fn n_out(&self, n_s: usize) -> usize {
        if self.stochastic {
            2 * n_s
        } else {
            n_s
        }
    }
    /// Checks the values.
    pub fn validate(&self) -> Result<(), SpnpbError> {
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(SpnpbError::Config(format!("net.hidden must list positive widths, got {:?}", self.hidden)));
        }
        if self.parametric_bias && self.n_p == 0 {
            return Err(SpnpbError::Config("net.n_p must be at least 1 with parametric bias".into()));
        }
        if self.log_var_min.is_nan() || self.log_var_max.is_nan() || self.log_var_min >= self.log_var_max {
            return Err(SpnpbError::Config("net.log_var_min must be below net.log_var_max".into()));
        }
        Ok(())
    }
}

/// Per-dimension normalization `x_n = (x − mean) / std` of u and s, from all training data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    pub u_mean: Vec<f32>,
    pub u_std: Vec<f32>,
    pub s_mean: Vec<f32>,
    pub s_std: Vec<f32>,
}

impl Normalization {
    /// Statistics of the rows of `x` ([n, d] row-major); a dimension that does not vary
    /// (std below 1e-6, e.g. the torque of the vertical joint 1) gets std 1.
    pub fn stats(x: &[f32], d: usize) -> (Vec<f32>, Vec<f32>) {
        let n = (x.len() / d).max(1) as f64;
        let mut mean = vec![0f64; d];
        for row in x.chunks_exact(d) {
            row.iter().zip(&mut mean).for_each(|(v, m)| *m += *v as f64);
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0f64; d];
        for row in x.chunks_exact(d) {
            row.iter().zip(&mean).zip(&mut var).for_each(|((v, m), s)| *s += (*v as f64 - m).powi(2));
        }
        let std = var.iter().map(|s| (s / n).sqrt()).map(|s| if s < 1e-6 { 1.0 } else { s as f32 }).collect();
        (mean.into_iter().map(|m| m as f32).collect(), std)
    }
}

/// Tensors of the normalization, for the hot paths.
#[derive(Debug)]
pub(crate) struct NormTensors {
    pub u_mean: Tensor,
    pub u_std: Tensor,
    pub s_mean: Tensor,
    pub s_std: Tensor,
}

impl NormTensors {
    fn new(n: &Normalization) -> Self {
        NormTensors {
            u_mean: Tensor::from_slice(&n.u_mean),
            u_std: Tensor::from_slice(&n.u_std),
            s_mean: Tensor::from_slice(&n.s_mean),
            s_std: Tensor::from_slice(&n.s_std),
        }
    }
}

/// The learned PB of each training trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PbTable {
    /// Trial names, in training order.
    pub names: Vec<String>,
    /// p_k of each trial (N_p values each); empty rows without parametric bias.
    pub values: Vec<Vec<f32>>,
}

impl PbTable {
    /// The p_k of the named trial.
    pub fn get(&self, name: &str) -> Option<&[f32]> {
        self.names.iter().position(|n| n == name).map(|i| self.values[i].as_slice())
    }
    /// The trial whose p_k is nearest (Euclidean) to `p`, and the distance.
    pub fn nearest(&self, p: &[f32]) -> Option<(&str, f32)> {
        self.names
            .iter()
            .zip(&self.values)
            .map(|(n, v)| (n.as_str(), v.iter().zip(p).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }
}

/// One prediction, in physical units.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// Predicted mean image embedding v̂ (N_v).
    pub v: Vec<f32>,
    /// Predicted mean torques τ̂ (N·m).
    pub tau: [f32; N_TAU],
    /// Predicted variances of v (embedding units²); `None` for a non-stochastic model.
    pub v_var: Option<Vec<f32>>,
    /// Predicted variances of τ ((N·m)²).
    pub tau_var: Option<[f32; N_TAU]>,
}

static NEXT_MODEL_ID: AtomicU64 = AtomicU64::new(1);

/// A trained SPNPB model. Immutable once built: training makes a new one.
pub struct Spnpb {
    id: u64,
    n_v: usize,
    net_cfg: NetConfig,
    train_cfg: TrainConfig,
    vs: nn::VarStore,
    net: net::Net,
    frozen: net::Frozen,
    pb: PbTable,
    norm: Normalization,
    norm_t: NormTensors,
}

impl std::fmt::Debug for Spnpb {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Spnpb")
            .field("id", &self.id)
            .field("variant", &self.net_cfg.variant())
            .field("n_v", &self.n_v)
            .field("trials", &self.pb.names)
            .finish()
    }
}

impl Spnpb {
    fn assemble(
        n_v: usize,
        net_cfg: NetConfig,
        train_cfg: TrainConfig,
        vs: nn::VarStore,
        net: net::Net,
        pb: PbTable,
        norm: Normalization,
    ) -> Spnpb {
        let frozen = net::Frozen::new(&net, N_U as i64);
        let norm_t = NormTensors::new(&norm);
        Spnpb {
            id: NEXT_MODEL_ID.fetch_add(1, Ordering::Relaxed),
            n_v,
            net_cfg,
            train_cfg,
            vs,
            net,
            frozen,
            pb,
            norm,
            norm_t,
        }
    }

    /// A process-unique id; caches keyed on a model compare it.
    pub fn id(&self) -> u64 {
        self.id
    }
    /// Embedding dimension N_v.
    pub fn n_v(&self) -> usize {
        self.n_v
    }
    /// Sensor dimension N_s = N_v + 4.
    pub fn n_s(&self) -> usize {
        self.n_v + N_TAU
    }
    /// PB dimension (0 without parametric bias).
    pub fn n_p(&self) -> usize {
        if self.net_cfg.parametric_bias {
            self.net_cfg.n_p
        } else {
            0
        }
    }
    pub fn net_config(&self) -> &NetConfig {
        &self.net_cfg
    }
    pub fn train_config(&self) -> &TrainConfig {
        &self.train_cfg
    }
    /// The learned p_k of every training trial.
    pub fn pb_table(&self) -> &PbTable {
        &self.pb
    }
    pub fn normalization(&self) -> &Normalization {
        &self.norm
    }
    /// The weights (for inspection and tests; the model never changes them after training).
    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    pub(crate) fn frozen(&self) -> &net::Frozen {
        &self.frozen
    }
    pub(crate) fn net(&self) -> &net::Net {
        &self.net
    }
    pub(crate) fn norm_t(&self) -> &NormTensors {
        &self.norm_t
    }

    /// Checks that `p` has the model's PB dimension and finite values.
    pub fn check_p(&self, p: &[f32]) -> Result<(), SpnpbError> {
        if p.len() != self.n_p() {
            return Err(SpnpbError::Input(format!("p has {} values, this model's PB has {}", p.len(), self.n_p())));
        }
        if p.iter().any(|x| !x.is_finite()) {
            return Err(SpnpbError::Input("p has a non-finite value".into()));
        }
        Ok(())
    }

    /// The τ̂ part of the output layer, de-normalized: columns `w_t` [H_last, 4] and offsets
    /// `tau0` [4], so that τ̂ (N·m) = h·w_t + tau0 for last hidden activations h.
    pub(crate) fn tau_head(&self) -> (Tensor, Tensor) {
        let fz = &self.frozen;
        let nt = &self.norm_t;
        let n_v = self.n_v as i64;
        let sd_t = nt.s_std.narrow(0, n_v, N_TAU as i64);
        let w_t = fz.w_out.narrow(1, n_v, N_TAU as i64) * &sd_t;
        let tau0 = fz.b_out.narrow(0, n_v, N_TAU as i64) * &sd_t + nt.s_mean.narrow(0, n_v, N_TAU as i64);
        (w_t.contiguous(), tau0)
    }

    /// Normalizes commanded angles (degrees) [B, 4] → network units.
    pub fn normalize_u(&self, u_deg: &Tensor) -> Tensor {
        (u_deg - &self.norm_t.u_mean) / &self.norm_t.u_std
    }

    /// The raw network output [B, n_out] (normalized units: mean, then log-variance when
    /// stochastic) for inputs `x` = [normalized u, p] [B, n_in]. Autograd flows through it;
    /// for baselines, tests and tools that need the network itself.
    pub fn forward_normalized(&self, x: &Tensor) -> Tensor {
        self.net.forward(x)
    }

    /// The training loss (mean NLL, or mean squared error) of a raw output against
    /// normalized targets [B, N_s].
    pub fn training_loss(&self, out: &Tensor, target: &Tensor) -> Tensor {
        net::loss(&self.net_cfg, out, target)
    }

    /// Normalizes rows of `s = (v, τ)` [B, N_s] (physical units) → network units.
    pub fn normalize_s(&self, s: &Tensor) -> Tensor {
        (s - &self.norm_t.s_mean) / &self.norm_t.s_std
    }

    /// Predicts (v̂, τ̂) and their variances at commanded angles `u` (degrees) and PB `p`.
    pub fn predict(&self, u: &[[f32; N_U]], p: &[f32]) -> Result<Vec<Prediction>, SpnpbError> {
        self.check_p(p)?;
        if u.is_empty() {
            return Ok(Vec::new());
        }
        let _g = tch::no_grad_guard();
        let flat: Vec<f32> = u.iter().flatten().copied().collect();
        let un = self.normalize_u(&Tensor::from_slice(&flat).view([u.len() as i64, N_U as i64]));
        let x = if self.net_cfg.parametric_bias {
            Tensor::cat(&[un, Tensor::from_slice(p).view([1, -1]).expand([u.len() as i64, -1], false)], 1)
        } else {
            un
        };
        let n_s = self.n_s() as i64;
        let out = self.net.forward(&x);
        let (mean, lv) = net::split_output(&self.net_cfg, &out, n_s);
        let mean = mean * &self.norm_t.s_std + &self.norm_t.s_mean;
        let var = lv.map(|lv| lv.exp() * self.norm_t.s_std.square());
        let mean: Vec<f32> = Vec::try_from(mean.to_kind(Kind::Float).reshape([-1]))?;
        let var: Option<Vec<f32>> = var.map(|v| Vec::try_from(v.reshape([-1]))).transpose()?;
        let ns = n_s as usize;
        let nv = self.n_v;
        Ok((0..u.len())
            .map(|i| {
                let m = &mean[i * ns..(i + 1) * ns];
                let vv = var.as_ref().map(|v| &v[i * ns..(i + 1) * ns]);
                Prediction {
                    v: m[..nv].to_vec(),
                    tau: m[nv..].try_into().expect("4 torques"),
                    v_var: vv.map(|v| v[..nv].to_vec()),
                    tau_var: vv.map(|v| v[nv..].try_into().expect("4 torques")),
                }
            })
            .collect())
    }
}

/// `[spnpb]`: training, the online PB updater and the view controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpnpbConfig {
    pub train: TrainConfig,
    pub pb: PbConfig,
    pub control: ControlConfig,
    /// Torch threads of the brain thread (1 is best on a shared 2-core machine).
    pub threads: i32,
}

impl Default for SpnpbConfig {
    fn default() -> Self {
        SpnpbConfig { train: Default::default(), pb: Default::default(), control: Default::default(), threads: 1 }
    }
}
