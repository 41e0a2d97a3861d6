//! The network `(ŝ, log σ̂) = h(u, p)` and its losses.
//!
//! Two forms of the same weights: [`Net`], the trainable tch module (autograd, `adam`), and
//! [`Frozen`], detached copies laid out for hand-written forward/backward passes (the PB
//! updater and the view controller), which never build an autograd graph over W.

use serde::{Deserialize, Serialize};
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
            h = mixed_linear(l, &h, kind);
            if i < last {
                h = h.tanh();
            }
        }
        h
    }

    /// The training forward pass for `loss`: [`Net::forward_mixed`], except that under
    /// [`StochasticLoss::Faithful`] the log-variance columns are computed from the last hidden
    /// layer with its gradient stopped, so the shared layers learn from the mean's loss only
    /// (Stirn et al. 2023). Without a variance head (output width `n_s`) it is the plain pass.
    pub fn forward_train(&self, x: &Tensor, kind: Kind, loss: StochasticLoss, n_s: i64) -> Tensor {
        let last = self.layers.len() - 1;
        if loss != StochasticLoss::Faithful || self.layers[last].ws.size()[0] != 2 * n_s {
            return self.forward_mixed(x, kind);
        }
        let mut h = x.shallow_clone();
        for l in &self.layers[..last] {
            h = mixed_linear(l, &h, kind).tanh();
        }
        // The output layer in two halves (rows of W): each half's product once, so the split
        // costs no more than the plain layer.
        let out = &self.layers[last];
        let b = out.bs.as_ref().expect("linear has a bias");
        let mean = mixed_product(&h, &out.ws.narrow(0, 0, n_s), Some(&b.narrow(0, 0, n_s)), kind);
        let lv = mixed_product(&h.detach(), &out.ws.narrow(0, n_s, n_s), Some(&b.narrow(0, n_s, n_s)), kind);
        Tensor::cat(&[mean, lv], 1)
    }
}

/// One linear layer with its product in `kind` (see [`Net::forward_mixed`]).
fn mixed_linear(l: &nn::Linear, h: &Tensor, kind: Kind) -> Tensor {
    if kind == Kind::Float {
        return l.forward(h);
    }
    mixed_product(h, &l.ws, l.bs.as_ref(), kind)
}

/// `h · wᵀ + b` with the product in `kind` (fp32 in and out).
fn mixed_product(h: &Tensor, w: &Tensor, b: Option<&Tensor>, kind: Kind) -> Tensor {
    let y = if kind == Kind::Float {
        h.matmul(&w.tr())
    } else {
        h.to_kind(kind).mm(&w.to_kind(kind).tr()).to_kind(Kind::Float)
    };
    match b {
        Some(b) => y + b,
        None => y,
    }
}

/// The loss the stochastic variants train on (the variants without ST always train on the
/// squared error).
///
/// The paper's Gaussian NLL scales each residual's gradient on the mean by 1/σ̂: where the
/// predicted variance is large the mean learns slowly and under-fits (Seitzer et al., "On
/// the Pitfalls of Heteroscedastic Uncertainty Estimation with Probabilistic Neural
/// Networks", ICLR 2022). The other two keep the variance head and remove that scaling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StochasticLoss {
    /// The paper's loss: `½·ln(2π σ̂) + (ŝ − s)² / (2 σ̂)`.
    Nll,
    /// β-NLL (Seitzer et al. 2022): each element's NLL weighted by `σ̂^β` with the weight's
    /// gradient stopped. β = 0 is the NLL; β = 1 gives the mean the squared error's
    /// gradient (halved); the authors recommend β = 0.5.
    BetaNll,
    /// The mean fitted by the squared error and the variance by the NLL of the stopped mean,
    /// the variance head reading the last hidden layer with its gradient stopped (Stirn et
    /// al., "Faithful Heteroscedastic Regression with Neural Networks", AISTATS 2023): the
    /// mean is what the squared error alone would fit.
    Faithful,
}

impl StochasticLoss {
    /// A short name for reports and variant labels.
    pub fn label(self) -> &'static str {
        match self {
            StochasticLoss::Nll => "NLL",
            StochasticLoss::BetaNll => "β-NLL",
            StochasticLoss::Faithful => "faithful",
        }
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

/// The paper's loss ([`objective`] with [`StochasticLoss::Nll`]): mean over samples and
/// sensor dimensions of the Gaussian NLL (stochastic) or of the squared error (not
/// stochastic). The paper sums; the mean only rescales the learning rate and keeps it
/// independent of batch size and N_s.
pub fn loss(cfg: &NetConfig, out: &Tensor, target: &Tensor) -> Tensor {
    objective(cfg, StochasticLoss::Nll, 0.0, out, target)
}

/// The loss training minimizes, as a mean over samples and sensor dimensions: the
/// squared error without ST, else `loss` (β for [`StochasticLoss::BetaNll`]). For
/// [`StochasticLoss::Faithful`], `out` comes from [`Net::forward_train`] (elsewhere the
/// stopped gradients change nothing).
pub fn objective(cfg: &NetConfig, loss: StochasticLoss, beta: f64, out: &Tensor, target: &Tensor) -> Tensor {
    let n_s = target.size()[1];
    match (split_output(cfg, out, n_s), loss) {
        ((mean, None), _) => (mean - target).square().mean(Kind::Float),
        ((mean, Some(lv)), StochasticLoss::Nll) => gaussian_nll(&mean, &lv, target).mean(Kind::Float),
        ((mean, Some(lv)), StochasticLoss::BetaNll) => {
            let w = (&lv * beta).exp().detach();
            (gaussian_nll(&mean, &lv, target) * w).mean(Kind::Float)
        }
        ((mean, Some(lv)), StochasticLoss::Faithful) => {
            let mse = (&mean - target).square().mean(Kind::Float);
            mse + gaussian_nll(&mean.detach(), &lv, target).mean(Kind::Float)
        }
    }
}

/// Calibration of the predicted variance: the share of residuals `|ŝ − s|` within one and
/// within two predicted standard deviations, over every sample and sensor dimension (a
/// Gaussian gives 68.3 % and 95.4 %).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    pub within_1sigma: f64,
    pub within_2sigma: f64,
    /// Residuals counted (samples × sensor dimensions).
    pub n: usize,
}

/// [`Calibration`] of a stochastic output against targets (`None` without ST).
pub fn calibration(cfg: &NetConfig, out: &Tensor, target: &Tensor) -> Option<Calibration> {
    let n_s = target.size()[1];
    let (mean, lv) = split_output(cfg, out, n_s);
    let lv = lv?;
    let z = (mean - target).abs() * (lv * -0.5).exp();
    let share = |k: f64| z.le(k).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
    Some(Calibration { within_1sigma: share(1.0), within_2sigma: share(2.0), n: z.numel() })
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

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn setup() -> (nn::VarStore, Net, NetConfig, Tensor, Tensor) {
        tch::manual_seed(11);
        let cfg = NetConfig { hidden: vec![8, 6], n_p: 0, parametric_bias: false, ..NetConfig::default() };
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Net::new(&(vs.root() / "net"), 4, &cfg.hidden, 2 * 3);
        let x = Tensor::randn([16, 4], (Kind::Float, Device::Cpu));
        let s = Tensor::randn([16, 3], (Kind::Float, Device::Cpu));
        (vs, net, cfg, x, s)
    }

    /// Gradients of every weight after `loss` on the batch, by name.
    fn grads(vs: &nn::VarStore, loss: Tensor) -> Vec<(String, Tensor)> {
        for (_, mut v) in vs.variables() {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
            let _ = v.requires_grad_(true);
        }
        loss.backward();
        let mut out: Vec<(String, Tensor)> = vs.variables().into_iter().map(|(k, v)| (k, v.grad().copy())).collect();
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[])
    }

    #[test]
    fn beta_nll_at_beta_0_is_the_paper_nll() {
        let (vs, net, cfg, x, s) = setup();
        let out = net.forward(&x);
        let a = objective(&cfg, StochasticLoss::BetaNll, 0.0, &out, &s);
        let b = objective(&cfg, StochasticLoss::Nll, 0.0, &out, &s);
        assert!((a.double_value(&[]) - b.double_value(&[])).abs() < 1e-7);
        let ga = grads(&vs, objective(&cfg, StochasticLoss::BetaNll, 0.0, &net.forward(&x), &s));
        let gb = grads(&vs, objective(&cfg, StochasticLoss::Nll, 0.0, &net.forward(&x), &s));
        for ((k, a), (_, b)) in ga.iter().zip(&gb) {
            assert!(max_diff(a, b) < 1e-6, "{k}: gradients differ by {}", max_diff(a, b));
        }
    }

    /// β = 1 takes the variance out of the mean's gradient: on the mean it is half the
    /// squared error's, whatever σ̂ is; the NLL's is scaled by 1/σ̂.
    #[test]
    fn beta_nll_at_beta_1_gives_the_mean_the_squared_errors_gradient() {
        let (_vs, _net, cfg, _x, s) = setup();
        let mean = Tensor::randn([16, 3], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let lv = (Tensor::randn([16, 3], (Kind::Float, Device::Cpu)) * 2.0).set_requires_grad(true);
        let out = Tensor::cat(&[&mean, &lv], 1);
        objective(&cfg, StochasticLoss::BetaNll, 1.0, &out, &s).backward();
        let g_beta = mean.grad().copy();
        let mean2 = mean.detach().set_requires_grad(true);
        (&mean2 - &s).square().mean(Kind::Float).backward();
        assert!(max_diff(&(g_beta * 2.0), &mean2.grad()) < 1e-6);
        let mean3 = mean.detach().set_requires_grad(true);
        objective(&cfg, StochasticLoss::Nll, 0.0, &Tensor::cat(&[&mean3, &lv.detach()], 1), &s).backward();
        let expect = (&mean.detach() - &s) * (-lv.detach()).exp() / 48.0;
        assert!(max_diff(&mean3.grad(), &expect) < 1e-6, "the NLL's mean gradient is scaled by 1/σ̂");
    }

    /// The faithful split: the shared layers (and the mean's columns) learn from the squared
    /// error alone; only the variance's columns of the last layer see the NLL.
    #[test]
    fn faithful_trains_the_shared_layers_on_the_mean_error_only() {
        let (vs, net, cfg, x, s) = setup();
        let out = net.forward_train(&x, Kind::Float, StochasticLoss::Faithful, 3);
        let plain = net.forward(&x);
        assert!(max_diff(&out, &plain) < 1e-6, "the split changes gradients, not values");
        let gf = grads(&vs, objective(&cfg, StochasticLoss::Faithful, 0.0, &out, &s));
        let gm = grads(&vs, (net.forward(&x).narrow(1, 0, 3) - &s).square().mean(Kind::Float));
        for ((k, a), (_, b)) in gf.iter().zip(&gm) {
            if k.starts_with("net.l2.") {
                let (a, b) = (a.narrow(0, 0, 3), b.narrow(0, 0, 3));
                assert!(max_diff(&a, &b) < 1e-6, "{k}: mean columns differ by {}", max_diff(&a, &b));
            } else {
                assert!(max_diff(a, b) < 1e-6, "{k}: differs by {}", max_diff(a, b));
            }
        }
        let lv_rows = gf.iter().find(|(k, _)| k == "net.l2.weight").unwrap().1.narrow(0, 3, 3);
        assert!(lv_rows.abs().max().double_value(&[]) > 1e-6, "the variance head learns");
    }

    /// The variants without ST (PB, None) train on the squared error whatever `loss` says.
    #[test]
    fn faithful_without_a_variance_head_is_the_plain_pass() {
        let (_vs, _net, _cfg, x, s) = setup();
        let vs = nn::VarStore::new(Device::Cpu);
        let det = Net::new(&(vs.root() / "net"), 4, &[8, 6], 3);
        let cfg =
            NetConfig { stochastic: false, parametric_bias: false, n_p: 0, hidden: vec![8, 6], ..NetConfig::default() };
        let out = det.forward_train(&x, Kind::Float, StochasticLoss::Faithful, 3);
        assert!(max_diff(&out, &det.forward(&x)) < 1e-7);
        let mse = (det.forward(&x) - &s).square().mean(Kind::Float).double_value(&[]);
        let l = objective(&cfg, StochasticLoss::Faithful, 0.5, &out, &s).double_value(&[]);
        assert!((l - mse).abs() < 1e-7);
    }

    #[test]
    fn calibration_of_a_true_gaussian_is_68_and_95_percent() {
        let cfg = NetConfig { n_p: 0, parametric_bias: false, ..NetConfig::default() };
        tch::manual_seed(5);
        let s = Tensor::randn([20000, 4], (Kind::Float, Device::Cpu)) * 3.0;
        let out = Tensor::cat(
            &[
                Tensor::zeros([20000, 4], (Kind::Float, Device::Cpu)),
                Tensor::full([20000, 4], 9f64.ln(), (Kind::Float, Device::Cpu)),
            ],
            1,
        );
        let c = calibration(&cfg, &out, &s).unwrap();
        assert!((c.within_1sigma - 0.683).abs() < 0.01, "{c:?}");
        assert!((c.within_2sigma - 0.954).abs() < 0.01, "{c:?}");
        assert_eq!(c.n, 80000);
        let narrow = Tensor::cat(
            &[
                Tensor::zeros([20000, 4], (Kind::Float, Device::Cpu)),
                Tensor::zeros([20000, 4], (Kind::Float, Device::Cpu)),
            ],
            1,
        );
        assert!(calibration(&cfg, &narrow, &s).unwrap().within_1sigma < 0.3, "an overconfident σ̂ covers less");
        let det = NetConfig { stochastic: false, ..cfg };
        assert!(calibration(&det, &out, &s).is_none());
    }
}
