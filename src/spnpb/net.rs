//! The network `(ŝ, log σ̂) = h(u, p)` and its losses.
//!
//! Two forms of the same weights: [`Net`], the trainable tch module (autograd, `adam`), and
//! [`Frozen`], detached copies laid out for hand-written forward/backward passes (the PB
//! updater and the view controller), which never build an autograd graph over W.

use tch::{nn, nn::Module, Kind, Tensor};

use super::NetConfig;

/// ln(2π), the constant of the Gaussian log-likelihood.
pub const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// The trainable network: four fully-connected layers with tanh between them.
#[derive(Debug)]
pub struct Net {
    pub(crate) layers: Vec<nn::Linear>,
}

impl Net {
    /// Builds the layers {n_in, hidden…, n_out} under `vs` (names `l0`…`l3`).
    pub fn new(vs: &nn::Path, n_in: usize, hidden: &[usize], n_out: usize) -> Net {
        let mut dims = vec![n_in as i64];
        dims.extend(hidden.iter().map(|&h| h as i64));
        dims.push(n_out as i64);
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| nn::linear(vs / format!("l{i}"), w[0], w[1], Default::default()))
            .collect();
        Net { layers }
    }

    /// Raw output [B, n_out] for input [B, n_in].
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let last = self.layers.len() - 1;
        let mut h = x.shallow_clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h);
            if i < last {
                h = h.tanh();
            }
        }
        h
    }

    /// The same forward pass with the matrix products in `kind` (bf16: AMX where the CPU
    /// has it) on fp32 inputs and weights: each layer's input and weights are cast to
    /// `kind`, the product comes back as fp32, and bias, tanh and everything after stay
    /// fp32. Autograd flows through the casts, so the fp32 weights get fp32 gradients (the
    /// usual mixed-precision recipe).
    pub fn forward_mixed(&self, x: &Tensor, kind: Kind) -> Tensor {
        if kind == Kind::Float {
            return self.forward(x);
        }
        let last = self.layers.len() - 1;
        let mut h = x.shallow_clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = h.to_kind(kind).mm(&l.ws.to_kind(kind).tr()).to_kind(Kind::Float);
            if let Some(b) = &l.bs {
                h += b;
            }
            if i < last {
                h = h.tanh();
            }
        }
        h
    }
}

/// Elementwise Gaussian negative log-likelihood with variance `exp(log_var)`:
/// `-log P = ½·ln(2π σ̂) + (ŝ − s)² / (2 σ̂)`, the paper's `P` with σ̂ a variance.
pub fn gaussian_nll(mean: &Tensor, log_var: &Tensor, target: &Tensor) -> Tensor {
    let r = mean - target;
    (log_var + LN_2PI) * 0.5 + (&r * &r) * (-log_var).exp() * 0.5
}

/// Splits a raw output into mean and clamped log-variance (stochastic) or mean only.
pub fn split_output(cfg: &NetConfig, out: &Tensor, n_s: i64) -> (Tensor, Option<Tensor>) {
    if cfg.stochastic {
        let mean = out.narrow(1, 0, n_s);
        let lv = out.narrow(1, n_s, n_s).clamp(cfg.log_var_min, cfg.log_var_max);
        (mean, Some(lv))
    } else {
        (out.shallow_clone(), None)
    }
}

/// The training loss: mean over samples and sensor dimensions of the Gaussian NLL
/// (stochastic) or of the squared error (not stochastic). The paper sums; the mean only
/// rescales the learning rate and keeps it independent of batch size and N_s.
pub fn loss(cfg: &NetConfig, out: &Tensor, target: &Tensor) -> Tensor {
    let n_s = target.size()[1];
    match split_output(cfg, out, n_s) {
        (mean, Some(lv)) => gaussian_nll(&mean, &lv, target).mean(Kind::Float),
        (mean, None) => (mean - target).square().mean(Kind::Float),
    }
}

/// Detached weight copies, as `[in, out]` matrices for `x @ W`, with the first layer
/// split into its u and p parts. Built once per model; nothing here requires grad.
#[derive(Debug)]
pub struct Frozen {
    /// First layer, u part [N_u, h1], and its transpose [h1, N_u].
    pub w1u: Tensor,
    pub w1u_t: Tensor,
    /// First layer, p part [N_p, h1] (absent without parametric bias).
    pub w1p: Option<Tensor>,
    pub b1: Tensor,
    /// Hidden layers after the first, `(W [in, out], b [out])`.
    pub hidden: Vec<(Tensor, Tensor)>,
    /// Output layer [h_last, n_out] and bias.
    pub w_out: Tensor,
    pub b_out: Tensor,
    /// Transposed copies [out, in] of `hidden` and `w_out`, for the backward pass.
    pub hidden_t: Vec<Tensor>,
    pub w_out_t: Tensor,
}

impl Frozen {
    /// Copies `net`'s weights; `n_u` columns of the first layer belong to u.
    pub fn new(net: &Net, n_u: i64) -> Frozen {
        let _g = tch::no_grad_guard();
        let cp = |t: &Tensor| t.detach().copy().contiguous();
        let inw = |l: &nn::Linear| l.ws.detach().tr().contiguous();
        let first = &net.layers[0];
        let n_in = first.ws.size()[1];
        let w1 = inw(first);
        let w1u = w1.narrow(0, 0, n_u).contiguous();
        let w1p = (n_in > n_u).then(|| w1.narrow(0, n_u, n_in - n_u).contiguous());
        let n = net.layers.len();
        let hidden: Vec<_> =
            net.layers[1..n - 1].iter().map(|l| (inw(l), cp(l.bs.as_ref().expect("linear has a bias")))).collect();
        let hidden_t = net.layers[1..n - 1].iter().map(|l| cp(&l.ws)).collect();
        let last = &net.layers[n - 1];
        Frozen {
            w1u_t: w1u.tr().contiguous(),
            w1u,
            w1p,
            b1: cp(first.bs.as_ref().expect("linear has a bias")),
            hidden,
            w_out: inw(last),
            b_out: cp(last.bs.as_ref().expect("linear has a bias")),
            hidden_t,
            w_out_t: cp(&last.ws),
        }
    }

    /// First-layer bias with the p contribution folded in: `b1 + p·W1p` [h1].
    pub fn bias1(&self, p: &Tensor) -> Tensor {
        match &self.w1p {
            Some(w) => &self.b1 + p.matmul(w),
            None => self.b1.shallow_clone(),
        }
    }
}
