//! Adam (Kingma & Ba 2015, in PyTorch's formulation) over fp32 parameters, one fused pass
//! per tensor.
//!
//! libtorch's Adam runs about ten elementwise ops per parameter tensor per step, each a
//! full pass over the ~700k weights with its own dispatch; profiled on the 2-core reference
//! machine they took about a quarter of a training epoch. This reads and writes every
//! weight, gradient and moment once.

use tch::{Kind, Tensor};

use super::kernels::{slice_of, slice_of_mut};

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f32 = 1e-8;

struct Param {
    w: Tensor,
    lr: f64,
    m: Vec<f32>,
    v: Vec<f32>,
}

/// Adam with β = (0.9, 0.999), ε = 1e-8, no weight decay (libtorch's defaults, which the
/// trainer used before), a learning rate per tensor.
pub(crate) struct Adam {
    params: Vec<Param>,
    t: i32,
}

impl Adam {
    /// `params`: leaf fp32 CPU tensors that require grad, each with its learning rate.
    pub(crate) fn new(params: Vec<(Tensor, f64)>) -> Adam {
        let params = params
            .into_iter()
            .map(|(w, lr)| {
                assert!(w.kind() == Kind::Float && w.is_contiguous() && w.requires_grad(), "Adam needs fp32 leaves");
                let n = w.numel();
                Param { w, lr, m: vec![0.0; n], v: vec![0.0; n] }
            })
            .collect();
        Adam { params, t: 0 }
    }

    /// The gradients of `loss` with respect to the parameters, then one step. The gradients
    /// are returned by autograd rather than accumulated into `.grad` (which would cost a
    /// zeroing pass and an addition pass per tensor per step).
    pub(crate) fn backward_step(&mut self, loss: &Tensor) {
        let ws: Vec<&Tensor> = self.params.iter().map(|p| &p.w).collect();
        let grads = Tensor::run_backward(&[loss], &ws, false, false);
        self.step(&grads);
    }

    fn step(&mut self, grads: &[Tensor]) {
        self.t += 1;
        let bc1 = 1.0 - BETA1.powi(self.t);
        let inv_sqrt_bc2 = (1.0 / (1.0 - BETA2.powi(self.t)).sqrt()) as f32;
        let (b1, b2) = (BETA1 as f32, BETA2 as f32);
        for (p, g) in self.params.iter_mut().zip(grads) {
            if !g.defined() {
                continue;
            }
            // Autograd may hand back an expanded view (the gradient of a sum, say).
            let g = g.contiguous();
            let step = (p.lr / bc1) as f32;
            let mut w = p.w.detach();
            // SAFETY: `w` and `g` are distinct contiguous fp32 CPU tensors (a parameter and
            // its gradient; checked by `slice_of`), nothing else touches them during the
            // step, and `w` is a detached alias written outside autograd, as an optimizer's
            // in-place update is.
            let (ws, gs) = unsafe { (slice_of_mut::<f32>(&mut w, Kind::Float), slice_of::<f32>(&g, Kind::Float)) };
            for (((w, g), m), v) in ws.iter_mut().zip(gs).zip(&mut p.m).zip(&mut p.v) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *w -= step * *m / (v.sqrt() * inv_sqrt_bc2 + EPS);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::OptimizerConfig;

    /// The same steps as libtorch's Adam, to float rounding, with two learning rates. The
    /// loss keeps every gradient well away from 0 (where Adam's step m/√v flips sign with
    /// rounding, and any two implementations part).
    #[test]
    fn matches_libtorch_adam() {
        let cpu = (Kind::Float, tch::Device::Cpu);
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let a0 = Tensor::arange(2100, cpu).view([300, 7]).sin();
        let b0 = Tensor::arange(5, cpu) * 0.3;
        let a = vs.root().var_copy("a", &a0);
        let b = (vs.root() / "g1").set_group(1).var_copy("b", &b0);
        let mut theirs = tch::nn::Adam::default().build(&vs, 1e-2).unwrap();
        theirs.set_lr_group(1, 5e-2);
        let (a2, b2) = (a0.copy().set_requires_grad(true), b0.copy().set_requires_grad(true));
        let mut ours = Adam::new(vec![(a2.shallow_clone(), 1e-2), (b2.shallow_clone(), 5e-2)]);
        // |a − (a0 + 1)| ≥ 1 − 20 steps · 1e-2 and |b − (b0 − 2)| ≥ 2 − 20 · 5e-2.
        let (ta, tb) = (&a0 + 1.0, &b0 - 2.0);
        let loss =
            |a: &Tensor, b: &Tensor| (a - &ta).square().sum(Kind::Float) + (b - &tb).square().sum(Kind::Float) * 3.0;
        for _ in 0..20 {
            theirs.backward_step(&loss(&a, &b));
            ours.backward_step(&loss(&a2, &b2));
        }
        let diff = |x: &Tensor, y: &Tensor| (x - y).abs().max().double_value(&[]);
        assert!(diff(&a, &a2) < 1e-5, "a differs by {}", diff(&a, &a2));
        assert!(diff(&b, &b2) < 1e-5, "b differs by {}", diff(&b, &b2));
        // And the weights moved by Adam's steps (lr per step while m/√v ≈ 1).
        assert!((diff(&a2, &a0) - 0.2).abs() < 0.01, "a moved by {}", diff(&a2, &a0));
        assert!((diff(&b2, &b0) - 1.0).abs() < 0.05, "b moved by {}", diff(&b2, &b0));
    }
}
