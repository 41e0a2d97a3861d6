//! fp32 matrix products for the CPUs without native bf16 (AVX2 x86_64, aarch64's NEON), laid
//! out for their FMA units, with the layer's bias and tanh applied in the registers.
//!
//! The usual register-blocked scheme: the weights `W [K, N]` are packed once per model into
//! panels of [`NR`] columns ([`PackedB`]); the rows of the activations are packed [`MR`] at
//! a time, column-major ([`pack_a`]); a micro-kernel keeps an `MR × NR` block of the result
//! in registers for the whole K loop (AVX2: 6 × 16, 12 of the 16 ymm registers; NEON:
//! 8 × 8, 16 of the 32 q registers), so every weight loaded feeds MR multiply-adds and every
//! activation NR. A panel (K × NR × 4 bytes: 19 KB at K = 300) stays in L1 while
//! [`MC`] ÷ MR row blocks use it. The epilogue adds the bias and, for hidden layers, applies
//! the rational tanh of `kernels::fast_tanh` (error < 2e-6) before the block is stored, so
//! the activations are written once.
//!
//! [`available`] says whether this CPU has a kernel here (x86_64 with AVX2 and FMA,
//! aarch64); elsewhere callers use libtorch's products. The tests below check every shape's
//! edges against libtorch.

/// Rows per register block.
#[cfg(target_arch = "x86_64")]
pub const MR: usize = 6;
/// Columns per register block (and per packed panel of W).
#[cfg(target_arch = "x86_64")]
pub const NR: usize = 16;
#[cfg(not(target_arch = "x86_64"))]
pub const MR: usize = 8;
#[cfg(not(target_arch = "x86_64"))]
pub const NR: usize = 8;

/// Rows per cache block: the packed rows (MC × KC × 4 bytes: 126 KB) stay in L2; the PB
/// update's halves (100 rows) fit one.
#[cfg(target_arch = "x86_64")]
pub const MC: usize = 21 * MR;
#[cfg(not(target_arch = "x86_64"))]
pub const MC: usize = 16 * MR;

/// Whether this CPU runs the kernels here.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(target_arch = "aarch64")]
    {
        true
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        false
    }
}

/// `W [K, N]` (row-major) in panels of NR columns, each K × NR row-major; the last panel
/// padded with zero columns.
#[derive(Debug, Clone)]
pub struct PackedB {
    pub k: usize,
    pub n: usize,
    data: Vec<f32>,
}

impl PackedB {
    pub fn new(w: &[f32], k: usize, n: usize) -> PackedB {
        assert_eq!(w.len(), k * n, "W is K × N");
        let panels = n.div_ceil(NR);
        let mut data = vec![0f32; panels * k * NR];
        for j in 0..panels {
            let panel = &mut data[j * k * NR..(j + 1) * k * NR];
            let cols = NR.min(n - j * NR);
            for kk in 0..k {
                panel[kk * NR..kk * NR + cols].copy_from_slice(&w[kk * n + j * NR..kk * n + j * NR + cols]);
            }
        }
        PackedB { k, n, data }
    }

    /// A weight tensor `[K, N]` (fp32), packed.
    pub fn from_tensor(w: &tch::Tensor) -> PackedB {
        let (k, n) = (w.size()[0] as usize, w.size()[1] as usize);
        PackedB::new(&floats(w), k, n)
    }

    fn panel(&self, j: usize) -> &[f32] {
        &self.data[j * self.k * NR..(j + 1) * self.k * NR]
    }

    fn panels(&self) -> usize {
        self.n.div_ceil(NR)
    }
}

/// A tensor's values (fp32), row-major: the weights and biases the kernels read.
pub fn floats(t: &tch::Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.contiguous().reshape([-1])).expect("float weights")
}

/// What the epilogue applies to `A·W` before the block is stored.
#[derive(Debug, Clone, Copy)]
pub enum Epilogue<'a> {
    /// `A·W + b`.
    Bias(&'a [f32]),
    /// `tanh(A·W + b)`.
    BiasTanh(&'a [f32]),
}

impl Epilogue<'_> {
    fn bias(&self) -> &[f32] {
        match self {
            Epilogue::Bias(b) | Epilogue::BiasTanh(b) => b,
        }
    }
    fn tanh(&self) -> bool {
        matches!(self, Epilogue::BiasTanh(_))
    }
}

/// Packs columns `k0..k0 + kc` of `rows` rows of `a` (row-major, `lda` columns) into
/// blocks of MR rows, each column-major (kc × MR), the last block padded with zero rows.
/// `out` is resized.
pub fn pack_a(a: &[f32], lda: usize, k0: usize, kc: usize, rows: usize, out: &mut Vec<f32>) {
    let blocks = rows.div_ceil(MR);
    out.clear();
    out.resize(blocks * kc * MR, 0.0);
    for bi in 0..blocks {
        let dst = &mut out[bi * kc * MR..(bi + 1) * kc * MR];
        for r in 0..MR.min(rows - bi * MR) {
            let src = &a[(bi * MR + r) * lda + k0..(bi * MR + r) * lda + k0 + kc];
            for (kk, v) in src.iter().enumerate() {
                dst[kk * MR + r] = *v;
            }
        }
    }
}

/// Most of K one pass of the micro-kernel takes: a panel's slice (KC × NR × 4 bytes, 16 KB
/// on AVX2) and the packed rows' (6 KB) share L1 (32 KB on the CPUs here). K is split in
/// even slices no longer than this; the partial sums stay in the output.
pub const KC: usize = 256;

/// `c[rows, N] = epilogue(a[rows, K] · W)`, `a` row-major (K columns), `c` row-major with
/// row stride `ldc` ≥ N; `scratch` holds the packed rows. Single-threaded: callers split
/// the rows.
pub fn gemm_rows(
    a: &[f32],
    rows: usize,
    b: &PackedB,
    epi: Epilogue<'_>,
    c: &mut [f32],
    ldc: usize,
    scratch: &mut Vec<f32>,
) {
    assert!(ldc >= b.n && epi.bias().len() == b.n);
    assert!(a.len() >= rows * b.k && c.len() >= rows.saturating_sub(1) * ldc + b.n.min(ldc));
    if rows == 0 {
        return;
    }
    let mut bias = vec![0f32; b.panels() * NR];
    bias[..b.n].copy_from_slice(epi.bias());
    let slices = b.k.div_ceil(KC).max(1);
    let kc_even = b.k.div_ceil(slices);
    for r0 in (0..rows).step_by(MC) {
        let m = MC.min(rows - r0);
        for k0 in (0..b.k.max(1)).step_by(kc_even.max(1)) {
            let kc = kc_even.min(b.k - k0);
            let (first, last) = (k0 == 0, k0 + kc == b.k);
            pack_a(&a[r0 * b.k..(r0 + m) * b.k], b.k, k0, kc, m, scratch);
            for j in 0..b.panels() {
                let panel = &b.panel(j)[k0 * NR..(k0 + kc) * NR];
                let cols = NR.min(b.n - j * NR);
                let fin = last.then(|| (&bias[j * NR..(j + 1) * NR], epi.tanh()));
                for bi in 0..m.div_ceil(MR) {
                    let ap = &scratch[bi * kc * MR..(bi + 1) * kc * MR];
                    let rows_here = MR.min(m - bi * MR);
                    let at = (r0 + bi * MR) * ldc + j * NR;
                    if rows_here == MR && cols == NR {
                        // SAFETY: a whole block: MR rows from `at` with stride `ldc`, NR
                        // columns each, all inside `c` (checked above: rows ≤ its rows,
                        // j·NR + NR ≤ N ≤ ldc).
                        unsafe { tile_kernel(kc, ap, panel, !first, fin, c.as_mut_ptr().add(at), ldc) };
                    } else {
                        // An edge block through a full-size buffer.
                        let mut tile = [0f32; MR * NR];
                        if !first {
                            for r in 0..rows_here {
                                tile[r * NR..r * NR + cols].copy_from_slice(&c[at + r * ldc..at + r * ldc + cols]);
                            }
                        }
                        // SAFETY: `tile` is MR × NR with stride NR.
                        unsafe { tile_kernel(kc, ap, panel, !first, fin, tile.as_mut_ptr(), NR) };
                        for r in 0..rows_here {
                            c[at + r * ldc..at + r * ldc + cols].copy_from_slice(&tile[r * NR..r * NR + cols]);
                        }
                    }
                }
            }
        }
    }
}

/// One MR × NR block at `out` (row stride `ldo`): `out (+)= ap · panel`, then, with `fin`,
/// `out = (tanh)(out + bias)`. `ap` is kc × MR, `panel` kc × NR.
///
/// # Safety
/// `out` must be valid for MR rows of NR values at stride `ldo`.
#[inline]
unsafe fn tile_kernel(
    k: usize,
    ap: &[f32],
    panel: &[f32],
    accumulate: bool,
    fin: Option<(&[f32], bool)>,
    out: *mut f32,
    ldo: usize,
) {
    debug_assert!(ap.len() == k * MR && panel.len() == k * NR && fin.is_none_or(|(b, _)| b.len() == NR));
    #[cfg(target_arch = "x86_64")]
    {
        if available() {
            // SAFETY: AVX2 and FMA are present (checked above); lengths as asserted; `out`
            // as the caller promises.
            unsafe { x86::tile(k, ap.as_ptr(), panel.as_ptr(), accumulate, fin, out, ldo) };
            return;
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        // SAFETY: NEON is part of aarch64; lengths and `out` as above.
        unsafe { neon::tile(k, ap.as_ptr(), panel.as_ptr(), accumulate, fin, out, ldo) };
        return;
    }
    #[allow(unreachable_code)]
    // SAFETY: as the caller promises.
    unsafe {
        tile_generic(k, ap, panel, accumulate, fin, out, ldo)
    }
}

/// The same block in plain Rust (CPUs without a kernel here; the tests' second oracle).
///
/// # Safety
/// As [`tile_kernel`].
unsafe fn tile_generic(
    k: usize,
    ap: &[f32],
    panel: &[f32],
    accumulate: bool,
    fin: Option<(&[f32], bool)>,
    out: *mut f32,
    ldo: usize,
) {
    let mut acc = [[0f32; NR]; MR];
    if accumulate {
        for (r, row) in acc.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = *out.add(r * ldo + c);
            }
        }
    }
    for kk in 0..k {
        let b = &panel[kk * NR..(kk + 1) * NR];
        for (r, row) in acc.iter_mut().enumerate() {
            let a = ap[kk * MR + r];
            for (v, bc) in row.iter_mut().zip(b) {
                *v += a * bc;
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            let z = match fin {
                Some((bias, true)) => super::kernels::fast_tanh(v + bias[c]),
                Some((bias, false)) => v + bias[c],
                None => *v,
            };
            *out.add(r * ldo + c) = z;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{MR, NR};
    use crate::spnpb::fast::kernels::{TANH_A as A, TANH_B as B, TANH_CLAMP};

    #[target_feature(enable = "avx2,fma")]
    unsafe fn tanh8(x: __m256) -> __m256 {
        let x = _mm256_max_ps(_mm256_set1_ps(-TANH_CLAMP), _mm256_min_ps(_mm256_set1_ps(TANH_CLAMP), x));
        let x2 = _mm256_mul_ps(x, x);
        let mut p = _mm256_set1_ps(A[6]);
        for a in A[..6].iter().rev() {
            p = _mm256_fmadd_ps(p, x2, _mm256_set1_ps(*a));
        }
        p = _mm256_mul_ps(p, x);
        let mut q = _mm256_set1_ps(B[3]);
        for b in B[..3].iter().rev() {
            q = _mm256_fmadd_ps(q, x2, _mm256_set1_ps(*b));
        }
        _mm256_div_ps(p, q)
    }

    /// The 6 × 16 block: 12 accumulators, two weight vectors and one broadcast per step.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn tile(
        k: usize,
        ap: *const f32,
        panel: *const f32,
        accumulate: bool,
        fin: Option<(&[f32], bool)>,
        out: *mut f32,
        ldo: usize,
    ) {
        const _: () = assert!(MR == 6 && NR == 16);
        let mut c = [_mm256_setzero_ps(); 12];
        if accumulate {
            for r in 0..MR {
                c[2 * r] = _mm256_loadu_ps(out.add(r * ldo));
                c[2 * r + 1] = _mm256_loadu_ps(out.add(r * ldo + 8));
            }
        }
        let (mut a, mut b) = (ap, panel);
        for _ in 0..k {
            let b0 = _mm256_loadu_ps(b);
            let b1 = _mm256_loadu_ps(b.add(8));
            for r in 0..MR {
                let av = _mm256_broadcast_ss(&*a.add(r));
                c[2 * r] = _mm256_fmadd_ps(av, b0, c[2 * r]);
                c[2 * r + 1] = _mm256_fmadd_ps(av, b1, c[2 * r + 1]);
            }
            a = a.add(MR);
            b = b.add(NR);
        }
        if let Some((bias, tanh)) = fin {
            let (bias0, bias1) = (_mm256_loadu_ps(bias.as_ptr()), _mm256_loadu_ps(bias.as_ptr().add(8)));
            for r in 0..MR {
                c[2 * r] = _mm256_add_ps(c[2 * r], bias0);
                c[2 * r + 1] = _mm256_add_ps(c[2 * r + 1], bias1);
                if tanh {
                    c[2 * r] = tanh8(c[2 * r]);
                    c[2 * r + 1] = tanh8(c[2 * r + 1]);
                }
            }
        }
        for r in 0..MR {
            _mm256_storeu_ps(out.add(r * ldo), c[2 * r]);
            _mm256_storeu_ps(out.add(r * ldo + 8), c[2 * r + 1]);
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn fma_chains(iters: usize) -> f32 {
        let mut acc = [_mm256_setzero_ps(); super::CHAINS];
        for (i, a) in acc.iter_mut().enumerate() {
            *a = _mm256_set1_ps(i as f32 * 1e-3);
        }
        let (x, y) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm256_fmadd_ps(*a, x, y);
            }
        }
        let mut s = _mm256_setzero_ps();
        for a in acc {
            s = _mm256_add_ps(s, a);
        }
        let mut lanes = [0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), s);
        lanes.iter().sum()
    }

    /// `Σ_k h[r, k]·w[k]` for every row (the screen's matrix-vector product).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dot_rows(h: &[f32], w: &[f32], out: &mut [f32]) {
        let k = w.len();
        for (row, o) in h.chunks_exact(k).zip(out.iter_mut()) {
            let mut acc = [_mm256_setzero_ps(); 4];
            let mut i = 0;
            while i + 32 <= k {
                for (j, a) in acc.iter_mut().enumerate() {
                    let x = _mm256_loadu_ps(row.as_ptr().add(i + 8 * j));
                    *a = _mm256_fmadd_ps(x, _mm256_loadu_ps(w.as_ptr().add(i + 8 * j)), *a);
                }
                i += 32;
            }
            let s = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
            let mut lanes = [0f32; 8];
            _mm256_storeu_ps(lanes.as_mut_ptr(), s);
            let mut t: f32 = lanes.iter().sum();
            while i < k {
                t += row[i] * w[i];
                i += 1;
            }
            *o = t;
        }
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use std::arch::aarch64::*;

    use super::{MR, NR};
    use crate::spnpb::fast::kernels::{TANH_A as A, TANH_B as B, TANH_CLAMP};

    #[inline(always)]
    unsafe fn tanh4(x: float32x4_t) -> float32x4_t {
        let x = vmaxq_f32(vdupq_n_f32(-TANH_CLAMP), vminq_f32(vdupq_n_f32(TANH_CLAMP), x));
        let x2 = vmulq_f32(x, x);
        let mut p = vdupq_n_f32(A[6]);
        for a in A[..6].iter().rev() {
            p = vfmaq_f32(vdupq_n_f32(*a), p, x2);
        }
        p = vmulq_f32(p, x);
        let mut q = vdupq_n_f32(B[3]);
        for b in B[..3].iter().rev() {
            q = vfmaq_f32(vdupq_n_f32(*b), q, x2);
        }
        vdivq_f32(p, q)
    }

    pub(super) unsafe fn fma_chains(iters: usize) -> f32 {
        let mut acc = [vdupq_n_f32(0.0); super::CHAINS];
        for (i, a) in acc.iter_mut().enumerate() {
            *a = vdupq_n_f32(i as f32 * 1e-3);
        }
        let (x, y) = (vdupq_n_f32(0.999_999), vdupq_n_f32(1e-7));
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = vfmaq_f32(y, *a, x);
            }
        }
        let mut s = vdupq_n_f32(0.0);
        for a in acc {
            s = vaddq_f32(s, a);
        }
        vaddvq_f32(s)
    }

    /// The 8 × 8 block: 16 accumulators, two weight vectors, two activation vectors whose
    /// lanes feed the multiply-adds.
    pub(super) unsafe fn tile(
        k: usize,
        ap: *const f32,
        panel: *const f32,
        accumulate: bool,
        fin: Option<(&[f32], bool)>,
        out: *mut f32,
        ldo: usize,
    ) {
        const _: () = assert!(MR == 8 && NR == 8);
        let mut c = [vdupq_n_f32(0.0); 16];
        if accumulate {
            for r in 0..MR {
                c[2 * r] = vld1q_f32(out.add(r * ldo));
                c[2 * r + 1] = vld1q_f32(out.add(r * ldo + 4));
            }
        }
        let (mut a, mut b) = (ap, panel);
        for _ in 0..k {
            let b0 = vld1q_f32(b);
            let b1 = vld1q_f32(b.add(4));
            let a0 = vld1q_f32(a);
            let a1 = vld1q_f32(a.add(4));
            macro_rules! row {
                ($r:expr, $av:expr, $lane:expr) => {
                    c[2 * $r] = vfmaq_laneq_f32::<$lane>(c[2 * $r], b0, $av);
                    c[2 * $r + 1] = vfmaq_laneq_f32::<$lane>(c[2 * $r + 1], b1, $av);
                };
            }
            row!(0, a0, 0);
            row!(1, a0, 1);
            row!(2, a0, 2);
            row!(3, a0, 3);
            row!(4, a1, 0);
            row!(5, a1, 1);
            row!(6, a1, 2);
            row!(7, a1, 3);
            a = a.add(MR);
            b = b.add(NR);
        }
        if let Some((bias, tanh)) = fin {
            let (bias0, bias1) = (vld1q_f32(bias.as_ptr()), vld1q_f32(bias.as_ptr().add(4)));
            for r in 0..MR {
                c[2 * r] = vaddq_f32(c[2 * r], bias0);
                c[2 * r + 1] = vaddq_f32(c[2 * r + 1], bias1);
                if tanh {
                    c[2 * r] = tanh4(c[2 * r]);
                    c[2 * r + 1] = tanh4(c[2 * r + 1]);
                }
            }
        }
        for r in 0..MR {
            vst1q_f32(out.add(r * ldo), c[2 * r]);
            vst1q_f32(out.add(r * ldo + 4), c[2 * r + 1]);
        }
    }
}

/// The CPU's fp32 multiply-add peak in GFLOP/s (2 per lane per FMA) on `threads` threads:
/// each runs independent chains of vector FMAs on registers for about `seconds`, enough
/// chains to cover the FMA latency of every core design here (Zen, Golden Cove,
/// Cortex-A72/A76: ≤ 5 cycles × 2 units). A CPU without a kernel here measures its scalar
/// `mul_add`.
pub fn fma_peak(threads: usize, seconds: f64) -> f64 {
    let threads = threads.max(1);
    // Calibrate one chunk's length on this thread, then run `threads` at once.
    let chunk = 1usize << 20;
    let t = std::time::Instant::now();
    let mut n = 0usize;
    while t.elapsed().as_secs_f64() < 0.02 {
        std::hint::black_box(fma_chains(chunk));
        n += 1;
    }
    let chunks = ((n as f64) * seconds / t.elapsed().as_secs_f64()).ceil().max(1.0) as usize;
    let start = std::sync::Barrier::new(threads);
    let times: Vec<f64> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    start.wait();
                    let t = std::time::Instant::now();
                    for _ in 0..chunks {
                        std::hint::black_box(fma_chains(chunk));
                    }
                    t.elapsed().as_secs_f64()
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().expect("peak thread")).collect()
    });
    let slowest = times.iter().copied().fold(0.0, f64::max);
    let flops_per_iter = 2.0 * (CHAINS * LANES) as f64;
    threads as f64 * chunks as f64 * chunk as f64 * flops_per_iter / slowest / 1e9
}

/// Independent FMA chains of [`fma_peak`] and the fp32 lanes of one register.
const CHAINS: usize = 12;
#[cfg(target_arch = "x86_64")]
const LANES: usize = 8;
#[cfg(target_arch = "aarch64")]
const LANES: usize = 4;
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
const LANES: usize = 1;

/// `iters` rounds of CHAINS vector FMAs; returns a sum so nothing is optimized away.
fn fma_chains(iters: usize) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if available() {
        // SAFETY: AVX2 and FMA are present.
        return unsafe { x86::fma_chains(iters) };
    }
    #[cfg(target_arch = "aarch64")]
    {
        // SAFETY: NEON is part of aarch64.
        return unsafe { neon::fma_chains(iters) };
    }
    #[allow(unreachable_code)]
    {
        let mut acc = [0f32; CHAINS * LANES];
        for (i, a) in acc.iter_mut().enumerate() {
            *a = i as f32 * 1e-3;
        }
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = a.mul_add(0.999_999, 1e-7);
            }
        }
        acc.iter().sum()
    }
}

/// `out[r] = Σ_k h[r, k]·w[k]` over rows of `w.len()` values, split over `threads` threads.
pub fn dot_rows_par(h: &[f32], w: &[f32], out: &mut [f32], threads: usize) {
    let k = w.len();
    assert_eq!(h.len(), k * out.len());
    let per = out.len().div_ceil(threads.max(1)).max(1);
    std::thread::scope(|s| {
        for (hc, oc) in h.chunks(per * k).zip(out.chunks_mut(per)) {
            s.spawn(move || dot_rows(hc, w, oc));
        }
    });
}

fn dot_rows(h: &[f32], w: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if available() {
        // SAFETY: AVX2 and FMA are present; `h` holds `out.len()` rows of `w.len()`.
        unsafe { x86::dot_rows(h, w, out) };
        return;
    }
    for (row, o) in h.chunks_exact(w.len()).zip(out.iter_mut()) {
        *o = row.iter().zip(w).map(|(a, b)| a * b).sum();
    }
}

#[cfg(test)]
mod tests {
    use tch::{Kind, Tensor};

    use super::*;

    fn check(rows: usize, k: usize, n: usize, tanh: bool) {
        tch::manual_seed((rows * 7 + k * 3 + n) as i64);
        let a = Tensor::randn([rows as i64, k as i64], (Kind::Float, tch::Device::Cpu));
        let w = Tensor::randn([k as i64, n as i64], (Kind::Float, tch::Device::Cpu)) * (1.0 / (k as f64).sqrt());
        let b = Tensor::randn([n as i64], (Kind::Float, tch::Device::Cpu));
        let mut want = a.mm(&w) + &b;
        if tanh {
            want = want.tanh();
        }
        let (av, wv, bv) = (
            Vec::<f32>::try_from(a.reshape([-1])).unwrap(),
            Vec::<f32>::try_from(w.reshape([-1])).unwrap(),
            Vec::<f32>::try_from(&b).unwrap(),
        );
        let packed = PackedB::new(&wv, k, n);
        let ldc = n + 3;
        let mut c = vec![f32::NAN; rows * ldc];
        let epi = if tanh { Epilogue::BiasTanh(&bv) } else { Epilogue::Bias(&bv) };
        gemm_rows(&av, rows, &packed, epi, &mut c, ldc, &mut Vec::new());
        let want = Vec::<f32>::try_from(want.reshape([-1])).unwrap();
        for r in 0..rows {
            for j in 0..n {
                let (g, e) = (c[r * ldc + j], want[r * n + j]);
                assert!((g - e).abs() <= 2e-5 * (1.0 + e.abs()), "{rows}×{k}×{n} tanh={tanh} at ({r},{j}): {g} vs {e}");
            }
            // The padding between rows is never written.
            assert!(c[r * ldc + n..(r + 1) * ldc].iter().all(|x| x.is_nan()));
        }
    }

    #[test]
    fn products_match_libtorch_at_every_edge() {
        for &(rows, k, n) in &[
            (1, 1, 1),
            (5, 7, 15),
            (6, 16, 16),
            (7, 100, 17),
            (MC + 5, 300, 500),
            (2 * MC, 4, 100),
            (13, 1032, 40),
            (MR, 2 * KC + 1, NR),
        ] {
            check(rows, k, n, false);
            check(rows, k, n, true);
        }
    }

    #[test]
    fn the_generic_block_matches_the_kernel() {
        let k = 37;
        let ap: Vec<f32> = (0..k * MR).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0).collect();
        let panel: Vec<f32> = (0..k * NR).map(|i| ((i * 53 % 97) as f32 - 48.0) / 60.0).collect();
        let bias: Vec<f32> = (0..NR).map(|i| i as f32 / NR as f32 - 0.5).collect();
        for tanh in [false, true] {
            let (mut x, mut y) = ([0.25f32; MR * NR], [0.25f32; MR * NR]);
            // SAFETY: both buffers are MR × NR with stride NR.
            unsafe {
                tile_kernel(k, &ap, &panel, true, Some((&bias, tanh)), x.as_mut_ptr(), NR);
                tile_generic(k, &ap, &panel, true, Some((&bias, tanh)), y.as_mut_ptr(), NR);
            }
            for (a, b) in x.iter().zip(&y) {
                assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
            }
        }
    }

    #[test]
    fn dot_rows_match_libtorch() {
        let h = Tensor::randn([37, 500], (Kind::Float, tch::Device::Cpu));
        let w = Tensor::randn([500], (Kind::Float, tch::Device::Cpu));
        let want = Vec::<f32>::try_from(h.mv(&w)).unwrap();
        let mut got = vec![0f32; 37];
        dot_rows_par(&Vec::<f32>::try_from(h.reshape([-1])).unwrap(), &Vec::<f32>::try_from(&w).unwrap(), &mut got, 2);
        for (g, e) in got.iter().zip(&want) {
            assert!((g - e).abs() <= 1e-4 * (1.0 + e.abs()), "{g} vs {e}");
        }
    }
}
