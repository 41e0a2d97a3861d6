//! The view controller's candidate cache in bf16 through libtorch's products
//! ([`TorchBf16`]): each hidden layer a bf16 product into a reused buffer, bias + tanh in
//! one fused pass (`kernels`), ‖τ̂‖ from the last layer; for the int8 screen the last
//! layer is stored as one byte per value ([`kernels::quantize_u8`]) and screened by exact
//! integer dot products ([`kernels::U8Dot`], VNNI where the CPU has it).

use tch::{Device, Kind, Tensor};

use super::{kernels, pass_threads, CandidateCache};
use crate::spnpb::Spnpb;

pub(crate) struct TorchBf16 {
    /// Store the last layer as bytes (the int8 screen).
    int8: bool,
    /// bf16 copies of the hidden layers after the first, `(W [in, out], b)`.
    hidden: Vec<(Tensor, Vec<f32>)>,
    /// Activations of every layer, reused as buffers when p changes.
    layers: Vec<Tensor>,
    tau_norm: Vec<f32>,
    /// The last layer as bytes (int8 only).
    pub(super) h8: Vec<u8>,
}

impl TorchBf16 {
    pub(crate) fn new(model: &Spnpb, int8: bool) -> TorchBf16 {
        let hidden = model
            .frozen()
            .hidden
            .iter()
            .map(|(w, b)| (w.to_kind(Kind::BFloat16), Vec::<f32>::try_from(b).expect("float bias")))
            .collect();
        TorchBf16 { int8, hidden, layers: Vec::new(), tau_norm: Vec::new(), h8: Vec::new() }
    }

    fn h_last(&self) -> &Tensor {
        self.layers.last().expect("built before screening")
    }
}

impl CandidateCache for TorchBf16 {
    fn build(&mut self, model: &Spnpb, u0: &Tensor, p: &Tensor) {
        let fz = model.frozen();
        let n = u0.size()[0];
        if self.layers.first().is_none_or(|l| l.size()[0] != n) {
            let widths = std::iter::once(fz.w1u.size()[1]).chain(fz.hidden.iter().map(|(w, _)| w.size()[1]));
            self.layers = widths.map(|h| Tensor::empty([n, h], (Kind::BFloat16, Device::Cpu))).collect();
        }
        // The first layer (N_u + N_p inputs) is cheap: fp32, then stored in bf16.
        let h1 = fz.bias1(p).addmm(u0, &fz.w1u).tanh_();
        self.layers[0].copy_(&h1);
        drop(h1);
        let threads = pass_threads();
        for i in 0..self.hidden.len() {
            let (done, rest) = self.layers.split_at_mut(i + 1);
            let (w, b) = &self.hidden[i];
            let _ = done[i].mm_out(&rest[0], w);
            kernels::bias_tanh_bf16_(&mut rest[0], b, threads);
        }
        let (w_t, tau0) = model.tau_head();
        let last = self.h_last();
        let tau = last.mm(&w_t.to_kind(Kind::BFloat16)).to_kind(Kind::Float) + tau0;
        self.tau_norm = Vec::try_from(tau.square().sum_dim_intlist(1, false, Kind::Float).sqrt()).expect("float norms");
        if self.int8 {
            // SAFETY: the last layer is a contiguous bf16 tensor, only read here.
            let h = unsafe { kernels::slice_of::<u16>(self.layers.last().expect("hidden layers"), Kind::BFloat16) };
            self.h8.resize(h.len(), 0);
            kernels::quantize_u8_par(h, &mut self.h8, threads);
        }
    }
    fn scores(&self, w_q: &[f32], out: &mut [f32]) {
        if self.int8 {
            kernels::U8Dot::new(w_q).rows_par(&self.h8, out, pass_threads());
        } else {
            // SAFETY: the cache's bf16 activations are contiguous and only read here.
            let h = unsafe { kernels::slice_of::<u16>(self.h_last(), Kind::BFloat16) };
            kernels::dot_rows_bf16_par(h, w_q, out, pass_threads());
        }
    }
    fn tau_norm(&self) -> &[f32] {
        &self.tau_norm
    }
    fn name(&self) -> &'static str {
        if self.int8 {
            "torch_bf16_int8"
        } else {
            "torch_bf16"
        }
    }
}
