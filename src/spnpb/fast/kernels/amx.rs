//! bf16 matrix products on Intel AMX tiles, with the weights packed once and a fused
//! epilogue per output block, for the PB update.
//!
//! Each libtorch bf16 product costs ~18 µs of fixed overhead (dispatch, a oneDNN primitive
//! built per call, the weights re-packed per call) on the 2-core reference machine, and the
//! update runs 18 of them per lane. Here the weights are packed once into the tile layout,
//! and each 32×32 block of the output goes from the accumulator tiles straight into the
//! caller's elementwise pass (tanh, the NLL, …) while it is in L1.
//!
//! AMX instructions are emitted with `asm!`: Rust's AMX intrinsics are not stable. The
//! kernel uses all eight tiles as 16 rows × 64 bytes: four fp32 accumulators (2×2 blocks of
//! 16×16), two A tiles (16 rows × 32 bf16) and two B tiles (16 pairs of K × 16 columns, in
//! the VNNI order `TDPBF16PS` reads).

use std::arch::asm;
use std::sync::OnceLock;

/// Whether this CPU has AMX-BF16 and the kernel allows this process to use the tile state.
pub fn available() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        if std::env::var_os("GAZE_NO_AMX").is_some() {
            return false;
        }
        // SAFETY: CPUID leaf 7 exists on every x86-64 CPU this code can run on (the call
        // is a safe function from Rust 1.94 on, an unsafe one before).
        #[allow(unused_unsafe)]
        let leaf7 = unsafe { std::arch::x86_64::__cpuid_count(7, 0) };
        let (bf16, tile) = ((leaf7.edx >> 22) & 1 == 1, (leaf7.edx >> 24) & 1 == 1);
        // The epilogues are AVX-512 (F, BW, VL) code.
        if !(bf16 && tile && super::has_avx512()) {
            return false;
        }
        // Linux hands out the 8 KiB tile state only on request (arch_prctl
        // ARCH_REQ_XCOMP_PERM for XFEATURE_XTILEDATA); libtorch asks too, and asking twice
        // is harmless.
        const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
        const XFEATURE_XTILEDATA: libc::c_long = 18;
        // SAFETY: a plain system call with integer arguments.
        unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
    })
}

/// Rounds up to a multiple of `m`.
pub const fn round_up(x: usize, m: usize) -> usize {
    x.div_ceil(m) * m
}

/// Row stride (in bf16 elements) of an A operand whose K is padded to `kp`: a stride that is
/// a multiple of 1 KiB maps a tile's 16 rows onto a few L1 sets, so such strides get one
/// more cache line (measured: [100, 512] × [512, 1032] 281 µs at stride 1024 B, 197 µs at
/// 1088 B).
pub fn a_stride(kp: usize) -> usize {
    if (kp * 2).is_multiple_of(1024) {
        kp + 32
    } else {
        kp
    }
}

/// 64-byte aligned storage of bf16 values (tile loads are fastest from aligned rows).
pub struct Aligned {
    raw: Vec<u16>,
    off: usize,
    len: usize,
}

impl Aligned {
    pub fn zeros(len: usize) -> Aligned {
        let raw = vec![0u16; len + 32];
        let off = raw.as_ptr().align_offset(64);
        Aligned { raw, off, len }
    }

    pub fn as_slice(&self) -> &[u16] {
        &self.raw[self.off..self.off + self.len]
    }

    pub fn as_mut_slice(&mut self) -> &mut [u16] {
        &mut self.raw[self.off..self.off + self.len]
    }
}

/// The B operand [K, N] of `C = A·B` in tile order: for every pair of 16-column tiles,
/// every 32-deep step of K, 16 rows of 32 bf16 (K pairs interleaved per column).
pub struct PackedB {
    data: Aligned,
    /// K padded to a multiple of 32, and its number of 32-steps.
    pub kp: usize,
    k_steps: usize,
    /// Output columns, padded to a multiple of 32 (two tiles).
    pub np: usize,
}

impl PackedB {
    /// Packs `value(k, n)` for k < `kp`, n < `np` (padded to 32; return 0 in the padding).
    pub fn from_fn(kp: usize, np: usize, value: impl Fn(usize, usize) -> f32) -> PackedB {
        let (kp, np) = (round_up(kp, 32), round_up(np, 32));
        let k_steps = kp / 32;
        let mut data = Aligned::zeros(kp * np);
        let d = data.as_mut_slice();
        for tile in 0..np / 16 {
            for step in 0..k_steps {
                let base = (tile * k_steps + step) * 512;
                for r in 0..16 {
                    for j in 0..16 {
                        for q in 0..2 {
                            let v = value(32 * step + 2 * r + q, 16 * tile + j);
                            d[base + r * 32 + 2 * j + q] = super::f32_to_bf16(v);
                        }
                    }
                }
            }
        }
        PackedB { data, kp, k_steps, np }
    }
}

/// One 32×32 block of fp32 results, row-major (stride 32).
pub type Block = [f32; 32 * 32];

#[repr(C, align(64))]
struct TileConfig([u8; 64]);

/// Palette 1, all eight tiles 16 rows × 64 bytes.
const CONFIG: TileConfig = {
    let mut c = [0u8; 64];
    c[0] = 1;
    let mut t = 0;
    while t < 8 {
        c[16 + 2 * t] = 64;
        c[48 + t] = 16;
        t += 1;
    }
    TileConfig(c)
};

/// `C = A·B` for the first `rows` rows of `a` (bf16, row stride `lda`, at least
/// `round_up(rows, 32)` rows and `b.kp` columns readable, all finite), handing every 32×32
/// block of C to `epilogue(row0, col0, block)`; rows of a block at or past `rows` hold
/// garbage, and columns past B's real N hold exact zeros times A.
///
/// # Safety
/// [`available`] must have returned true, and `a` must be as described.
pub unsafe fn gemm(a: &[u16], lda: usize, rows: usize, b: &PackedB, mut epilogue: impl FnMut(usize, usize, &Block)) {
    let rp = round_up(rows, 32);
    assert!(lda >= b.kp && a.len() >= (rp - 1) * lda + b.kp, "A operand too small");
    let mut block: Block = [0.0; 32 * 32];
    let (sa, sb) = (lda * 2, 64usize);
    let bd = b.data.as_slice().as_ptr();
    asm!("ldtilecfg [{0}]", in(reg) CONFIG.0.as_ptr());
    for m in (0..rp).step_by(32) {
        let a0 = a.as_ptr().add(m * lda);
        let a1 = a0.add(16 * lda);
        for pair in 0..b.np / 32 {
            let b0 = bd.add(2 * pair * b.k_steps * 512);
            let b1 = b0.add(b.k_steps * 512);
            asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3");
            for step in 0..b.k_steps {
                asm!(
                    "tileloadd tmm4, [{a0} + {sa}]",
                    "tileloadd tmm5, [{a1} + {sa}]",
                    "tileloadd tmm6, [{b0} + {sb}]",
                    "tileloadd tmm7, [{b1} + {sb}]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    a0 = in(reg) a0.add(32 * step),
                    a1 = in(reg) a1.add(32 * step),
                    b0 = in(reg) b0.add(512 * step),
                    b1 = in(reg) b1.add(512 * step),
                    sa = in(reg) sa,
                    sb = in(reg) sb,
                    options(nostack, readonly),
                );
            }
            let c = block.as_mut_ptr();
            asm!(
                "tilestored [{c0} + {s}], tmm0",
                "tilestored [{c1} + {s}], tmm1",
                "tilestored [{c2} + {s}], tmm2",
                "tilestored [{c3} + {s}], tmm3",
                c0 = in(reg) c,
                c1 = in(reg) c.add(16),
                c2 = in(reg) c.add(512),
                c3 = in(reg) c.add(528),
                s = in(reg) 128usize,
                options(nostack),
            );
            epilogue(m, 32 * pair, &block);
        }
    }
    asm!("tilerelease", options(nostack, nomem));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spnpb::fast::kernels::{bf16_to_f32, f32_to_bf16};

    #[test]
    fn gemm_matches_a_plain_product() {
        if !available() {
            crate::spnpb::fast::report_skipped("gemm_matches_a_plain_product", "no AMX on this CPU");
            return;
        }
        for (m, k, n) in [(37usize, 100usize, 300usize), (100, 500, 1032), (5, 7, 3), (64, 512, 40)] {
            let kp = round_up(k, 32);
            let lda = a_stride(kp);
            let mut a = Aligned::zeros(round_up(m, 32) * lda);
            let av: Vec<f32> = (0..m * k).map(|i| ((i * 7919 % 1000) as f32) / 500.0 - 1.0).collect();
            let bv: Vec<f32> = (0..k * n).map(|i| ((i * 104_729 % 1000) as f32) / 500.0 - 1.0).collect();
            for i in 0..m {
                for j in 0..k {
                    a.as_mut_slice()[i * lda + j] = f32_to_bf16(av[i * k + j]);
                }
            }
            let b = PackedB::from_fn(k, n, |r, c| if r < k && c < n { bv[r * n + c] } else { 0.0 });
            let mut c = vec![f32::NAN; m * n];
            let mut padding_zero = true;
            // SAFETY: AMX is available (checked above); `a` holds `m` rows padded to whole
            // blocks and tiles, and the epilogue writes only within `c`.
            unsafe {
                gemm(a.as_slice(), lda, m, &b, |r0, c0, blk| {
                    for r in 0..32 {
                        for j in 0..32 {
                            let (rr, cc) = (r0 + r, c0 + j);
                            if rr < m && cc < n {
                                c[rr * n + cc] = blk[r * 32 + j];
                            } else if rr < m && blk[r * 32 + j] != 0.0 {
                                padding_zero = false;
                            }
                        }
                    }
                })
            };
            assert!(padding_zero, "padding columns must come out 0");
            let mut worst = 0f32;
            for i in 0..m {
                for j in 0..n {
                    let want: f32 = (0..k)
                        .map(|q| bf16_to_f32(a.as_slice()[i * lda + q]) * bf16_to_f32(f32_to_bf16(bv[q * n + j])))
                        .sum();
                    worst = worst.max((want - c[i * n + j]).abs() / (1.0 + want.abs()));
                }
            }
            assert!(worst < 1e-4, "[{m},{k}]x[{k},{n}]: {worst}");
        }
    }
}
