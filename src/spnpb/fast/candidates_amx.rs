//! The fast view controller's per-p candidate cache on AMX: the hidden layers of all N_init
//! candidates at a new p, in bf16 products on tiles (`kernels::amx`, weights packed once
//! per model), with bias + tanh fused into each output block, and the last layer going
//! straight from the accumulators into what the screening pass reads: one byte per
//! activation (the code of `kernels::quantize_u8`, from the fp32 tanh instead of its bf16
//! rounding, so a code can differ by one step from the libtorch build's) and ‖τ̂‖ per
//! candidate. Nothing of the last layer is stored in bf16, and no elementwise pass re-reads
//! an activation matrix.
//!
//! Used for the default int8 screen where the CPU has AMX-BF16 ([`AmxCandidates`]);
//! elsewhere the same cache is built with libtorch's products (`candidates::TorchBf16`).

use super::kernels::amx::{self, a_stride, round_up, Aligned, PackedB};
use super::kernels::avx512::{self as k, LastLayerOut};
use super::{kernels, pass_threads, pool, CandidateCache};
use crate::spnpb::net::Frozen;
use crate::spnpb::Spnpb;

/// The candidate network's weights in the kernels' layouts, for one model.
struct CandidateNet {
    nu: usize,
    /// First layer, u part [nu, np[0]], zero in the padding columns.
    w1u: Vec<f32>,
    /// Widths of the hidden layers, padded to whole blocks.
    np: Vec<usize>,
    /// Hidden layers after the first: packed W and bias padded to the output's np.
    layers: Vec<(PackedB, Vec<f32>)>,
    /// Real width of the last hidden layer.
    n_last: usize,
    /// The folded τ̂ columns of the output layer, `wt[c·np_last + j]`, and τ̂'s offsets.
    wt: Vec<f32>,
    tau0: [f32; 4],
}

/// Activation buffers of the hidden layers but the last, rows padded to 32 (zero there).
struct CandidateBufs {
    rows: usize,
    h: Vec<Aligned>,
}

fn to_vec(t: &tch::Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.reshape([-1])).expect("float tensor")
}

impl CandidateNet {
    /// Packs `fz`'s hidden layers; `w_tau` [H_last, 4] and `tau0` fold the output layer's τ̂
    /// (see the controller's `Folded`). `None` where AMX is not available.
    fn new(fz: &Frozen, w_tau: &tch::Tensor, tau0: &tch::Tensor) -> Option<CandidateNet> {
        if !amx::available() {
            return None;
        }
        let nu = fz.w1u.size()[0] as usize;
        let h1 = fz.w1u.size()[1] as usize;
        let mut np = vec![round_up(h1, 32)];
        let w1 = to_vec(&fz.w1u);
        let mut w1u = vec![0f32; nu * np[0]];
        for i in 0..nu {
            w1u[i * np[0]..i * np[0] + h1].copy_from_slice(&w1[i * h1..(i + 1) * h1]);
        }
        let mut layers = Vec::new();
        for (w, b) in &fz.hidden {
            let (n_in, n_out) = (w.size()[0] as usize, w.size()[1] as usize);
            let wv = to_vec(w);
            let packed =
                PackedB::from_fn(n_in, n_out, |k, n| if k < n_in && n < n_out { wv[k * n_out + n] } else { 0.0 });
            let mut bias = to_vec(b);
            bias.resize(packed.np, 0.0);
            np.push(packed.np);
            layers.push((packed, bias));
        }
        if layers.is_empty() {
            return None;
        }
        let n_last = fz.hidden.last().map(|(w, _)| w.size()[1] as usize).expect("a hidden layer");
        let np_last = *np.last().expect("widths");
        let wtv = to_vec(w_tau);
        let mut wt = vec![0f32; 4 * np_last];
        for j in 0..n_last {
            for c in 0..4 {
                wt[c * np_last + j] = wtv[j * 4 + c];
            }
        }
        let t0 = to_vec(tau0);
        Some(CandidateNet { nu, w1u, np, layers, n_last, wt, tau0: [t0[0], t0[1], t0[2], t0[3]] })
    }

    /// The bytes [rows, H_last] and ‖τ̂‖ [rows] of the candidates `u` (normalized,
    /// [rows, nu]) at first-layer bias `b1p` (p folded in), into `h8` and `tau_norm`
    /// (resized); `bufs` is reused when it fits. With `two`, the rows split over this
    /// thread and the helper.
    fn build(
        &self,
        u: &[f32],
        b1p: &[f32],
        bufs: &mut Option<CandidateBufs>,
        h8: &mut Vec<u8>,
        tau_norm: &mut Vec<f32>,
        two: bool,
    ) {
        let rows = u.len() / self.nu;
        let rp = round_up(rows.max(1), 32);
        if bufs.as_ref().is_none_or(|b| b.rows != rows) {
            let h = self.np[..self.np.len() - 1].iter().map(|&n| Aligned::zeros(rp * a_stride(n))).collect();
            *bufs = Some(CandidateBufs { rows, h });
        }
        let bufs = bufs.as_mut().expect("just built");
        h8.resize(rows * self.n_last, 0);
        tau_norm.resize(rows, 0.0);
        let mut b1 = b1p.to_vec();
        b1.resize(self.np[0], 0.0);
        let mut hs: Vec<&mut [u16]> = bufs.h.iter_mut().map(|a| a.as_mut_slice()).collect();
        // A multiple of 32 rows in the first part: its products then read only its own rows.
        let half = round_up(rows / 2, 32);
        if !two || rows < 64 || half >= rows {
            return self.part(u, &b1, hs, h8, tau_norm);
        }
        let (mut ha, mut hb) = (Vec::new(), Vec::new());
        for (h, &n) in hs.drain(..).zip(&self.np) {
            let (a, b) = h.split_at_mut(half * a_stride(n));
            ha.push(a);
            hb.push(b);
        }
        let (ua, ub) = u.split_at(half * self.nu);
        let (h8a, h8b) = h8.split_at_mut(half * self.n_last);
        let (ta, tb) = tau_norm.split_at_mut(half);
        let b1 = &b1;
        pool::join(|| self.part(ua, b1, ha, h8a, ta), || self.part(ub, b1, hb, h8b, tb));
    }

    /// [`CandidateNet::build`] for one range of rows: `h` are that range's rows of the
    /// activation buffers, with at least `round_up(rows, 32)` rows each (the padding rows
    /// zero).
    fn part(&self, u: &[f32], b1p: &[f32], mut h: Vec<&mut [u16]>, h8: &mut [u8], tau_norm: &mut [f32]) {
        let rows = u.len() / self.nu;
        let valid = |r0: usize| rows.saturating_sub(r0).min(32);
        // SAFETY: AMX (and so AVX-512) is available: `new` returned a net only then. Every
        // A operand is an activation buffer with K padded to whole tiles and at least
        // `round_up(rows, 32)` rows of finite values (zero-initialized, then bf16 results);
        // every epilogue writes the `valid` rows of its block, within this range's slices.
        unsafe {
            k::first_layer_bf16(u, self.nu, &self.w1u, b1p, h[0], a_stride(self.np[0]));
            let last = self.layers.len() - 1;
            let mut acc = vec![0f32; 32 * 64];
            for (l, (w, bias)) in self.layers.iter().enumerate() {
                let (src, dst) = h.split_at_mut(l + 1);
                let (a, lda) = (&*src[l], a_stride(self.np[l]));
                if l < last {
                    let (hp, ldh) = (dst[0].as_mut_ptr(), a_stride(self.np[l + 1]));
                    amx::gemm(a, lda, rows, w, |r0, c0, blk| {
                        k::tanh_block(blk, valid(r0), c0, bias, hp.add(r0 * ldh), ldh, None)
                    });
                } else {
                    let (h8p, tp, ap) = (h8.as_mut_ptr(), tau_norm.as_mut_ptr(), acc.as_mut_ptr());
                    amx::gemm(a, lda, rows, w, |r0, c0, blk| {
                        let out = LastLayerOut {
                            n: self.n_last,
                            h8: h8p.add(r0 * self.n_last),
                            wt: self.wt.as_ptr(),
                            np: self.np[l + 1],
                            tau0: self.tau0,
                            acc: ap,
                            tau_norm: tp.add(r0),
                        };
                        k::last_u8_block(blk, valid(r0), c0, bias, &out)
                    });
                }
            }
        }
    }
}

/// The int8 candidate cache built on AMX tiles.
pub(crate) struct AmxCandidates {
    net: CandidateNet,
    bufs: Option<CandidateBufs>,
    pub(super) h8: Vec<u8>,
    tau_norm: Vec<f32>,
}

impl AmxCandidates {
    /// `None` where AMX is not available.
    pub(crate) fn new(model: &Spnpb) -> Option<AmxCandidates> {
        let (w_tau, tau0) = model.tau_head();
        let net = CandidateNet::new(model.frozen(), &w_tau, &tau0)?;
        Some(AmxCandidates { net, bufs: None, h8: Vec::new(), tau_norm: Vec::new() })
    }
}

impl CandidateCache for AmxCandidates {
    fn build(&mut self, model: &Spnpb, u0: &tch::Tensor, p: &tch::Tensor) {
        let b1p = Vec::<f32>::try_from(model.frozen().bias1(p)).expect("float bias");
        // SAFETY: `u0` is a contiguous fp32 CPU tensor that nothing writes meanwhile.
        let u = unsafe { kernels::slice_of::<f32>(u0, tch::Kind::Float) };
        self.net.build(u, &b1p, &mut self.bufs, &mut self.h8, &mut self.tau_norm, pass_threads() >= 2);
    }
    fn scores(&self, w_q: &[f32], out: &mut [f32]) {
        kernels::U8Dot::new(w_q).rows_par(&self.h8, out, pass_threads());
    }
    fn tau_norm(&self) -> &[f32] {
        &self.tau_norm
    }
    fn name(&self) -> &'static str {
        "amx_int8"
    }
}
