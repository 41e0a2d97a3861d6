//! Fused elementwise passes over bf16 and fp32 buffers, for the bf16 hot paths (the view
//! controller's screening pass and the PB update).
//!
//! libtorch's bf16 elementwise ops convert element by element (its bf16 `tanh_` on 15M values
//! takes longer than the bf16 matrix product that produced them), and every small op costs
//! a dispatch. These passes read each value once and do the arithmetic in fp32: a rational
//! tanh (Eigen's `generic_fast_tanh_float`, error < 2e-6, far below bf16's 4e-3 resolution)
//! and a polynomial exp (relative error < 3e-7). The screening pass is compiled for
//! AVX-512 and AVX2 and picked at run time; the PB update's passes have hand-written
//! AVX-512 versions (`avx512`), with the portable code as the fallback. The view
//! controller's default screen reads one byte per activation ([`quantize_u8`], [`U8Dot`]):
//! exact integer dot products on AVX-512 VNNI, half the memory traffic of bf16.

use tch::{Kind, Tensor};

#[cfg(target_arch = "x86_64")]
pub(crate) mod amx;
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512;

const CLAMP: f32 = 7.905_311;
/// `fast_tanh`'s clamp and coefficients, for the vector kernels elsewhere (`gemm`).
pub(crate) const TANH_CLAMP: f32 = CLAMP;
pub(crate) const TANH_A: [f32; 7] = A;
pub(crate) const TANH_B: [f32; 4] = B;
const A: [f32; 7] =
    [4.893_524_6e-3, 6.372_619_3e-4, 1.485_722_4e-5, 5.122_297e-8, -8.604_672e-11, 2.000_188e-13, -2.760_768_5e-16];
const B: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347_1e-4, 1.198_258_4e-6];

/// tanh by a rational function, accurate to about 1e-6 (fp32).
#[inline(always)]
#[allow(clippy::manual_clamp)] // `clamp`'s argument check is not free in a vector loop
pub fn fast_tanh(x: f32) -> f32 {
    let x = x.max(-CLAMP).min(CLAMP);
    let x2 = x * x;
    let p = ((((((A[6] * x2 + A[5]) * x2 + A[4]) * x2 + A[3]) * x2 + A[2]) * x2 + A[1]) * x2 + A[0]) * x;
    let q = ((B[3] * x2 + B[2]) * x2 + B[1]) * x2 + B[0];
    p / q
}

/// e^x by range reduction to 2^n·e^r, |r| ≤ ln2/2, and a degree-6 polynomial; for
/// x in [−87, 88] (callers clamp), relative error < 3e-7.
#[inline(always)]
#[allow(clippy::manual_clamp)] // as in `fast_tanh`
pub fn fast_exp(x: f32) -> f32 {
    let x = x.max(-87.0).min(88.0);
    // Round to nearest by the 1.5·2²³ trick (`f32::round` is a libm call that blocks
    // vectorization); the integer n is then in the low mantissa bits of `t`.
    const MAGIC: f32 = 12_582_912.0;
    let t = x * std::f32::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    let ni = t.to_bits() as i32 - MAGIC.to_bits() as i32;
    // Cody–Waite: ln2 split in a part exact in fp32 and the rest.
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p =
        1.0 + r * (1.0 + r * (0.5 + r * (0.166_666_67 + r * (0.041_666_668 + r * (8.333_452e-3 + r * 1.388_94e-3)))));
    p * f32::from_bits(((ni + 127) as u32) << 23)
}

#[inline(always)]
pub fn bf16_to_f32(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// Round to nearest even (inputs are finite here: tanh output lies in [−1, 1]).
#[inline(always)]
pub fn f32_to_bf16(x: f32) -> u16 {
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
        if has_avx512() && is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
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

/// AVX-512 F, BW and VL: what every hand-written AVX-512 function here is compiled for.
#[cfg_attr(not(any(test, target_arch = "x86_64")), allow(dead_code))]
pub(crate) fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512bw")
            && is_x86_feature_detected!("avx512vl")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Defines `pub fn $name` with the generic body given here, which calls the hand-written
/// AVX-512 version of the same name in [`avx512`] instead when the CPU has AVX-512F/BW.
macro_rules! kernel {
    ($(#[$doc:meta])* fn $name:ident / $generic:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$doc])*
        pub fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            if has_avx512() {
                // SAFETY: the CPU has the features the AVX-512 version was compiled for,
                // and it reads and writes only within the slices it is given.
                return unsafe { avx512::$name($($arg),*) };
            }
            $generic($($arg),*)
        }

        /// The portable version (what runs without AVX-512).
        #[allow(dead_code)] // called directly only by the tests on AVX-512 machines
        fn $generic($($arg: $ty),*) $(-> $ret)? $body
    };
}

/// Lane width of the explicit accumulators (one AVX-512 register of fp32).
const L: usize = 16;

kernel! {
    /// Forward through one tanh layer: `t = tanh(z + bias)` row by row (`z` bf16 [N, H]);
    /// writes `t` as bf16 for the next product and `1 − t²` (fp32) for the backward pass.
    fn tanh_fwd_bf16 / tanh_fwd_bf16_generic(z: &[u16], bias: &[f32], h: &mut [u16], d: &mut [f32]) {
        let w = bias.len();
        for ((zr, hr), dr) in z.chunks_exact(w).zip(h.chunks_exact_mut(w)).zip(d.chunks_exact_mut(w)) {
            for (((zv, b), hv), dv) in zr.iter().zip(bias).zip(hr.iter_mut()).zip(dr.iter_mut()) {
                let t = fast_tanh(bf16_to_f32(*zv) + b);
                *hv = f32_to_bf16(t);
                *dv = 1.0 - t * t;
            }
        }
    }
}

kernel! {
    /// The first layer from its inputs: `t = tanh(bias + x·W)` for `x` [N, K] and `w`
    /// [K, H] (fp32, K small: the N_u = 4 commanded angles); writes `t` as bf16 and `1 − t²`.
    fn first_layer_fwd / first_layer_fwd_generic(x: &[f32], w: &[f32], bias: &[f32], h: &mut [u16], d: &mut [f32]) {
        let hw = bias.len();
        let kk = w.len() / hw;
        let mut z = vec![0f32; hw];
        for ((xr, hr), dr) in x.chunks_exact(kk).zip(h.chunks_exact_mut(hw)).zip(d.chunks_exact_mut(hw)) {
            z.copy_from_slice(bias);
            for (xv, wr) in xr.iter().zip(w.chunks_exact(hw)) {
                z.iter_mut().zip(wr).for_each(|(zv, wv)| *zv += xv * wv);
            }
            for ((zv, hv), dv) in z.iter().zip(hr.iter_mut()).zip(dr.iter_mut()) {
                let t = fast_tanh(*zv);
                *hv = f32_to_bf16(t);
                *dv = 1.0 - t * t;
            }
        }
    }
}

kernel! {
    /// Backward through a tanh: `g_out = bf16(g · (1 − t²))`.
    fn mul_d_bf16 / mul_d_bf16_generic(g: &[u16], d: &[f32], g_out: &mut [u16]) {
        for ((gv, dv), ov) in g.iter().zip(d).zip(g_out.iter_mut()) {
            *ov = f32_to_bf16(bf16_to_f32(*gv) * dv);
        }
    }
}

kernel! {
    /// Backward through the first tanh, summed over rows: `Σ_rows g · (1 − t²)` [H].
    fn mul_d_colsum / mul_d_colsum_generic(g: &[u16], d: &[f32], out: &mut [f64]) {
        let w = out.len();
        let mut acc = vec![0f32; w];
        for (gr, dr) in g.chunks_exact(w).zip(d.chunks_exact(w)) {
            for ((a, gv), dv) in acc.iter_mut().zip(gr).zip(dr) {
                *a += bf16_to_f32(*gv) * dv;
            }
        }
        out.iter_mut().zip(&acc).for_each(|(o, a)| *o = *a as f64);
    }
}

kernel! {
    /// Gaussian NLL of raw outputs `out` (bf16 [N, 2·S]: mean, log-variance; plus `bias`)
    /// against `s` (fp32 [N, S]), log-variance clamped to [lv_min, lv_max]. Writes the
    /// gradient of the loss sum scaled by `ic` (1 / the element count of the whole batch,
    /// for the mean) as bf16 into `g` [N, 2·S] (zero where the clamp is active) and returns
    /// Σ (log σ̂² + r²/σ̂²); the mean NLL is ½·(that / count + ln 2π).
    fn nll_grad / nll_grad_generic(out: &[u16], bias: &[f32], s: &[f32], lv_min: f32, lv_max: f32, ic: f32, g: &mut [u16]) -> f64 {
        let ns = bias.len() / 2;
        let (bm, bl) = bias.split_at(ns);
        let mut total = 0f64;
        for ((orow, srow), grow) in out.chunks_exact(2 * ns).zip(s.chunks_exact(ns)).zip(g.chunks_exact_mut(2 * ns)) {
            let (om, ol) = orow.split_at(ns);
            let (gm, gl) = grow.split_at_mut(ns);
            let mut acc = [0f32; L];
            // Zipped chunks, no indexing: bounds checks would block vectorization.
            let mean_parts = om.chunks(L).zip(bm.chunks(L)).zip(gm.chunks_mut(L));
            let lv_parts = ol.chunks(L).zip(bl.chunks(L)).zip(gl.chunks_mut(L));
            for ((((omc, bmc), gmc), ((olc, blc), glc)), sc) in mean_parts.zip(lv_parts).zip(srow.chunks(L)) {
                let means = omc.iter().zip(bmc).zip(gmc.iter_mut());
                let lvs = olc.iter().zip(blc).zip(glc.iter_mut());
                for ((((om_v, bm_v), gm_v), ((ol_v, bl_v), gl_v)), (sv, a)) in means.zip(lvs).zip(sc.iter().zip(acc.iter_mut())) {
                    let mu = bf16_to_f32(*om_v) + bm_v;
                    let raw = bf16_to_f32(*ol_v) + bl_v;
                    let lv = raw.max(lv_min).min(lv_max);
                    let inv = fast_exp(-lv);
                    let r = mu - sv;
                    let r2i = r * r * inv;
                    *a += lv + r2i;
                    *gm_v = f32_to_bf16(r * inv * ic);
                    let inside = raw >= lv_min && raw <= lv_max;
                    *gl_v = f32_to_bf16(if inside { 0.5 * (1.0 - r2i) * ic } else { 0.0 });
                }
            }
            total += acc.iter().map(|&a| a as f64).sum::<f64>();
        }
        total
    }
}

kernel! {
    /// Squared error of raw outputs `out` (bf16 [N, S], plus `bias`) against `s`; the
    /// gradient of the sum scaled by `ic` as bf16 into `g`; returns the sum of squares.
    fn mse_grad / mse_grad_generic(out: &[u16], bias: &[f32], s: &[f32], ic: f32, g: &mut [u16]) -> f64 {
        let ns = bias.len();
        let mut total = 0f64;
        for ((orow, srow), grow) in out.chunks_exact(ns).zip(s.chunks_exact(ns)).zip(g.chunks_exact_mut(ns)) {
            let mut acc = [0f32; L];
            for (((oc, bc), sc), gc) in orow.chunks(L).zip(bias.chunks(L)).zip(srow.chunks(L)).zip(grow.chunks_mut(L)) {
                for ((((o, b), sv), g), a) in oc.iter().zip(bc).zip(sc).zip(gc.iter_mut()).zip(acc.iter_mut()) {
                    let r = bf16_to_f32(*o) + b - sv;
                    *a += r * r;
                    *g = f32_to_bf16(2.0 * r * ic);
                }
            }
            total += acc.iter().map(|&a| a as f64).sum::<f64>();
        }
        total
    }
}

/// `out[i] = Σ_j bf16(h[i, j]) · w[j]` for a row-major bf16 matrix `h` [N, w.len()].
pub fn dot_rows_bf16(h: &[u16], w: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx512() {
        // SAFETY: the CPU has AVX-512F/BW (checked), and the function reads within the
        // slices it is given.
        return unsafe { dot_rows_bf16_avx512(h, w, out) };
    }
    let k = w.len();
    for (row, o) in h.chunks_exact(k).zip(out.iter_mut()) {
        *o = row.iter().zip(w).map(|(hv, wv)| bf16_to_f32(*hv) * wv).sum();
    }
}

/// Explicit AVX-512: the compiler's auto-vectorization of this reduction spills its
/// accumulators and runs several times slower.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn dot_rows_bf16_avx512(h: &[u16], w: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let k = w.len();
    let wp = w.as_ptr();
    // bf16 → fp32: widen 16 u16 to u32 lanes and shift into the high half.
    let load = |p: *const u16| {
        _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(_mm256_loadu_si256(p as *const __m256i))))
    };
    for (row, o) in h.chunks_exact(k).zip(out.iter_mut()) {
        let rp = row.as_ptr();
        let (mut a0, mut a1) = (_mm512_setzero_ps(), _mm512_setzero_ps());
        let mut j = 0;
        while j + 32 <= k {
            a0 = _mm512_fmadd_ps(load(rp.add(j)), _mm512_loadu_ps(wp.add(j)), a0);
            a1 = _mm512_fmadd_ps(load(rp.add(j + 16)), _mm512_loadu_ps(wp.add(j + 16)), a1);
            j += 32;
        }
        if j + 16 <= k {
            a0 = _mm512_fmadd_ps(load(rp.add(j)), _mm512_loadu_ps(wp.add(j)), a0);
            j += 16;
        }
        let mut sum = _mm512_reduce_add_ps(_mm512_add_ps(a0, a1));
        for (hv, wv) in row[j..].iter().zip(&w[j..]) {
            sum += bf16_to_f32(*hv) * wv;
        }
        *o = sum;
    }
}

/// [`dot_rows_bf16`], its rows split in halves over this thread and the persistent helper
/// ([`super::pool::join`]) when `threads` ≥ 2.
pub fn dot_rows_bf16_par(h: &[u16], w: &[f32], out: &mut [f32], threads: usize) {
    let n = out.len();
    if threads <= 1 || n < 4096 {
        return dot_rows_bf16(h, w, out);
    }
    let (ha, hb) = h.split_at(n / 2 * w.len());
    let (oa, ob) = out.split_at_mut(n / 2);
    super::pool::join(|| dot_rows_bf16(ha, w, oa), || dot_rows_bf16(hb, w, ob));
}

/// Scale of the 8-bit copy of tanh activations: `h ≈ (c − 128) / H8_SCALE` for the stored
/// byte `c = round(h · 127) + 128`. For values in [−1, 1] the step is 1/127 (error
/// ≤ 0.004, about twice bf16's worst case near ±1).
pub const H8_SCALE: f32 = 127.0;

#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn has_vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        has_avx512() && is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `c = round(bf16(h) · H8_SCALE)` clamped to ±127, stored offset by 128 as a byte
/// (for finite values; tanh outputs are).
pub fn quantize_u8(h: &[u16], out: &mut [u8]) {
    assert_eq!(h.len(), out.len(), "quantize_u8: lengths differ");
    #[cfg(target_arch = "x86_64")]
    if has_avx512() {
        // SAFETY: the CPU has the features (checked); reads and writes stay in the slices.
        return unsafe { avx512::quantize_u8(h, H8_SCALE, out) };
    }
    quantize_u8_generic(h, out)
}

fn quantize_u8_generic(h: &[u16], out: &mut [u8]) {
    for (o, x) in out.iter_mut().zip(h) {
        let q = (bf16_to_f32(*x) * H8_SCALE).round_ties_even().clamp(-127.0, 127.0) as i32;
        *o = (q + 128) as u8;
    }
}

/// [`quantize_u8`] split over `threads` threads.
pub fn quantize_u8_par(h: &[u16], out: &mut [u8], threads: usize) {
    assert_eq!(h.len(), out.len(), "quantize_u8_par: lengths differ");
    if threads <= 1 || h.len() < 1 << 16 {
        return quantize_u8(h, out);
    }
    let per = h.len().div_ceil(threads);
    std::thread::scope(|s| {
        for (hc, oc) in h.chunks(per).zip(out.chunks_mut(per)) {
            s.spawn(move || quantize_u8(hc, oc));
        }
    });
}

/// An fp32 vector quantized for dot products with the bytes of [`quantize_u8`]: 16-bit
/// fixed point (step 1/32000 of its largest magnitude) split into two signed bytes,
/// `w16 = 256·hi + lo`, so that AVX-512 VNNI multiplies bytes by bytes exactly.
pub struct U8Dot {
    k: usize,
    hi: Vec<i8>,
    lo: Vec<i8>,
    /// Σ w16, to take out the stored bytes' offset of 128.
    sum: i64,
    /// fp32 value of one unit of `Σ (c − 128) · w16`.
    unit: f64,
}

impl U8Dot {
    pub fn new(w: &[f32]) -> U8Dot {
        let k = w.len();
        // Row sums of k products of at most 255 · 128 each must fit 32 bits.
        assert!(k > 0, "U8Dot: an empty vector");
        assert!(k < 1 << 16, "U8Dot: rows of {k} values are too long for 32-bit sums");
        let max = w.iter().fold(0f32, |m, x| m.max(x.abs()));
        // |w16| ≤ 32000 keeps hi = ⌊(w16 + 128) / 256⌋ within ±125 and lo = w16 − 256·hi
        // within [−128, 127].
        let step = if max > 0.0 && max.is_finite() { max as f64 / 32000.0 } else { 1.0 };
        let padded = k.div_ceil(64) * 64;
        let (mut hi, mut lo) = (vec![0i8; padded], vec![0i8; padded]);
        let mut sum = 0i64;
        for (j, x) in w.iter().enumerate() {
            let q = ((*x as f64 / step).round() as i64).clamp(-32000, 32000);
            let h = (q + 128).div_euclid(256);
            hi[j] = h as i8;
            lo[j] = (q - 256 * h) as i8;
            sum += q;
        }
        U8Dot { k, hi, lo, sum, unit: step / H8_SCALE as f64 }
    }

    /// `out[i] ≈ Σ_j h[i, j] · w[j]` for the quantized rows `h` [N, k] (bytes of [`quantize_u8`]).
    pub fn rows(&self, h: &[u8], out: &mut [f32]) {
        let mut acc = vec![0i64; out.len()];
        self.raw(h, &mut acc);
        for (o, a) in out.iter_mut().zip(&acc) {
            *o = ((*a - 128 * self.sum) as f64 * self.unit) as f32;
        }
    }

    /// [`U8Dot::rows`], its rows split in halves over this thread and the persistent helper
    /// ([`super::pool::join`]) when `threads` ≥ 2.
    pub fn rows_par(&self, h: &[u8], out: &mut [f32], threads: usize) {
        let n = out.len();
        if threads <= 1 || n < 4096 {
            return self.rows(h, out);
        }
        let (ha, hb) = h.split_at(n / 2 * self.k);
        let (oa, ob) = out.split_at_mut(n / 2);
        super::pool::join(|| self.rows(ha, oa), || self.rows(hb, ob));
    }

    fn raw(&self, h: &[u8], out: &mut [i64]) {
        assert!(h.len() >= out.len() * self.k, "U8Dot: {} bytes for {} rows of {}", h.len(), out.len(), self.k);
        #[cfg(target_arch = "x86_64")]
        if has_vnni() {
            // SAFETY: the CPU has AVX-512 VNNI (checked); `hi` and `lo` are padded to whole
            // 64-byte chunks and the rows are read with masked loads.
            return unsafe { avx512::dot_rows_u8(h, self.k, &self.hi, &self.lo, out) };
        }
        self.raw_generic(h, out)
    }

    fn raw_generic(&self, h: &[u8], out: &mut [i64]) {
        // Two 32-bit sums per row (|c · hi|, |c · lo| ≤ 255 · 128 per value, k < 2¹⁶
        // values), which the compiler vectorizes, combined in 64 bits.
        for (row, o) in h.chunks_exact(self.k).zip(out.iter_mut()) {
            let dot = |w: &[i8]| row.iter().zip(w).map(|(c, x)| *c as i32 * *x as i32).sum::<i32>() as i64;
            *o = 256 * dot(&self.hi) + dot(&self.lo);
        }
    }
}

/// The storage of a contiguous CPU tensor of `kind` as a slice of `T`.
///
/// # Safety
/// `T` must match `kind` in size and layout, and nothing may write the tensor's storage
/// while the slice lives.
pub unsafe fn slice_of<T>(t: &Tensor, kind: Kind) -> &[T] {
    assert!(
        t.kind() == kind && t.is_contiguous() && t.device() == tch::Device::Cpu,
        "need a contiguous CPU {kind:?} tensor"
    );
    let n = t.numel();
    if n == 0 {
        return &[];
    }
    std::slice::from_raw_parts(t.data_ptr() as *const T, n)
}

/// The storage of a contiguous CPU tensor of `kind` as a mutable slice of `T`.
///
/// # Safety
/// As [`slice_of`], and nothing else may read or write the storage while the slice lives
/// (the `&mut` only borrows this handle; views sharing the storage are the caller's duty).
#[allow(clippy::mut_from_ref)]
pub unsafe fn slice_of_mut<T>(t: &mut Tensor, kind: Kind) -> &mut [T] {
    assert!(
        t.kind() == kind && t.is_contiguous() && t.device() == tch::Device::Cpu,
        "need a contiguous CPU {kind:?} tensor"
    );
    let n = t.numel();
    if n == 0 {
        return &mut [];
    }
    std::slice::from_raw_parts_mut(t.data_ptr() as *mut T, n)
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
    fn fast_exp_is_accurate() {
        for i in -20_000..=20_000 {
            let x = i as f32 * 1e-3;
            let (a, b) = (fast_exp(x), x.exp());
            assert!(((a - b) / b).abs() < 3e-7, "exp({x}) = {a}, want {b}");
        }
    }

    #[test]
    fn u8_dot_matches_float_within_the_quantization_step() {
        let (n, k) = (5000usize, 500usize);
        let h =
            (Tensor::rand([n as i64, k as i64], (Kind::Float, tch::Device::Cpu)) * 2.0 - 1.0).to_kind(Kind::BFloat16);
        let w = Tensor::randn([k as i64], (Kind::Float, tch::Device::Cpu)) * 0.05;
        let want = Vec::<f32>::try_from(h.to_kind(Kind::Float).mv(&w)).unwrap();
        // SAFETY: `h` is a contiguous bf16 CPU tensor, only read while `hs` lives.
        let hs: &[u16] = unsafe { slice_of(&h, Kind::BFloat16) };
        let wv = Vec::<f32>::try_from(&w).unwrap();
        let mut q = vec![0u8; n * k];
        quantize_u8_par(hs, &mut q, 2);
        let mut q1 = vec![0u8; n * k];
        quantize_u8_generic(hs, &mut q1);
        assert_eq!(q, q1, "the fast quantization rounds as the portable one");
        let dot = U8Dot::new(&wv);
        for threads in [1, 2] {
            let mut got = vec![0f32; n];
            dot.rows_par(&q, &mut got, threads);
            // Each value moves by at most half a step (1/254) and each weight by 1/64000 of
            // the largest: the bound of the sum, with a margin for fp32 rounding.
            let wmax = wv.iter().fold(0f32, |m, x| m.max(x.abs()));
            let bound = wv.iter().map(|x| x.abs()).sum::<f32>() / 254.0 + k as f32 * wmax / 64000.0 + 1e-5;
            let err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(err <= bound, "{threads} threads: {err} > {bound}");
            assert!(err > 0.0, "quantized, so not exact");
        }
        // Integer sums: the AVX-512 VNNI path and the portable one agree exactly, also at
        // row lengths that leave a partial 64-byte chunk.
        for k in [1usize, 63, 64, 65, 300, 500] {
            let w: Vec<f32> = noise(k, 0.3, 7);
            let h: Vec<u8> = (0..37 * k).map(|i| (i * 131 % 256) as u8).collect();
            let d = U8Dot::new(&w);
            let (mut a, mut b) = (vec![0i64; 37], vec![0i64; 37]);
            d.raw(&h, &mut a);
            d.raw_generic(&h, &mut b);
            assert_eq!(a, b, "k = {k}");
        }
    }

    #[test]
    fn u8_quantization_rounds_and_saturates() {
        let x = [0.0f32, 1.0, -1.0, 1.5, -3.0, 0.5 / 127.0, 1.5 / 127.0, -0.3, f32::INFINITY, -1e30];
        let h: Vec<u16> = x.iter().map(|v| f32_to_bf16(*v)).collect();
        let mut q = vec![0u8; x.len()];
        quantize_u8(&h, &mut q);
        let back: Vec<i32> = q.iter().map(|c| *c as i32 - 128).collect();
        let want: Vec<i32> =
            h.iter().map(|b| (bf16_to_f32(*b) * 127.0).round_ties_even().clamp(-127.0, 127.0) as i32).collect();
        assert_eq!(back, want);
        assert_eq!(&back[..5], &[0, 127, -127, 127, -127]);
    }

    #[test]
    fn dot_rows_matches_torch() {
        let h = Tensor::randn([5000, 37], (Kind::Float, tch::Device::Cpu)).to_kind(Kind::BFloat16);
        let w = Tensor::randn([37], (Kind::Float, tch::Device::Cpu));
        let want = h.to_kind(Kind::Float).mv(&w);
        // SAFETY: `h` is a contiguous bf16 CPU tensor, only read while `hs` lives.
        let hs: &[u16] = unsafe { slice_of(&h, Kind::BFloat16) };
        let wv = Vec::<f32>::try_from(&w).unwrap();
        for threads in [1, 2] {
            let mut out = vec![0f32; 5000];
            dot_rows_bf16_par(hs, &wv, &mut out, threads);
            let err = (Tensor::from_slice(&out) - &want).abs().max().double_value(&[]);
            assert!(err < 1e-4, "{err}");
        }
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

    /// Deterministic pseudo-random values in [−a, a].
    fn noise(n: usize, a: f32, seed: u32) -> Vec<f32> {
        let mut x = seed.wrapping_mul(2_654_435_761).max(1);
        (0..n)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                (x as f32 / u32::MAX as f32 * 2.0 - 1.0) * a
            })
            .collect()
    }

    fn bf16s(v: &[f32]) -> Vec<u16> {
        v.iter().map(|x| f32_to_bf16(*x)).collect()
    }

    /// Largest difference of two bf16 buffers, in fp32.
    fn bf16_diff(a: &[u16], b: &[u16]) -> f32 {
        a.iter().zip(b).map(|(x, y)| (bf16_to_f32(*x) - bf16_to_f32(*y)).abs()).fold(0.0, f32::max)
    }

    fn f32_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    /// The dispatching kernels (AVX-512 where the CPU has it) agree with the portable ones,
    /// at widths that leave row tails (100, 300 and 516 are not multiples of 16).
    #[test]
    #[cfg_attr(not(target_arch = "x86_64"), ignore = "AVX-512 exists only on x86_64")]
    fn kernels_agree_with_portable_versions() {
        if !has_avx512() {
            crate::spnpb::fast::report_skipped(
                "kernels_agree_with_portable_versions",
                "no AVX-512 on this CPU: the dispatched kernels are the portable ones",
            );
            return;
        }
        let rows = 37;
        for (seed, w) in [(1u32, 100usize), (2, 300), (3, 516), (4, 7)] {
            let z = bf16s(&noise(rows * w, 4.0, seed));
            let bias = noise(w, 0.5, seed + 10);
            let (mut h1, mut h2) = (vec![0u16; rows * w], vec![0u16; rows * w]);
            let (mut d1, mut d2) = (vec![0f32; rows * w], vec![0f32; rows * w]);
            tanh_fwd_bf16(&z, &bias, &mut h1, &mut d1);
            tanh_fwd_bf16_generic(&z, &bias, &mut h2, &mut d2);
            // One bf16 step at most (≤ 2⁻⁸ relative), from the reciprocal's last bits.
            assert!(bf16_diff(&h1, &h2) <= 2f32.powi(-8), "tanh w {w}");
            assert!(f32_diff(&d1, &d2) < 1e-5, "1 − t² w {w}");

            let x = noise(rows * 4, 1.5, seed + 20);
            let wt = noise(4 * w, 0.7, seed + 30);
            first_layer_fwd(&x, &wt, &bias, &mut h1, &mut d1);
            first_layer_fwd_generic(&x, &wt, &bias, &mut h2, &mut d2);
            assert!(bf16_diff(&h1, &h2) <= 2f32.powi(-8), "first layer w {w}");
            assert!(f32_diff(&d1, &d2) < 1e-5, "first layer 1 − t² w {w}");

            let (mut g1, mut g2) = (vec![0u16; rows * w], vec![0u16; rows * w]);
            mul_d_bf16(&z, &d1, &mut g1);
            mul_d_bf16_generic(&z, &d1, &mut g2);
            assert_eq!(g1, g2, "mul_d w {w}");
            let (mut c1, mut c2) = (vec![0f64; w], vec![0f64; w]);
            mul_d_colsum(&z, &d1, &mut c1);
            mul_d_colsum_generic(&z, &d1, &mut c2);
            assert!(c1.iter().zip(&c2).all(|(a, b)| (a - b).abs() < 1e-4 * (1.0 + b.abs())), "colsum w {w}");

            let out = bf16s(&noise(rows * 2 * w, 3.0, seed + 40));
            let ob = noise(2 * w, 0.3, seed + 50);
            let sv = noise(rows * w, 2.0, seed + 60);
            let ic = 1.0 / (rows * w) as f32;
            let (mut n1, mut n2) = (vec![0u16; rows * 2 * w], vec![0u16; rows * 2 * w]);
            let t1 = nll_grad(&out, &ob, &sv, -2.0, 2.0, ic, &mut n1);
            let t2 = nll_grad_generic(&out, &ob, &sv, -2.0, 2.0, ic, &mut n2);
            assert!((t1 - t2).abs() < 1e-5 * t2.abs(), "nll sum w {w}: {t1} vs {t2}");
            // Gradients: one bf16 step of their own size.
            let worst = n1
                .iter()
                .zip(&n2)
                .map(|(a, b)| (bf16_to_f32(*a) - bf16_to_f32(*b)).abs() / bf16_to_f32(*b).abs().max(1e-12))
                .fold(0.0, f32::max);
            assert!(worst <= 2f32.powi(-7), "nll gradient w {w}: {worst}");
            let (mut m1, mut m2) = (vec![0u16; rows * w], vec![0u16; rows * w]);
            let t1 = mse_grad(&out[..rows * w], &bias, &sv, ic, &mut m1);
            let t2 = mse_grad_generic(&out[..rows * w], &bias, &sv, ic, &mut m2);
            assert!((t1 - t2).abs() < 1e-5 * t2.abs(), "mse sum w {w}");
            assert!(bf16_diff(&m1, &m2) <= 1e-6, "mse gradient w {w}");
        }
    }
}
