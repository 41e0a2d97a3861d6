//! The view controller's candidate cache in fp32 on the `gemm` kernels ([`F32Blocked`]): what
//! CPUs without native bf16 run (AVX2 x86_64, aarch64), in place of libtorch's products.
//!
//! The candidates go through the network in blocks of [`gemm::MC`] rows, each block through
//! every layer before the next starts, so a block's first activations (MC × 100 and
//! MC × 300 values) never leave L2: only the last layer is written out, since the screens
//! of the instructions at this p read it. Blocks are handed to `threads` threads from a
//! shared counter, so a core slowed by another process takes fewer. ‖τ̂‖ is taken from the
//! last layer while the block is still in cache.

use std::sync::atomic::{AtomicUsize, Ordering};

use tch::Tensor;

use super::gemm::{self, Epilogue, PackedB};
use super::{large_pass_threads, pass_threads, CandidateCache};
use crate::spnpb::Spnpb;

pub(crate) struct F32Blocked {
    /// First layer's u part [N_u, H1], packed.
    w1u: PackedB,
    n_u: usize,
    h1: usize,
    /// The hidden layers after the first, packed, with their biases.
    hidden: Vec<(PackedB, Vec<f32>)>,
    /// The τ̂ head folded to the last layer [H_last, 4], packed, and its offset.
    w_tau: PackedB,
    tau0: Vec<f32>,
    /// The last layer's activations of every candidate [N, H_last].
    h_last: Vec<f32>,
    tau_norm: Vec<f32>,
}

impl F32Blocked {
    pub(crate) fn new(model: &Spnpb) -> F32Blocked {
        let fz = model.frozen();
        let (n_u, h1) = (fz.w1u.size()[0] as usize, fz.w1u.size()[1] as usize);
        let hidden = fz.hidden.iter().map(|(w, b)| (PackedB::from_tensor(w), gemm::floats(b))).collect();
        let (w_t, tau0) = model.tau_head();
        F32Blocked {
            w1u: PackedB::from_tensor(&fz.w1u),
            n_u,
            h1,
            hidden,
            w_tau: PackedB::from_tensor(&w_t),
            tau0: gemm::floats(&tau0),
            h_last: Vec::new(),
            tau_norm: Vec::new(),
        }
    }

    fn last_width(&self) -> usize {
        self.hidden.last().map_or(self.h1, |(b, _)| b.n)
    }
}

/// One block's rows of the outputs (activations, ‖τ̂‖), taken once by the thread that runs it.
type Slot<'a> = std::sync::Mutex<Option<(&'a mut [f32], &'a mut [f32])>>;

/// One block's scratch: packed rows and the activations of the layers before the last.
#[derive(Default)]
struct Scratch {
    packed: Vec<f32>,
    layers: Vec<Vec<f32>>,
    tau: Vec<f32>,
}

impl F32Blocked {
    /// Rows `r0..r0 + m` of `u0` through the network into `h_out` (m × H_last) and `tn`.
    fn block(&self, u0: &[f32], bias1: &[f32], r0: usize, h_out: &mut [f32], tn: &mut [f32], sc: &mut Scratch) {
        let m = tn.len();
        let depth = self.hidden.len();
        sc.layers.resize_with(depth, Vec::new);
        // The first layer: p enters as its bias.
        if depth > 0 {
            sc.layers[0].resize(m * self.h1, 0.0);
        }
        let first: &mut [f32] = if depth == 0 { &mut *h_out } else { &mut sc.layers[0] };
        let u = &u0[r0 * self.n_u..(r0 + m) * self.n_u];
        gemm::gemm_rows(u, m, &self.w1u, Epilogue::BiasTanh(bias1), first, self.h1, &mut sc.packed);
        for (li, (b, bias)) in self.hidden.iter().enumerate() {
            let (before, after) = sc.layers.split_at_mut(li + 1);
            let input = &before[li];
            let out: &mut [f32] = if li + 1 == depth {
                &mut *h_out
            } else {
                after[0].resize(m * b.n, 0.0);
                &mut after[0]
            };
            gemm::gemm_rows(input, m, b, Epilogue::BiasTanh(bias), out, b.n, &mut sc.packed);
        }
        // ‖τ̂‖ from the 4-column head (padded to a panel: a small share of the block's work).
        let nt = self.tau0.len();
        sc.tau.resize(m * nt, 0.0);
        gemm::gemm_rows(h_out, m, &self.w_tau, Epilogue::Bias(&self.tau0), &mut sc.tau, nt, &mut sc.packed);
        for (t, row) in tn.iter_mut().zip(sc.tau.chunks_exact(nt)) {
            *t = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        }
    }
}

impl CandidateCache for F32Blocked {
    fn build(&mut self, model: &Spnpb, u0: &Tensor, p: &Tensor) {
        let fz = model.frozen();
        let bias1 = Vec::<f32>::try_from(fz.bias1(p).reshape([-1])).expect("float bias");
        let u = Vec::<f32>::try_from(u0.contiguous().reshape([-1])).expect("float candidates");
        let n = u.len() / self.n_u;
        let hl = self.last_width();
        let (mut h_last, mut tau_norm) = (std::mem::take(&mut self.h_last), std::mem::take(&mut self.tau_norm));
        h_last.resize(n * hl, 0.0);
        tau_norm.resize(n, 0.0);
        let blocks = n.div_ceil(gemm::MC);
        let threads = large_pass_threads().min(blocks).max(1);
        // Each block's rows of the outputs, handed out from a counter.
        let slots: Vec<Slot<'_>> = h_last
            .chunks_mut(gemm::MC * hl)
            .zip(tau_norm.chunks_mut(gemm::MC))
            .map(|x| std::sync::Mutex::new(Some(x)))
            .collect();
        let next = AtomicUsize::new(0);
        let this = &*self;
        let work = || {
            let mut sc = Scratch::default();
            loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= blocks {
                    break;
                }
                let (h, t) = slots[i].lock().unwrap_or_else(|e| e.into_inner()).take().expect("each block once");
                this.block(&u, &bias1, i * gemm::MC, h, t, &mut sc);
            }
        };
        std::thread::scope(|s| {
            for _ in 1..threads {
                s.spawn(work);
            }
            work();
        });
        drop(slots);
        (self.h_last, self.tau_norm) = (h_last, tau_norm);
    }

    fn scores(&self, w_q: &[f32], out: &mut [f32]) {
        gemm::dot_rows_par(&self.h_last, w_q, out, pass_threads());
    }

    fn tau_norm(&self) -> &[f32] {
        &self.tau_norm
    }

    fn name(&self) -> &'static str {
        "f32_blocked"
    }
}
