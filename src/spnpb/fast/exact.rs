//! The fast view controller's exact fp32 scoring ([`Exact`]): the hidden layers from u at
//! a fixed p, the output layer folded for one instruction, the loss per row with its last
//! steps in plain Rust, batches split over the calling thread and the `pool` helper, and a
//! hand-written gradient (checked against autograd in `control`'s tests).

use tch::{Device, Kind, Tensor};

use super::{pass_threads, pool};
use crate::spnpb::net::Frozen;
use crate::store::N_TAU;

/// The fast method's exact fp32 evaluation: hidden layers from u at a fixed p, the folded
/// output layer and the loss. Holds handles (shallow copies) of the weights, movable to the
/// helper thread ([`pool::join`]) for half of a batch: both threads then read the same
/// tensors, which libtorch allows; nothing writes them while a controller lives.
pub(crate) struct Exact {
    w1u: Tensor,
    b1p: Tensor,
    hidden: Vec<(Tensor, Tensor)>,
    /// The folded output layer [H_last, 5] (see [`Folded`]).
    w_fold: Tensor,
    score0: f32,
    tau0: [f32; N_TAU],
    c_tau: f32,
}

/// The storage of a contiguous fp32 CPU tensor that nothing writes while the slice lives.
fn f32s(t: &Tensor) -> &[f32] {
    // SAFETY: `slice_of` checks kind, contiguity and device; the tensors passed here are
    // results or weights that are only read from here on.
    unsafe { super::kernels::slice_of::<f32>(t, Kind::Float) }
}

impl Exact {
    /// `w_fold` [H_last, 5]: the output layer folded for one instruction (column 0 the
    /// score, columns 1–4 τ̂), `score0` and `tau0` [4] their offsets; `b1p` the first
    /// layer's bias with p folded in.
    pub(crate) fn new(fz: &Frozen, w_fold: &Tensor, score0: f64, tau0: &Tensor, c_tau: f64, b1p: &Tensor) -> Exact {
        let mut t0 = [0f32; N_TAU];
        t0.copy_from_slice(f32s(tau0));
        Exact {
            w1u: fz.w1u.shallow_clone(),
            b1p: b1p.shallow_clone(),
            hidden: fz.hidden.iter().map(|(w, b)| (w.shallow_clone(), b.shallow_clone())).collect(),
            w_fold: w_fold.shallow_clone(),
            score0: score0 as f32,
            tau0: t0,
            c_tau: c_tau as f32,
        }
    }

    fn shallow(&self) -> Exact {
        Exact {
            w1u: self.w1u.shallow_clone(),
            b1p: self.b1p.shallow_clone(),
            hidden: self.hidden.iter().map(|(w, b)| (w.shallow_clone(), b.shallow_clone())).collect(),
            w_fold: self.w_fold.shallow_clone(),
            ..*self
        }
    }

    /// Activations of every hidden layer for normalized `u` [B, N_u].
    pub(crate) fn hidden(&self, u: &Tensor) -> Vec<Tensor> {
        let mut hs = Vec::with_capacity(self.hidden.len() + 1);
        hs.push(self.b1p.addmm(u, &self.w1u).tanh_());
        for (w, b) in &self.hidden {
            let next = b.addmm(hs.last().expect("first layer"), w).tanh_();
            hs.push(next);
        }
        hs
    }

    /// The losses of `u` [B, N_u] (call without grad): the controller's folded loss, with
    /// the last few steps per row in plain Rust instead of small tensor ops.
    pub(crate) fn losses(&self, u: &Tensor) -> Vec<f32> {
        let r = self.hidden(u).last().expect("hidden layers").mm(&self.w_fold);
        f32s(&r)
            .chunks_exact(1 + N_TAU)
            .map(|r| {
                let tn = (r[1..].iter().zip(&self.tau0).map(|(x, t)| (x + t) * (x + t)).sum::<f32>() + 1e-12).sqrt();
                tn * self.c_tau - (r[0] + self.score0)
            })
            .collect()
    }

    /// [`Exact::losses`], split over this thread and the helper for larger batches.
    pub(crate) fn losses_split(&self, u: &Tensor) -> Vec<f32> {
        let n = u.size()[0];
        if n < 32 || pass_threads() < 2 {
            return self.losses(u);
        }
        let h = n / 2;
        let (ua, ub) = (u.narrow(0, 0, h), u.narrow(0, h, n - h));
        let other = self.shallow();
        let (mut a, b) = pool::join(
            || self.losses(&ua),
            move || {
                // Grad mode is per thread; the caller's no-grad guard does not reach here.
                let _g = tch::no_grad_guard();
                other.losses(&ub)
            },
        );
        a.extend(b);
        a
    }

    /// ∂loss/∂u at the rows `u` [K, N_u], by hand: autograd's graph costs more than the
    /// arithmetic for the line search's few rows. The products have the shapes autograd
    /// uses in the plain procedure (a forward pass of these rows, then `grad · W` layer by
    /// layer with `fz`'s [out, in] copies), so the steps round as the plain procedure's do.
    pub(crate) fn grad(&self, fz: &Frozen, u: &Tensor) -> Tensor {
        let hs = self.hidden(u);
        let h = hs.last().expect("hidden layers");
        let tau = h.mm(&self.w_fold).narrow(1, 1, N_TAU as i64) + Tensor::from_slice(&self.tau0);
        let tn = (tau.square().sum_dim_intlist(1, true, Kind::Float) + 1e-12).sqrt();
        let d_score = Tensor::full([h.size()[0], 1], -1.0, (Kind::Float, Device::Cpu));
        let dr = Tensor::cat(&[d_score, tau * self.c_tau as f64 / tn], 1);
        let mut g = dr.mm(&self.w_fold.tr());
        for (i, h) in hs.iter().enumerate().rev() {
            let dz: Tensor = &g * (h * h * -1.0 + 1.0);
            g = dz.mm(if i == 0 { &fz.w1u_t } else { &fz.hidden_t[i - 1] });
        }
        g
    }
}
