//! The PB update's lane on AMX: the same forward and backward pass as the libtorch lane
//! (`pb_lanes::Lane`), with the products in `kernels::amx` (weights packed once) and every
//! elementwise step fused into the products' epilogues. Used where the CPU has AMX-BF16.
//!
//! Buffers hold bf16 activations with K padded to whole tiles; their padding columns stay
//! exactly 0 (zero weights and biases there give tanh(0) = 0 and zero gradients), and rows
//! past the lane's count are padded to 32 with finite values from earlier passes, whose
//! results are never read.

use tch::Tensor;

use super::kernels::amx::{self, a_stride, round_up, Aligned, PackedB};
use super::kernels::avx512 as k;
use crate::spnpb::Spnpb;
use crate::store::N_U;

struct Layer {
    /// `x @ W` and, for the backward pass, `g @ Wᵀ`.
    fwd: PackedB,
    bwd: PackedB,
    /// Bias padded to `fwd.np`.
    bias: Vec<f32>,
}

/// The packed weights, built once per updater and shared by its lanes.
pub(super) struct AmxWeights {
    /// First layer, u part, row-major [N_u, h1].
    w1u: Vec<f32>,
    h1: usize,
    /// The hidden layers after the first.
    layers: Vec<Layer>,
    out_fwd: PackedB,
    out_bwd: PackedB,
    /// Output bias: means and log-variances (each padded to 16) or, without the variance
    /// head, the means padded to 32.
    bias_m: Vec<f32>,
    bias_l: Vec<f32>,
    stochastic: bool,
    /// Widths of the hidden layers, padded to whole blocks (np).
    np: Vec<usize>,
}

pub(super) struct AmxLane {
    w: std::sync::Arc<AmxWeights>,
    /// Per hidden layer: activations (bf16, row stride `a_stride(np)`), 1 − t² (row stride
    /// np), and backward products × (1 − t²) (bf16, as activations).
    h: Vec<Aligned>,
    d: Vec<Vec<f32>>,
    gb: Vec<Aligned>,
    g_out: Aligned,
    max_rows: usize,
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.reshape([-1])).expect("float tensor")
}

impl AmxWeights {
    /// Packs `model`'s weights. Needs `amx::available()` to be used.
    pub(super) fn new(model: &Spnpb) -> AmxWeights {
        let fz = model.frozen();
        let cfg = model.net_config();
        let w1u = to_vec(&fz.w1u);
        let h1 = fz.b1.size()[0] as usize;
        let mut widths = vec![h1];
        let mut layers = vec![];
        for (w, b) in &fz.hidden {
            let (n_in, n_out) = (w.size()[0] as usize, w.size()[1] as usize);
            let wv = to_vec(w);
            let at = |k: usize, n: usize| if k < n_in && n < n_out { wv[k * n_out + n] } else { 0.0 };
            let fwd = PackedB::from_fn(n_in, n_out, at);
            let bwd = PackedB::from_fn(n_out, n_in, |k, n| at(n, k));
            let mut bias = to_vec(b);
            bias.resize(fwd.np, 0.0);
            layers.push(Layer { fwd, bwd, bias });
            widths.push(n_out);
        }
        let h_last = *widths.last().expect("a hidden layer");
        let n_out = fz.w_out.size()[1] as usize;
        let wo = to_vec(&fz.w_out);
        let bo = to_vec(&fz.b_out);
        let stochastic = cfg.stochastic;
        // Output columns in buffer order: with the variance head, tile pairs (means of 16
        // dimensions, their log-variances), so that one block holds both halves of the NLL.
        let (n_buf, src): (usize, Box<dyn Fn(usize) -> Option<usize>>) = if stochastic {
            let ns = n_out / 2;
            let n_buf = 2 * round_up(ns, 16);
            let src = move |c: usize| {
                let (tile, j) = (c / 16, c % 16);
                let dim = 16 * (tile / 2) + j;
                (dim < ns).then_some(if tile % 2 == 0 { dim } else { ns + dim })
            };
            (n_buf, Box::new(src))
        } else {
            (n_out, Box::new(move |c: usize| (c < n_out).then_some(c)))
        };
        let at = |k: usize, c: usize| match src(c) {
            Some(col) if k < h_last => wo[k * n_out + col],
            _ => 0.0,
        };
        let out_fwd = PackedB::from_fn(h_last, n_buf, at);
        let out_bwd = PackedB::from_fn(n_buf, h_last, |k, n| at(n, k));
        let (bias_m, bias_l) = if stochastic {
            let ns = n_out / 2;
            let mut m = bo[..ns].to_vec();
            let mut l = bo[ns..].to_vec();
            m.resize(round_up(ns, 16) + 16, 0.0);
            l.resize(round_up(ns, 16) + 16, 0.0);
            (m, l)
        } else {
            let mut m = bo.clone();
            m.resize(out_fwd.np, 0.0);
            (m, vec![])
        };
        let np = widths.iter().map(|&w| round_up(w, 32)).collect();
        AmxWeights { w1u, h1, layers, out_fwd, out_bwd, bias_m, bias_l, stochastic, np }
    }
}

impl AmxLane {
    /// A lane for up to `max_rows` rows over the shared weights `w`.
    pub(super) fn new(w: std::sync::Arc<AmxWeights>, max_rows: usize) -> AmxLane {
        let rp = round_up(max_rows.max(1), 32);
        let act = |width: usize| Aligned::zeros(rp * a_stride(width));
        AmxLane {
            h: w.np.iter().map(|&n| act(n)).collect(),
            d: w.np.iter().map(|&n| vec![0.0; rp * n]).collect(),
            gb: w.np.iter().map(|&n| act(n)).collect(),
            g_out: act(w.out_fwd.np),
            w,
            max_rows,
        }
    }

    /// As `pb_lanes::Lane::pass`: forward and backward over `u.len() / N_U` rows; returns the loss
    /// sum and Σ_rows ∂L/∂z₁ (gradients scaled by `ic`).
    pub(super) fn pass(
        &mut self,
        u: &[f32],
        s: &[f32],
        b1p: &[f32],
        ic: f32,
        (lv_min, lv_max, _): (f32, f32, bool),
    ) -> (f64, Vec<f64>) {
        let rows = u.len() / N_U;
        assert!(rows <= self.max_rows, "{rows} rows in a lane built for {}", self.max_rows);
        let ns = s.len() / rows.max(1);
        let w = &*self.w;
        let h1 = w.h1;
        let valid = |r0: usize| rows.saturating_sub(r0).min(32);
        // First layer: K = N_u is too small for tiles.
        {
            let (ld, np) = (a_stride(w.np[0]), w.np[0]);
            let (h, d) = (self.h[0].as_mut_slice(), &mut self.d[0]);
            for r in 0..rows {
                super::kernels::first_layer_fwd(
                    &u[r * N_U..(r + 1) * N_U],
                    &w.w1u,
                    b1p,
                    &mut h[r * ld..r * ld + h1],
                    &mut d[r * np..r * np + h1],
                );
            }
        }
        let last = w.layers.len();
        let mut total = 0.0;
        let mut acc = vec![0f32; w.np[0]];
        // SAFETY: (the products and epilogues below) AMX is available (the caller built
        // this lane only then); every A operand is one of this lane's buffers, padded to
        // whole blocks of rows and tiles of K with finite values; each epilogue writes rows
        // r0.. r0 + 32 of a buffer other than the one being read, within its padded size.
        unsafe {
            for (l, layer) in w.layers.iter().enumerate() {
                let (src, dst) = self.h.split_at_mut(l + 1);
                let (a, ld_a) = (src[l].as_slice(), a_stride(w.np[l]));
                let (hp, ld_h) = (dst[0].as_mut_slice().as_mut_ptr(), a_stride(w.np[l + 1]));
                let (dp, ld_d) = (self.d[l + 1].as_mut_ptr(), w.np[l + 1]);
                amx::gemm(a, ld_a, rows, &layer.fwd, |r0, c0, blk| {
                    k::tanh_block(
                        blk,
                        valid(r0),
                        c0,
                        &layer.bias,
                        hp.add(r0 * ld_h),
                        ld_h,
                        Some((dp.add(r0 * ld_d), ld_d)),
                    )
                });
            }
            let ld_g = a_stride(w.out_fwd.np);
            let gp = self.g_out.as_mut_slice().as_mut_ptr();
            let (a, ld_a) = (self.h[last].as_slice(), a_stride(w.np[last]));
            let sp = s.as_ptr();
            amx::gemm(a, ld_a, rows, &w.out_fwd, |r0, c0, blk| {
                let (sr, gr) = (sp.wrapping_add(r0 * ns), gp.add(r0 * ld_g));
                total += if w.stochastic {
                    k::nll_block(blk, valid(r0), c0, (&w.bias_m, &w.bias_l), sr, ns, (lv_min, lv_max, ic), gr, ld_g)
                } else {
                    k::mse_block(blk, valid(r0), c0, &w.bias_m, sr, ns, ic, gr, ld_g)
                };
            });
            // Backward: from the output down to the first layer's pre-activation.
            for i in (0..=last).rev() {
                let (lower, upper) = self.gb.split_at_mut(i + 1);
                let (a, ld_a, b) = if i == last {
                    (self.g_out.as_slice(), ld_g, &w.out_bwd)
                } else {
                    (upper[0].as_slice(), a_stride(w.np[i + 1]), &w.layers[i].bwd)
                };
                let (dp, ld_d) = (self.d[i].as_ptr(), w.np[i]);
                if i == 0 {
                    amx::gemm(a, ld_a, rows, b, |r0, c0, blk| {
                        k::mul_d_colsum_block(blk, valid(r0), c0, dp.add(r0 * ld_d), ld_d, &mut acc)
                    });
                } else {
                    let (gbp, ld_gb) = (lower[i].as_mut_slice().as_mut_ptr(), a_stride(w.np[i]));
                    amx::gemm(a, ld_a, rows, b, |r0, c0, blk| {
                        k::mul_d_block(blk, valid(r0), c0, dp.add(r0 * ld_d), ld_d, gbp.add(r0 * ld_gb), ld_gb)
                    });
                }
            }
        }
        (total, acc[..h1].iter().map(|&a| f64::from(a)).collect())
    }
}
