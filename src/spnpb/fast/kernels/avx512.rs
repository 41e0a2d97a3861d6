//! The fused passes written out in AVX-512 for the PB update's hot loop and the view
//! controller's candidate cache and screen. The
//! compiler's auto-vectorization of the generic versions leaves the bf16 widening and
//! narrowing, the row tails and the reductions scalar-ish: measured 3–8× slower on the
//! 2-core reference machine. Same arithmetic as the generic code (same polynomials, same
//! round-to-nearest-even), except that the rational tanh divides by a refined reciprocal
//! (`rcp14` and one Newton step, relative error ~1e-7) instead of a full-precision division.
//!
//! Every function here requires a CPU with AVX-512 F, BW and VL (`super::has_avx512`), and
//! `dot_rows_u8` also VNNI; callers check.

use std::arch::x86_64::*;

use super::{A, B, CLAMP};

/// Lanes per vector.
const W: usize = 16;

/// Mask of the first `n` (≤ 16) lanes.
#[inline(always)]
fn mask(n: usize) -> __mmask16 {
    if n >= W {
        0xffff
    } else {
        ((1u32 << n) - 1) as __mmask16
    }
}

/// `n` bf16 values from `p` widened to fp32 (lanes past `n` are 0).
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn load_bf16(p: *const u16, n: usize) -> __m512 {
    let raw = _mm256_maskz_loadu_epi16(mask(n), p as *const i16);
    _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(raw)))
}

/// `n` fp32 values from `p` (lanes past `n` are 0).
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn load_f32(p: *const f32, n: usize) -> __m512 {
    _mm512_maskz_loadu_ps(mask(n), p)
}

/// Rounds to bf16 (nearest even; inputs finite) and stores the first `n` lanes at `p`.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn store_bf16(p: *mut u16, x: __m512, n: usize) {
    let b = _mm512_castps_si512(x);
    let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(b), _mm512_set1_epi32(1));
    let r = _mm512_srli_epi32::<16>(_mm512_add_epi32(b, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7fff))));
    _mm256_mask_storeu_epi16(p as *mut i16, mask(n), _mm512_cvtepi32_epi16(r));
}

#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn store_f32(p: *mut f32, x: __m512, n: usize) {
    _mm512_mask_storeu_ps(p, mask(n), x)
}

/// `super::fast_tanh` on 16 lanes.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn tanh(x: __m512) -> __m512 {
    let x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(-CLAMP)), _mm512_set1_ps(CLAMP));
    let x2 = _mm512_mul_ps(x, x);
    let c = |v: f32| _mm512_set1_ps(v);
    let mut p = _mm512_fmadd_ps(c(A[6]), x2, c(A[5]));
    p = _mm512_fmadd_ps(p, x2, c(A[4]));
    p = _mm512_fmadd_ps(p, x2, c(A[3]));
    p = _mm512_fmadd_ps(p, x2, c(A[2]));
    p = _mm512_fmadd_ps(p, x2, c(A[1]));
    p = _mm512_fmadd_ps(p, x2, c(A[0]));
    p = _mm512_mul_ps(p, x);
    let mut q = _mm512_fmadd_ps(c(B[3]), x2, c(B[2]));
    q = _mm512_fmadd_ps(q, x2, c(B[1]));
    q = _mm512_fmadd_ps(q, x2, c(B[0]));
    // 1/q by rcp14 and one Newton step: r·(2 − q·r).
    let r = _mm512_rcp14_ps(q);
    let r = _mm512_mul_ps(r, _mm512_fnmadd_ps(q, r, c(2.0)));
    _mm512_mul_ps(p, r)
}

/// `super::fast_exp` on 16 lanes (x clamped to [−87, 88]).
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn exp(x: __m512) -> __m512 {
    let c = |v: f32| _mm512_set1_ps(v);
    let x = _mm512_min_ps(_mm512_max_ps(x, c(-87.0)), c(88.0));
    const MAGIC: f32 = 12_582_912.0;
    let t = _mm512_fmadd_ps(x, c(std::f32::consts::LOG2_E), c(MAGIC));
    let n = _mm512_sub_ps(t, c(MAGIC));
    let ni = _mm512_sub_epi32(_mm512_castps_si512(t), _mm512_set1_epi32(MAGIC.to_bits() as i32));
    let r = _mm512_fnmadd_ps(n, c(1.428_606_8e-6), _mm512_fnmadd_ps(n, c(0.693_145_75), x));
    let mut p = _mm512_fmadd_ps(c(1.388_94e-3), r, c(8.333_452e-3));
    p = _mm512_fmadd_ps(p, r, c(0.041_666_668));
    p = _mm512_fmadd_ps(p, r, c(0.166_666_67));
    p = _mm512_fmadd_ps(p, r, c(0.5));
    p = _mm512_fmadd_ps(p, r, c(1.0));
    p = _mm512_fmadd_ps(p, r, c(1.0));
    let scale = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(ni, _mm512_set1_epi32(127))));
    _mm512_mul_ps(p, scale)
}

/// See `super::tanh_fwd_bf16`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn tanh_fwd_bf16(z: &[u16], bias: &[f32], h: &mut [u16], d: &mut [f32]) {
    let w = bias.len();
    let rows = z.len() / w;
    assert!(h.len() >= rows * w && d.len() >= rows * w);
    let one = _mm512_set1_ps(1.0);
    for r in 0..rows {
        let o = r * w;
        let mut j = 0;
        while j < w {
            let n = (w - j).min(W);
            let t = tanh(_mm512_add_ps(load_bf16(z.as_ptr().add(o + j), n), load_f32(bias.as_ptr().add(j), n)));
            store_bf16(h.as_mut_ptr().add(o + j), t, n);
            store_f32(d.as_mut_ptr().add(o + j), _mm512_fnmadd_ps(t, t, one), n);
            j += W;
        }
    }
}

/// See `super::first_layer_fwd`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn first_layer_fwd(x: &[f32], w: &[f32], bias: &[f32], h: &mut [u16], d: &mut [f32]) {
    let hw = bias.len();
    let kk = w.len() / hw;
    let rows = x.len() / kk;
    assert!(h.len() >= rows * hw && d.len() >= rows * hw);
    let one = _mm512_set1_ps(1.0);
    for r in 0..rows {
        let o = r * hw;
        let xr = &x[r * kk..(r + 1) * kk];
        let mut j = 0;
        while j < hw {
            let n = (hw - j).min(W);
            let mut z = load_f32(bias.as_ptr().add(j), n);
            for (k, xv) in xr.iter().enumerate() {
                z = _mm512_fmadd_ps(_mm512_set1_ps(*xv), load_f32(w.as_ptr().add(k * hw + j), n), z);
            }
            let t = tanh(z);
            store_bf16(h.as_mut_ptr().add(o + j), t, n);
            store_f32(d.as_mut_ptr().add(o + j), _mm512_fnmadd_ps(t, t, one), n);
            j += W;
        }
    }
}

/// See `super::mul_d_bf16`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn mul_d_bf16(g: &[u16], d: &[f32], g_out: &mut [u16]) {
    let len = g.len().min(d.len()).min(g_out.len());
    let mut i = 0;
    while i < len {
        let n = (len - i).min(W);
        let v = _mm512_mul_ps(load_bf16(g.as_ptr().add(i), n), load_f32(d.as_ptr().add(i), n));
        store_bf16(g_out.as_mut_ptr().add(i), v, n);
        i += W;
    }
}

/// See `super::mul_d_colsum`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn mul_d_colsum(g: &[u16], d: &[f32], out: &mut [f64]) {
    let w = out.len();
    let rows = g.len().min(d.len()) / w;
    let mut acc = vec![0f32; w];
    for r in 0..rows {
        let o = r * w;
        let mut j = 0;
        while j < w {
            let n = (w - j).min(W);
            let a = load_f32(acc.as_ptr().add(j), n);
            let v = _mm512_fmadd_ps(load_bf16(g.as_ptr().add(o + j), n), load_f32(d.as_ptr().add(o + j), n), a);
            store_f32(acc.as_mut_ptr().add(j), v, n);
            j += W;
        }
    }
    out.iter_mut().zip(&acc).for_each(|(o, a)| *o = f64::from(*a));
}

/// See `super::nll_grad`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn nll_grad(out: &[u16], bias: &[f32], s: &[f32], lv_min: f32, lv_max: f32, ic: f32, g: &mut [u16]) -> f64 {
    let ns = bias.len() / 2;
    let rows = s.len() / ns;
    assert!(out.len() >= rows * 2 * ns && g.len() >= rows * 2 * ns);
    let (lo, hi) = (_mm512_set1_ps(lv_min), _mm512_set1_ps(lv_max));
    let (icv, half_ic, zero) = (_mm512_set1_ps(ic), _mm512_set1_ps(0.5 * ic), _mm512_setzero_ps());
    let mut total = 0f64;
    for r in 0..rows {
        let (om, ol) = (out.as_ptr().add(r * 2 * ns), out.as_ptr().add(r * 2 * ns + ns));
        let (gm, gl) = (g.as_mut_ptr().add(r * 2 * ns), g.as_mut_ptr().add(r * 2 * ns + ns));
        let sr = s.as_ptr().add(r * ns);
        let mut acc = _mm512_setzero_ps();
        let mut j = 0;
        while j < ns {
            let n = (ns - j).min(W);
            let m = mask(n);
            let mu = _mm512_add_ps(load_bf16(om.add(j), n), load_f32(bias.as_ptr().add(j), n));
            let raw = _mm512_add_ps(load_bf16(ol.add(j), n), load_f32(bias.as_ptr().add(ns + j), n));
            let lv = _mm512_min_ps(_mm512_max_ps(raw, lo), hi);
            let inv = exp(_mm512_sub_ps(zero, lv));
            let res = _mm512_sub_ps(mu, load_f32(sr.add(j), n));
            let r2i = _mm512_mul_ps(_mm512_mul_ps(res, res), inv);
            acc = _mm512_mask_add_ps(acc, m, acc, _mm512_add_ps(lv, r2i));
            store_bf16(gm.add(j), _mm512_mul_ps(_mm512_mul_ps(res, inv), icv), n);
            let inside = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(raw, lo) & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(raw, hi);
            let gv = _mm512_maskz_mul_ps(inside, _mm512_sub_ps(_mm512_set1_ps(1.0), r2i), half_ic);
            store_bf16(gl.add(j), gv, n);
            j += W;
        }
        total += f64::from(_mm512_reduce_add_ps(acc));
    }
    total
}

/// See `super::mse_grad`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn mse_grad(out: &[u16], bias: &[f32], s: &[f32], ic: f32, g: &mut [u16]) -> f64 {
    let ns = bias.len();
    let rows = s.len() / ns;
    assert!(out.len() >= rows * ns && g.len() >= rows * ns);
    let two_ic = _mm512_set1_ps(2.0 * ic);
    let mut total = 0f64;
    for r in 0..rows {
        let o = r * ns;
        let mut acc = _mm512_setzero_ps();
        let mut j = 0;
        while j < ns {
            let n = (ns - j).min(W);
            let mu = _mm512_add_ps(load_bf16(out.as_ptr().add(o + j), n), load_f32(bias.as_ptr().add(j), n));
            let res = _mm512_sub_ps(mu, load_f32(s.as_ptr().add(o + j), n));
            acc = _mm512_fmadd_ps(res, res, acc);
            store_bf16(g.as_mut_ptr().add(o + j), _mm512_mul_ps(res, two_ic), n);
            j += W;
        }
        total += f64::from(_mm512_reduce_add_ps(acc));
    }
    total
}

// Epilogues of the AMX products (`super::amx::gemm`): each takes one 32×32 block of fp32
// results (row-major, stride 32) whose first `rows` rows are real, for output columns
// `col0..col0 + 32`, and writes its results at row 0 of the pointers it is given (the
// caller offsets them to the block's first row). Bias and `d` rows are padded to whole
// blocks, so no column mask is needed except against `s`, the unpadded targets.

/// Forward through a tanh layer: `t = tanh(c + bias)`; `h ← bf16(t)` (row stride `ldh`),
/// and where `d` is given (pointer, row stride), `d ← 1 − t²` for the backward pass.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn tanh_block(
    blk: &super::amx::Block,
    rows: usize,
    col0: usize,
    bias: &[f32],
    h: *mut u16,
    ldh: usize,
    d: Option<(*mut f32, usize)>,
) {
    assert!(bias.len() >= col0 + 32);
    let one = _mm512_set1_ps(1.0);
    for r in 0..rows {
        for half in [0, 16] {
            let c = _mm512_loadu_ps(blk.as_ptr().add(r * 32 + half));
            let t = tanh(_mm512_add_ps(c, _mm512_loadu_ps(bias.as_ptr().add(col0 + half))));
            store_bf16(h.add(r * ldh + col0 + half), t, W);
            if let Some((d, ldd)) = d {
                _mm512_storeu_ps(d.add(r * ldd + col0 + half), _mm512_fnmadd_ps(t, t, one));
            }
        }
    }
}

/// Backward through a tanh: `g ← bf16(c · d)`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn mul_d_block(
    blk: &super::amx::Block,
    rows: usize,
    col0: usize,
    d: *const f32,
    ldd: usize,
    g: *mut u16,
    ldg: usize,
) {
    for r in 0..rows {
        for half in [0, 16] {
            let c = _mm512_loadu_ps(blk.as_ptr().add(r * 32 + half));
            let v = _mm512_mul_ps(c, _mm512_loadu_ps(d.add(r * ldd + col0 + half)));
            store_bf16(g.add(r * ldg + col0 + half), v, W);
        }
    }
}

/// Backward through the first tanh, summed over rows: `acc[col] += Σ_rows c · d`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn mul_d_colsum_block(
    blk: &super::amx::Block,
    rows: usize,
    col0: usize,
    d: *const f32,
    ldd: usize,
    acc: &mut [f32],
) {
    assert!(acc.len() >= col0 + 32);
    for half in [0, 16] {
        let mut a = _mm512_loadu_ps(acc.as_ptr().add(col0 + half));
        for r in 0..rows {
            let c = _mm512_loadu_ps(blk.as_ptr().add(r * 32 + half));
            a = _mm512_fmadd_ps(c, _mm512_loadu_ps(d.add(r * ldd + col0 + half)), a);
        }
        _mm512_storeu_ps(acc.as_mut_ptr().add(col0 + half), a);
    }
}

/// The NLL of an output block whose left half holds the means and right half the
/// log-variances of target dimensions `dim0..dim0 + 16` (`dim0 = col0 / 2`; the output
/// columns are packed that way). `bias_m`, `bias_l`: the output bias of the means and
/// log-variances, padded to a multiple of 16; `s`: targets, row stride `ns`. Writes the
/// gradients (scaled by `ic`, zero past `ns` and where the clamp is active) to `g` (row
/// stride `ldg`) and returns Σ (log σ̂² + r²/σ̂²) over real rows and dimensions.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn nll_block(
    blk: &super::amx::Block,
    rows: usize,
    col0: usize,
    (bias_m, bias_l): (&[f32], &[f32]),
    s: *const f32,
    ns: usize,
    (lv_min, lv_max, ic): (f32, f32, f32),
    g: *mut u16,
    ldg: usize,
) -> f64 {
    let dim0 = col0 / 2;
    let n = ns.saturating_sub(dim0).min(W);
    let m = mask(n);
    let (lo, hi) = (_mm512_set1_ps(lv_min), _mm512_set1_ps(lv_max));
    let (icv, half_ic) = (_mm512_set1_ps(ic), _mm512_set1_ps(0.5 * ic));
    let (bm, bl) = (_mm512_loadu_ps(bias_m.as_ptr().add(dim0)), _mm512_loadu_ps(bias_l.as_ptr().add(dim0)));
    let mut acc = _mm512_setzero_ps();
    for r in 0..rows {
        let mu = _mm512_add_ps(_mm512_loadu_ps(blk.as_ptr().add(r * 32)), bm);
        let raw = _mm512_add_ps(_mm512_loadu_ps(blk.as_ptr().add(r * 32 + 16)), bl);
        let lv = _mm512_min_ps(_mm512_max_ps(raw, lo), hi);
        let inv = exp(_mm512_sub_ps(_mm512_setzero_ps(), lv));
        let res = _mm512_sub_ps(mu, load_f32(s.wrapping_add(r * ns + dim0), n));
        let r2i = _mm512_mul_ps(_mm512_mul_ps(res, res), inv);
        acc = _mm512_mask_add_ps(acc, m, acc, _mm512_add_ps(lv, r2i));
        let gm = _mm512_maskz_mul_ps(m, _mm512_mul_ps(res, inv), icv);
        store_bf16(g.add(r * ldg + col0), gm, W);
        let inside = m & _mm512_cmp_ps_mask::<_CMP_GE_OQ>(raw, lo) & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(raw, hi);
        let gl = _mm512_maskz_mul_ps(inside, _mm512_sub_ps(_mm512_set1_ps(1.0), r2i), half_ic);
        store_bf16(g.add(r * ldg + col0 + 16), gl, W);
    }
    f64::from(_mm512_reduce_add_ps(acc))
}

/// The squared error of an output block (columns `col0..col0 + 32` are target dimensions;
/// `bias` padded to whole blocks, `s` row stride `ns`). Writes `2·r·ic` (zero past `ns`)
/// to `g` and returns Σ r² over real rows and dimensions.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn mse_block(
    blk: &super::amx::Block,
    rows: usize,
    col0: usize,
    bias: &[f32],
    s: *const f32,
    ns: usize,
    ic: f32,
    g: *mut u16,
    ldg: usize,
) -> f64 {
    let two_ic = _mm512_set1_ps(2.0 * ic);
    let mut acc = _mm512_setzero_ps();
    for half in [0, 16] {
        let n = ns.saturating_sub(col0 + half).min(W);
        let m = mask(n);
        let b = _mm512_loadu_ps(bias.as_ptr().add(col0 + half));
        for r in 0..rows {
            let mu = _mm512_add_ps(_mm512_loadu_ps(blk.as_ptr().add(r * 32 + half)), b);
            let res = _mm512_maskz_sub_ps(m, mu, load_f32(s.wrapping_add(r * ns + col0 + half), n));
            acc = _mm512_fmadd_ps(res, res, acc);
            store_bf16(g.add(r * ldg + col0 + half), _mm512_mul_ps(res, two_ic), W);
        }
    }
    f64::from(_mm512_reduce_add_ps(acc))
}

/// Mask of the first `n` (≤ 64) bytes.
#[inline(always)]
fn mask64(n: usize) -> __mmask64 {
    if n >= 64 {
        !0
    } else {
        (1u64 << n) - 1
    }
}

/// Integer row sums `Σ_j h[i, j] · (256·hi[j] + lo[j])` for u8 rows of `k` values; `hi` and
/// `lo` are zero-padded to a multiple of 64. Exact (no rounding): the same values as the
/// portable version.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
pub unsafe fn dot_rows_u8(h: &[u8], k: usize, hi: &[i8], lo: &[i8], out: &mut [i64]) {
    let chunks = k.div_ceil(64);
    assert!(hi.len() >= chunks * 64 && lo.len() >= chunks * 64, "weights not padded to 64-byte chunks");
    let (hp, lp) = (hi.as_ptr(), lo.as_ptr());
    for (row, o) in h.chunks_exact(k).zip(out.iter_mut()) {
        let rp = row.as_ptr();
        let (mut ah, mut al) = (_mm512_setzero_si512(), _mm512_setzero_si512());
        for c in 0..chunks {
            let j = c * 64;
            let x = _mm512_maskz_loadu_epi8(mask64(k - j), rp.add(j) as *const i8);
            ah = _mm512_dpbusd_epi32(ah, x, _mm512_loadu_si512(hp.add(j) as *const _));
            al = _mm512_dpbusd_epi32(al, x, _mm512_loadu_si512(lp.add(j) as *const _));
        }
        *o = 256 * _mm512_reduce_add_epi32(ah) as i64 + _mm512_reduce_add_epi32(al) as i64;
    }
}

/// See `super::quantize_u8` (finite inputs).
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn quantize_u8(h: &[u16], scale: f32, out: &mut [u8]) {
    let n = h.len().min(out.len());
    let s = _mm512_set1_ps(scale);
    let (lo, hi) = (_mm512_set1_ps(-127.0), _mm512_set1_ps(127.0));
    let off = _mm_set1_epi8(-128);
    let mut j = 0;
    while j < n {
        let m = (n - j).min(W);
        // Clamp to ±127, round to nearest even (the default MXCSR mode), offset by 128.
        let x = _mm512_min_ps(_mm512_max_ps(_mm512_mul_ps(load_bf16(h.as_ptr().add(j), m), s), lo), hi);
        let q = _mm512_cvtepi32_epi8(_mm512_cvtps_epi32(x));
        _mm_mask_storeu_epi8(out.as_mut_ptr().add(j) as *mut i8, mask(m), _mm_xor_si128(q, off));
        j += m;
    }
}

/// The view controller's first layer for its candidates: `h[r] = bf16(tanh(bias + u[r]·w))`
/// for `rows` rows of `nu` inputs (`w` [nu, np] and `bias` [np], zero in the padding
/// columns, which therefore come out 0); rows of `h` have stride `ldh` ≥ np.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn first_layer_bf16(u: &[f32], nu: usize, w: &[f32], bias: &[f32], h: &mut [u16], ldh: usize) {
    let np = bias.len();
    let rows = u.len() / nu;
    assert!(np.is_multiple_of(W) && w.len() >= nu * np && ldh >= np && h.len() >= rows.saturating_sub(1) * ldh + np);
    for r in 0..rows {
        let ur = &u[r * nu..(r + 1) * nu];
        for j in (0..np).step_by(W) {
            let mut z = _mm512_loadu_ps(bias.as_ptr().add(j));
            for (k, x) in ur.iter().enumerate() {
                z = _mm512_fmadd_ps(_mm512_set1_ps(*x), _mm512_loadu_ps(w.as_ptr().add(k * np + j)), z);
            }
            store_bf16(h.as_mut_ptr().add(r * ldh + j), tanh(z), W);
        }
    }
}

/// What the last candidate layer's epilogue writes: the activations as bytes
/// (`super::quantize_u8`'s code, `n` per row) and ‖τ̂‖ per row.
pub struct LastLayerOut {
    /// Real width of the layer (the bytes per row).
    pub n: usize,
    /// Bytes of the block's first row.
    pub h8: *mut u8,
    /// The folded τ̂ columns, `wt[c·np + j]` for output column j (zero past `n`), and the
    /// offsets of τ̂.
    pub wt: *const f32,
    pub np: usize,
    pub tau0: [f32; 4],
    /// Per row of the block, 4 × 16 lanes of partial τ̂ sums over the column blocks so far
    /// (32 × 64 values, private to one thread).
    pub acc: *mut f32,
    /// ‖τ̂‖ of the block's first row (written after the last column block).
    pub tau_norm: *mut f32,
}

/// Epilogue of the last candidate layer: `t = tanh(c + bias)`, stored as bytes
/// `round(127·t) + 128` (clamped to ±127 first), and τ̂ = t·wt accumulated per row; the
/// block at the last columns writes ‖τ̂ + τ₀‖.
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub unsafe fn last_u8_block(blk: &super::amx::Block, rows: usize, col0: usize, bias: &[f32], o: &LastLayerOut) {
    assert!(bias.len() >= col0 + 32 && col0 + 32 <= o.np);
    let s = _mm512_set1_ps(super::H8_SCALE);
    let (lo, hi) = (_mm512_set1_ps(-127.0), _mm512_set1_ps(127.0));
    let off = _mm_set1_epi8(-128);
    let last = col0 + 32 == o.np;
    for r in 0..rows {
        let acc = o.acc.add(r * 64);
        if col0 == 0 {
            for c in 0..4 {
                _mm512_storeu_ps(acc.add(16 * c), _mm512_setzero_ps());
            }
        }
        for half in [0, 16] {
            let j = col0 + half;
            let c = _mm512_loadu_ps(blk.as_ptr().add(r * 32 + half));
            let t = tanh(_mm512_add_ps(c, _mm512_loadu_ps(bias.as_ptr().add(j))));
            if j < o.n {
                let x = _mm512_min_ps(_mm512_max_ps(_mm512_mul_ps(t, s), lo), hi);
                let q = _mm512_cvtepi32_epi8(_mm512_cvtps_epi32(x));
                _mm_mask_storeu_epi8(o.h8.add(r * o.n + j) as *mut i8, mask(o.n - j), _mm_xor_si128(q, off));
            }
            for c in 0..4 {
                let a = _mm512_loadu_ps(acc.add(16 * c));
                _mm512_storeu_ps(acc.add(16 * c), _mm512_fmadd_ps(t, _mm512_loadu_ps(o.wt.add(c * o.np + j)), a));
            }
        }
        if last {
            let mut sq = 0f32;
            for c in 0..4 {
                let tau = _mm512_reduce_add_ps(_mm512_loadu_ps(acc.add(16 * c))) + o.tau0[c];
                sq += tau * tau;
            }
            *o.tau_norm.add(r) = sq.sqrt();
        }
    }
}
