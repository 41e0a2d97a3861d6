//! A fused bias + tanh over bf16 activations, for the view controller's screening pass.
//!
//! libtorch's bf16 `tanh_` on 15M values takes longer than the bf16 matrix product that
//! produced them (it converts element by element); this pass reads each bf16 value once,
//! adds the bias and applies a rational tanh in fp32 (Eigen's `generic_fast_tanh_float`,
//! error < 1e-6, far below bf16's 4e-3 resolution), rounds back to bf16, and runs on
//! `threads` threads.

use tch::{Kind, Tensor};

const CLAMP: f32 = 7.905_311;
const A: [f32; 7] =
    [4.893_524_6e-3, 6.372_619_3e-4, 1.485_722_4e-5, 5.122_297e-8, -8.604_672e-11, 2.000_188e-13, -2.760_768_5e-16];
const B: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347_1e-4, 1.198_258_4e-6];

/// tanh by a rational function, accurate to about 1e-6 (fp32).
#[inline(always)]
pub fn fast_tanh(x: f32) -> f32 {
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let p = ((((((A[6] * x2 + A[5]) * x2 + A[4]) * x2 + A[3]) * x2 + A[2]) * x2 + A[1]) * x2 + A[0]) * x;
    let q = ((B[3] * x2 + B[2]) * x2 + B[1]) * x2 + B[0];
    p / q
}

#[inline(always)]
fn bf16_to_f32(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// Round to nearest even (inputs are finite here: tanh output lies in [−1, 1]).
#[inline(always)]
fn f32_to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

#[inline(always)]
fn rows_generic(data: &mut [u16], bias: &[f32]) {
    for row in data.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v = f32_to_bf16(fast_tanh(bf16_to_f32(*v) + b));
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
unsafe fn rows_avx512(data: &mut [u16], bias: &[f32]) {
    rows_generic(data, bias)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rows_avx2(data: &mut [u16], bias: &[f32]) {
    rows_generic(data, bias)
}

fn rows(data: &mut [u16], bias: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw") {
            // SAFETY: the CPU has the features the function was compiled for.
            return unsafe { rows_avx512(data, bias) };
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // SAFETY: as above.
            return unsafe { rows_avx2(data, bias) };
        }
    }
    rows_generic(data, bias)
}

/// `x ← bf16(tanh(x + bias))` in place for a contiguous bf16 CPU matrix `x` [N, H] and an
/// fp32 `bias` of H values.
pub fn bias_tanh_bf16_(x: &mut Tensor, bias: &[f32], threads: usize) {
    assert_eq!(x.kind(), Kind::BFloat16, "bias_tanh_bf16_ needs a bf16 tensor");
    assert!(x.is_contiguous() && x.device() == tch::Device::Cpu, "needs a contiguous CPU tensor");
    let size = x.size();
    assert!(size.len() == 2 && size[1] as usize == bias.len(), "shape {size:?} does not match {} biases", bias.len());
    let n = x.numel();
    if n == 0 {
        return;
    }
    // SAFETY: `x` is a contiguous CPU bf16 tensor of `n` elements (checked above), held
    // mutably for the duration of this call, so no one else reads or writes its storage.
    let data = unsafe { std::slice::from_raw_parts_mut(x.data_ptr() as *mut u16, n) };
    let h = bias.len();
    let rows_per = (size[0] as usize).div_ceil(threads.max(1));
    if threads <= 1 || n < 1 << 16 {
        rows(data, bias);
        return;
    }
    std::thread::scope(|s| {
        for chunk in data.chunks_mut(rows_per * h) {
            s.spawn(move || rows(chunk, bias));
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_tanh_is_accurate() {
        let mut worst = 0f32;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            worst = worst.max((fast_tanh(x) - x.tanh()).abs());
        }
        assert!(worst < 2e-6, "max error {worst}");
        assert_eq!(fast_tanh(50.0), fast_tanh(CLAMP));
        assert!((fast_tanh(50.0) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn fused_pass_matches_torch() {
        let x = Tensor::randn([1000, 77], (Kind::Float, tch::Device::Cpu)) * 3.0;
        let bias: Vec<f32> = (0..77).map(|i| (i as f32 - 38.0) * 0.05).collect();
        let want = (&x + Tensor::from_slice(&bias)).tanh();
        for threads in [1, 2, 3] {
            let mut xb = x.to_kind(Kind::BFloat16);
            bias_tanh_bf16_(&mut xb, &bias, threads);
            let err = (xb.to_kind(Kind::Float) - &want).abs().max().double_value(&[]);
            // bf16 input rounding (≤ 2⁻⁸ relative, through tanh' ≤ 1) plus output rounding.
            assert!(err < 0.03, "threads {threads}: max error {err}");
        }
    }
}
