//! The PB update's pass in fp32 on the `gemm` kernels ([`GemmPass`]): what CPUs without
//! native bf16 run (AVX2 x86_64, aarch64), with [`TorchPass`](super::TorchPass) as its
//! test oracle.
//!
//! The same hand-written backward pass as the reference — forward through the frozen
//! weights, the loss's gradient at the output, back through the output layer and every
//! tanh, dL/dp = (Σ_rows g₁)·W1pᵀ — with every product on the register-blocked kernels,
//! the hidden layers' bias and tanh in the products' epilogue, and the loss and its
//! gradient in one pass over the outputs. The rows are split in two halves over the
//! caller and the `pool` helper when `threads` ≥ 2; the halves' sums are added in a fixed
//! order, so a result does not depend on timing.

use tch::Tensor;

use super::gemm::{self, Epilogue, PackedB};
use super::{kernels, pool, PbPass};
use crate::spnpb::net::LN_2PI;
use crate::spnpb::Spnpb;

pub(crate) struct GemmPass {
    n_u: usize,
    h1: usize,
    /// First layer's u part [N_u, H1] packed, its bias and its p part [N_p, H1] row-major.
    w1u: PackedB,
    b1: Vec<f32>,
    w1p: Vec<f32>,
    n_p: usize,
    /// Hidden layers after the first and the output layer, packed, with biases.
    fwd: Vec<(PackedB, Vec<f32>)>,
    /// Their transposes (for the backward products), packed; zero biases beside them.
    bwd: Vec<(PackedB, Vec<f32>)>,
    stochastic: bool,
    lv_min: f32,
    lv_max: f32,
    threads: usize,
}

/// One half's results: loss sum and Σ_rows g₁.
struct Half {
    loss: f64,
    g1_sum: Vec<f64>,
}

impl GemmPass {
    pub(crate) fn new(model: &Spnpb, threads: usize) -> GemmPass {
        let fz = model.frozen();
        let cfg = model.net_config();
        let (v, pack) = (gemm::floats, PackedB::from_tensor);
        let mut fwd: Vec<(PackedB, Vec<f32>)> = fz.hidden.iter().map(|(w, b)| (pack(w), v(b))).collect();
        fwd.push((pack(&fz.w_out), v(&fz.b_out)));
        let zero_bias = |b: PackedB| {
            let z = vec![0.0; b.n];
            (b, z)
        };
        let bwd = fz.hidden_t.iter().chain(std::iter::once(&fz.w_out_t)).map(|w| zero_bias(pack(w))).collect();
        let w1p = fz.w1p.as_ref().expect("PB model");
        GemmPass {
            n_u: fz.w1u.size()[0] as usize,
            h1: fz.w1u.size()[1] as usize,
            w1u: pack(&fz.w1u),
            b1: v(&fz.b1),
            w1p: v(w1p),
            n_p: w1p.size()[0] as usize,
            fwd,
            bwd,
            stochastic: cfg.stochastic,
            lv_min: cfg.log_var_min as f32,
            lv_max: cfg.log_var_max as f32,
            threads: threads.max(1),
        }
    }

    /// Rows `u` (n × N_u) and targets `s` (n × N_s) at the first layer's bias `bias1`.
    fn half(&self, u: &[f32], s: &[f32], n_s: usize, bias1: &[f32], count: f64, backward: bool) -> Half {
        let n = u.len() / self.n_u;
        let mut packed = Vec::new();
        // Activations of every hidden layer, the first included.
        let mut hs: Vec<Vec<f32>> = Vec::with_capacity(self.fwd.len());
        let mut h = vec![0f32; n * self.h1];
        gemm::gemm_rows(u, n, &self.w1u, Epilogue::BiasTanh(bias1), &mut h, self.h1, &mut packed);
        hs.push(h);
        let depth = self.fwd.len() - 1;
        for (b, bias) in &self.fwd[..depth] {
            let mut out = vec![0f32; n * b.n];
            gemm::gemm_rows(
                hs.last().expect("first layer"),
                n,
                b,
                Epilogue::BiasTanh(bias),
                &mut out,
                b.n,
                &mut packed,
            );
            hs.push(out);
        }
        let (bo, bias_o) = &self.fwd[depth];
        let mut out = vec![0f32; n * bo.n];
        gemm::gemm_rows(hs.last().expect("hidden layers"), n, bo, Epilogue::Bias(bias_o), &mut out, bo.n, &mut packed);
        // The loss and its gradient at the output, in place of the output.
        let mut loss = 0f64;
        if self.stochastic {
            let (ic, half) = (1.0 / count as f32, 0.5 / count as f32);
            for (row, sr) in out.chunks_exact_mut(2 * n_s).zip(s.chunks_exact(n_s)) {
                let (mean, lv) = row.split_at_mut(n_s);
                let mut acc = 0f32;
                for j in 0..n_s {
                    let raw = lv[j];
                    #[allow(clippy::manual_clamp)] // as `fast_tanh`: a vector loop
                    let l = raw.max(self.lv_min).min(self.lv_max);
                    let r = mean[j] - sr[j];
                    let inv = kernels::fast_exp(-l);
                    let r2i = r * r * inv;
                    acc += l + r2i;
                    mean[j] = r * inv * ic;
                    // The clamp passes no gradient where it is active.
                    let inside = raw >= self.lv_min && raw <= self.lv_max;
                    lv[j] = if inside { (1.0 - r2i) * half } else { 0.0 };
                }
                loss += acc as f64 + n_s as f64 * LN_2PI;
            }
            loss *= 0.5;
        } else {
            let ic = 2.0 / count as f32;
            for (row, sr) in out.chunks_exact_mut(n_s).zip(s.chunks_exact(n_s)) {
                let mut acc = 0f32;
                for (o, t) in row.iter_mut().zip(sr) {
                    let r = *o - t;
                    acc += r * r;
                    *o = r * ic;
                }
                loss += acc as f64;
            }
        }
        if !backward {
            return Half { loss, g1_sum: Vec::new() };
        }
        // Back through the output layer and every tanh: g ← (g·Wᵀ) ⊙ (1 − h²).
        let mut g = out;
        for (i, h) in hs.iter().enumerate().rev() {
            let (bt, zero) = &self.bwd[i];
            let mut next = vec![0f32; n * bt.n];
            gemm::gemm_rows(&g, n, bt, Epilogue::Bias(zero), &mut next, bt.n, &mut packed);
            for (x, hv) in next.iter_mut().zip(h) {
                *x *= 1.0 - hv * hv;
            }
            g = next;
        }
        let mut g1_sum = vec![0f64; self.h1];
        for row in g.chunks_exact(self.h1) {
            for (a, x) in g1_sum.iter_mut().zip(row) {
                *a += *x as f64;
            }
        }
        Half { loss, g1_sum }
    }
}

impl GemmPass {
    /// The loss (and with `backward`, Σ_rows g₁) over the rows, split in halves.
    fn run(&self, u: &Tensor, s: &Tensor, p: &[f32], backward: bool) -> (f64, Vec<f64>) {
        let uv = Vec::<f32>::try_from(u.contiguous().reshape([-1])).expect("float u");
        let sv = Vec::<f32>::try_from(s.contiguous().reshape([-1])).expect("float s");
        let n = uv.len() / self.n_u;
        let n_s = sv.len() / n.max(1);
        let mut bias1 = self.b1.clone();
        for (k, pk) in p.iter().enumerate() {
            for (b, w) in bias1.iter_mut().zip(&self.w1p[k * self.h1..(k + 1) * self.h1]) {
                *b += pk * w;
            }
        }
        let count = (n * n_s) as f64;
        // Halves of whole register blocks where the rows fill more than one.
        let split = if self.threads >= 2 && n >= 2 * gemm::MR { n.div_ceil(2 * gemm::MR) * gemm::MR } else { n };
        let (ua, ub) = uv.split_at(split * self.n_u);
        let (sa, sb) = sv.split_at(split * n_s);
        let half = |u: &[f32], s: &[f32]| self.half(u, s, n_s, &bias1, count, backward);
        let (a, b) = if split < n {
            pool::join(|| half(ua, sa), || half(ub, sb))
        } else {
            (half(ua, sa), Half { loss: 0.0, g1_sum: vec![0.0; if backward { self.h1 } else { 0 }] })
        };
        let g1 = a.g1_sum.iter().zip(&b.g1_sum).map(|(x, y)| x + y).collect();
        ((a.loss + b.loss) / count, g1)
    }
}

impl PbPass for GemmPass {
    fn loss_and_grad(&mut self, _: &Spnpb, u: &Tensor, s: &Tensor, p: &[f32]) -> (f64, Vec<f32>) {
        let (loss, g1) = self.run(u, s, p, true);
        let grad = (0..self.n_p)
            .map(|k| {
                let w = &self.w1p[k * self.h1..(k + 1) * self.h1];
                g1.iter().zip(w).map(|(g, w)| g * *w as f64).sum::<f64>() as f32
            })
            .collect();
        (loss, grad)
    }

    fn fp32_loss(&self, _: &Spnpb, u: &Tensor, s: &Tensor, p: &[f32]) -> Option<f64> {
        Some(self.run(u, s, p, false).0)
    }

    fn name(&self) -> &'static str {
        "gemm_f32"
    }
}
