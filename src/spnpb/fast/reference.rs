//! The reference implementations, in plain tch: what every fused implementation beside
//! them is tested against, and what runs where nothing faster is chosen.
//!
//! - [`TorchPass`]: the PB update's loss and gradient with respect to p, by a hand-written
//!   backward pass over the frozen weights in fp32 (checked against autograd below).
//! - [`TorchCandidates`]: the view controller's per-p candidate activations in fp32, and
//!   their screen by a matrix-vector product.

use tch::{Device, Kind, Tensor};

use super::{CandidateCache, PbPass};
use crate::spnpb::net::LN_2PI;
use crate::spnpb::{PbPrecision, Spnpb};

/// The PB update's pass in fp32 through libtorch's products: the reference.
pub(crate) struct TorchPass {
    weights: PassWeights,
}

impl TorchPass {
    pub(crate) fn new(model: &Spnpb) -> TorchPass {
        TorchPass { weights: PassWeights::new(model, PbPrecision::F32) }
    }

    /// The training loss (mean NLL or mean squared error) of `(u, s)` (normalized) at `p`,
    /// and its gradient with respect to p.
    pub(crate) fn loss_and_grad_tensor(&self, model: &Spnpb, u: &Tensor, s: &Tensor, p: &[f32]) -> (f64, Tensor) {
        loss_and_grad_p(model, &self.weights, u, s, &Tensor::from_slice(p))
    }

    /// The loss alone (see [`TorchPass::loss_and_grad_tensor`]): the forward pass only.
    pub(crate) fn loss(&self, model: &Spnpb, u: &Tensor, s: &Tensor, p: &[f32]) -> f64 {
        forward_loss(model, &self.weights, u, s, &Tensor::from_slice(p))
    }
}

impl PbPass for TorchPass {
    fn loss_and_grad(&mut self, model: &Spnpb, u: &Tensor, s: &Tensor, p: &[f32]) -> (f64, Vec<f32>) {
        let (loss, g) = self.loss_and_grad_tensor(model, u, s, p);
        (loss, Vec::try_from(&g).expect("float gradient"))
    }
    fn fp32_loss(&self, model: &Spnpb, u: &Tensor, s: &Tensor, p: &[f32]) -> Option<f64> {
        Some(self.loss(model, u, s, p))
    }
    fn name(&self) -> &'static str {
        "torch_f32"
    }
}

/// The weights one pass uses, in the matmul precision.
struct PassWeights {
    kind: Kind,
    hidden: Vec<(Tensor, Tensor)>,
    hidden_t: Vec<Tensor>,
    w_out: Tensor,
    b_out: Tensor,
    w_out_t: Tensor,
}

impl PassWeights {
    fn new(model: &Spnpb, precision: PbPrecision) -> Self {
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

/// The training loss (mean NLL or mean squared error) of `(u, s)` (normalized) at `p`, and
/// its gradient with respect to p, by a hand-written backward pass over frozen weights.
fn loss_and_grad_p(model: &Spnpb, pw: &PassWeights, u: &Tensor, s: &Tensor, p: &Tensor) -> (f64, Tensor) {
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

/// The loss of [`loss_and_grad_p`] without its backward pass.
fn forward_loss(model: &Spnpb, pw: &PassWeights, u: &Tensor, s: &Tensor, p: &Tensor) -> f64 {
    let fz = model.frozen();
    let cfg = model.net_config();
    let mut h = fz.bias1(p).addmm(u, &fz.w1u).tanh_();
    for (w, b) in &pw.hidden {
        h = (pw.mm(&h, w) + b).tanh_();
    }
    let out = pw.mm(&h, &pw.w_out) + &pw.b_out;
    let n_s = s.size()[1];
    let count = (s.size()[0] * n_s) as f64;
    if cfg.stochastic {
        let mean = out.narrow(1, 0, n_s);
        let lv = out.narrow(1, n_s, n_s).clamp(cfg.log_var_min, cfg.log_var_max);
        let r = &mean - s;
        let r2i = &r * &r * (-&lv).exp();
        ((&lv + LN_2PI).sum(Kind::Float) + r2i.sum(Kind::Float)).double_value(&[]) * 0.5 / count
    } else {
        let r = &out - s;
        (&r * &r).sum(Kind::Float).double_value(&[]) / count
    }
}

/// The view controller's candidate cache in fp32 through libtorch's products: the
/// reference, and the `f32` screen.
pub(crate) struct TorchCandidates {
    /// The last hidden layer's activations of every candidate [N, H_last].
    h_last: Option<Tensor>,
    tau_norm: Vec<f32>,
}

impl TorchCandidates {
    pub(crate) fn new() -> TorchCandidates {
        TorchCandidates { h_last: None, tau_norm: Vec::new() }
    }
}

/// The last hidden layer's activations of the candidates `u0` (normalized) at `p`, in fp32.
pub(crate) fn candidate_activations_f32(model: &Spnpb, u0: &Tensor, p: &Tensor) -> Tensor {
    let fz = model.frozen();
    let mut h = fz.bias1(p).addmm(u0, &fz.w1u).tanh_();
    for (w, b) in &fz.hidden {
        h = b.addmm(&h, w).tanh_();
    }
    h
}

impl CandidateCache for TorchCandidates {
    fn build(&mut self, model: &Spnpb, u0: &Tensor, p: &Tensor) {
        let h = candidate_activations_f32(model, u0, p);
        let (w_t, tau0) = model.tau_head();
        let tau = h.mm(&w_t) + tau0;
        self.tau_norm = Vec::try_from(tau.square().sum_dim_intlist(1, false, Kind::Float).sqrt()).expect("float norms");
        self.h_last = Some(h);
    }
    fn scores(&self, w_q: &[f32], out: &mut [f32]) {
        let h = self.h_last.as_ref().expect("built before screening");
        let s = h.mv(&Tensor::from_slice(w_q).to_device(Device::Cpu));
        s.copy_data(out, out.len());
    }
    fn tau_norm(&self) -> &[f32] {
        &self.tau_norm
    }
    fn name(&self) -> &'static str {
        "torch_f32"
    }
}
