//! The hand-tuned implementations of SPNPB's passes, apart from the procedures that use them.
//!
//! The paper's procedures — training (`train`), the online PB update (`pb`) and view
//! control (`control`) — hold the maths, the schedule and the bookkeeping. What they need
//! computed fast they ask of a small number of traits, each with one reference
//! implementation in plain tch (`reference`) and the fused implementations beside it:
//!
//! | trait | what | reference | fused |
//! |---|---|---|---|
//! | [`PbPass`] | loss and gradient of the ring buffer with respect to p | [`TorchPass`] (fp32) | [`LanePass`](pb_lanes::LanePass): bf16, rows over lane threads, each lane on AMX tiles (`pb_amx`) or libtorch's products, elementwise steps fused (`kernels`) |
//! | [`CandidateCache`] | the view controller's per-p activations of its N_init candidates, and their screen | [`TorchCandidates`] (fp32) | `candidates::TorchBf16` (bf16 or byte-coded, libtorch's products, VNNI dots), `candidates_amx` (byte-coded on AMX tiles) |
//!
//! Beside them: [`Exact`], the fast controller's fp32 scoring of a few hundred rows with a
//! hand-written gradient (its batches split over the `pool` helper thread), and `adam`,
//! training's fused Adam. Which implementation runs is decided once, at construction
//! ([`pb_pass`], [`candidate_cache`]), from the configuration and what the CPU has
//! ([`Backend::detect`]); the procedures never know which one it is. x86_64 CPUs with
//! AVX512-BF16 but no AMX run the same fused passes on libtorch's products and the kernels'
//! AVX-512 or generic code; CPUs without native bf16 (AVX2-only x86_64, aarch64) fall back
//! to the fp32 references, and training runs in fp32 there too.
//!
//! Every fused implementation is tested against the reference on the same inputs (the
//! tests below and in `control`); a test that needs AMX says `SKIPPED` in its output on a
//! CPU without it.

pub(crate) mod adam;
mod candidates;
#[cfg(target_arch = "x86_64")]
mod candidates_amx;
mod candidates_f32;
mod exact;
pub(crate) mod gemm;
pub(crate) mod kernels;
#[cfg(target_arch = "x86_64")]
mod pb_amx;
mod pb_f32;
mod pb_lanes;
mod pool;
mod reference;

use tch::Tensor;

pub(crate) use exact::Exact;
pub(crate) use reference::{TorchCandidates, TorchPass};

use super::{PbPrecision, ScreenPrecision, Spnpb};

/// Which implementations of SPNPB's passes may run: the CPU's choice
/// ([`Backend::detect`]), or one a caller forces (tests run every path on every machine;
/// `GAZE_SPNPB_BACKEND` forces one for a whole process).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// The fused implementations on AMX tiles (and AVX-512): x86_64 CPUs with AMX-BF16,
    /// unless `GAZE_NO_AMX` is set.
    Amx,
    /// The fused implementations on libtorch's products and the kernels' runtime-selected
    /// AVX-512 or generic code: other x86_64 CPUs with native bf16 (AVX512-BF16). Forced on
    /// a CPU without native bf16 it runs, on libtorch's emulated bf16, many times slower.
    Portable,
    /// The fp32 references only, whatever precision is configured: CPUs without native
    /// bf16 ([`crate::cpu::native_bf16`]), where libtorch's bf16 products are emulated and
    /// many times slower than fp32 (x86_64 with AVX2 only, most laptops' CPUs; aarch64: a
    /// Pi 4/5 or a Jetson's cores).
    Reference,
}

impl Backend {
    /// What this process runs: `GAZE_SPNPB_BACKEND` (`reference`, `portable`, `amx`) where
    /// it is set and can run here, else the best this CPU allows ([`Backend::native`]).
    pub fn detect() -> Backend {
        static CHOSEN: std::sync::OnceLock<Backend> = std::sync::OnceLock::new();
        *CHOSEN.get_or_init(|| {
            let b = Backend::forced_or_native();
            tracing::info!("SPNPB runs the {} paths ({})", b.name(), b.what());
            b
        })
    }

    fn forced_or_native() -> Backend {
        {
            let Some(v) = std::env::var_os("GAZE_SPNPB_BACKEND") else { return Backend::native() };
            let v = v.to_string_lossy().to_ascii_lowercase();
            match Backend::parse(&v) {
                Some(Backend::Amx) if !amx_available() => {
                    tracing::warn!(
                        "GAZE_SPNPB_BACKEND=amx, but this CPU or process has no AMX: {:?}",
                        Backend::native()
                    );
                    Backend::native()
                }
                Some(b) => {
                    tracing::info!("GAZE_SPNPB_BACKEND={}: forced", b.name());
                    b
                }
                None => {
                    tracing::warn!("GAZE_SPNPB_BACKEND={v:?} is none of reference, portable, amx; ignored");
                    Backend::native()
                }
            }
        }
    }

    /// What runs on this backend, for the log.
    pub fn what(self) -> &'static str {
        match self {
            Backend::Amx => "bf16 training, PB update and candidate cache on AMX tiles",
            Backend::Portable => "bf16 training, PB update and candidate cache on libtorch's products",
            Backend::Reference => "fp32 training, PB update and candidate cache",
        }
    }

    /// The best this CPU and process allow.
    pub fn native() -> Backend {
        if amx_available() {
            Backend::Amx
        } else if cfg!(target_arch = "x86_64") && crate::cpu::native_bf16() {
            Backend::Portable
        } else {
            Backend::Reference
        }
    }

    /// Every backend that can run in this process, the reference first: `Portable` always
    /// (emulated where the CPU has no bf16), `Amx` where the CPU has it. What the tests
    /// that depend on precision loop over.
    pub fn runnable() -> Vec<Backend> {
        let mut v = vec![Backend::Reference, Backend::Portable];
        if amx_available() {
            v.push(Backend::Amx);
        }
        v
    }

    /// `reference`, `portable` or `amx`.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Amx => "amx",
            Backend::Portable => "portable",
            Backend::Reference => "reference",
        }
    }

    /// The inverse of [`Backend::name`].
    pub fn parse(s: &str) -> Option<Backend> {
        [Backend::Amx, Backend::Portable, Backend::Reference].into_iter().find(|b| b.name() == s)
    }

    /// Whether a configured bf16 precision is honoured (training's batches, the PB
    /// update's products, the candidate cache); the reference runs fp32 whatever it says.
    pub fn bf16(self) -> bool {
        self != Backend::Reference
    }
}

/// Whether this CPU has AMX-BF16 and this process may use it (`GAZE_NO_AMX` unset).
pub fn amx_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        kernels::amx::available()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The online PB update's pass: loss and gradient with respect to p over buffered rows.
pub(crate) trait PbPass: Send {
    /// The mean NLL (or mean squared error) of the rows `(u, s)` (normalized, fp32,
    /// contiguous) at `p`, and its gradient with respect to p.
    fn loss_and_grad(&mut self, model: &Spnpb, u: &Tensor, s: &Tensor, p: &[f32]) -> (f64, Vec<f32>);
    /// The loss alone (a forward pass), where this pass computes in fp32 ([`PbPass::fp32`]);
    /// `None` from a reduced-precision pass, whose losses are not the reference's.
    fn fp32_loss(&self, model: &Spnpb, u: &Tensor, s: &Tensor, p: &[f32]) -> Option<f64>;
    /// Which implementation this is (benchmarks, logs).
    fn name(&self) -> &'static str;
}

/// The PB update's pass for `precision`: fp32 (or [`Backend::Reference`]) is the
/// reference; bf16 the fused lanes over `threads` threads for at most `n_max` rows, on AMX
/// with [`Backend::Amx`].
pub(crate) fn pb_pass(
    model: &Spnpb,
    precision: PbPrecision,
    n_max: usize,
    threads: usize,
    backend: Backend,
) -> Box<dyn PbPass> {
    match (precision, backend) {
        (PbPrecision::F32, _) | (_, Backend::Reference) => {
            // fp32 on a CPU without native bf16: the blocked kernels where it has them. CPUs
            // with bf16 have AVX-512, where libtorch's fp32 products are the faster.
            if backend == Backend::Reference && gemm::available() && model.net_config().parametric_bias {
                Box::new(pb_f32::GemmPass::new(model, threads))
            } else {
                Box::new(TorchPass::new(model))
            }
        }
        (PbPrecision::Bf16, _) => Box::new(pb_lanes::LanePass::new(model, n_max, threads, backend == Backend::Amx)),
    }
}

/// The view controller's per-p cache of its candidates' last hidden activations.
pub(crate) trait CandidateCache: Send {
    /// Computes the activations of the candidates `u0` (normalized, [N, N_u]) at `p`, and
    /// their ‖τ̂‖, in this cache's buffers (reused from the previous p).
    fn build(&mut self, model: &Spnpb, u0: &Tensor, p: &Tensor);
    /// Per candidate, the cached last activations times `w_q` (H_last values): q·v̂ minus
    /// its offset, in the cache's precision.
    fn scores(&self, w_q: &[f32], out: &mut [f32]);
    /// ‖τ̂‖ (N·m) of every candidate at the p of the last build.
    fn tau_norm(&self) -> &[f32];
    /// Which implementation this is (benchmarks, logs).
    fn name(&self) -> &'static str;
}

/// The candidate cache for `precision`: fp32 (or [`Backend::Reference`]) is the
/// reference; bf16 and the byte-coded int8 run libtorch's bf16 products, int8 on AMX tiles
/// with [`Backend::Amx`].
pub(crate) fn candidate_cache(model: &Spnpb, precision: ScreenPrecision, backend: Backend) -> Box<dyn CandidateCache> {
    if backend == Backend::Reference || precision == ScreenPrecision::F32 {
        // fp32 on a CPU without native bf16: the blocked kernels where it has them (as for
        // the PB pass, libtorch's products on the AVX-512 CPUs that have bf16).
        return if backend == Backend::Reference && gemm::available() {
            Box::new(candidates_f32::F32Blocked::new(model))
        } else {
            Box::new(TorchCandidates::new())
        };
    }
    match precision {
        ScreenPrecision::F32 => unreachable!("handled above"),
        ScreenPrecision::Bf16 => Box::new(candidates::TorchBf16::new(model, false)),
        ScreenPrecision::Int8 => {
            #[cfg(target_arch = "x86_64")]
            if backend == Backend::Amx {
                if let Some(c) = candidates_amx::AmxCandidates::new(model) {
                    return Box::new(c);
                }
            }
            let _ = backend;
            Box::new(candidates::TorchBf16::new(model, true))
        }
    }
}

/// Threads for the fast controller's own passes: the per-p cache build, the screening dot
/// products, and the fp32 re-scoring and line-search batches, which split their rows over
/// the calling thread and the helper (`pool`) when this is 2 or more. At least two where
/// the machine has them, whatever torch's thread count: two cores get through these passes
/// faster than one (session 3, the dot products over 30000 × 500 bf16: 2.66 against
/// 1.58 ms; the first instruction after a p change: 59.6 against 48.1 ms), while torch's own
/// small ops run best on one thread.
pub(crate) fn pass_threads() -> usize {
    // Looked up once: on Linux it reads the affinity mask and cgroup quota, not free on an
    // instruction's path.
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let cores = *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    (tch::get_num_threads().max(1) as usize).max(cores.min(2))
}

/// 0: every core; else the limit [`set_large_pass_threads`] set.
static LARGE_PASS_THREADS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Threads for the passes large enough to pay for spawning threads (the fp32 candidate
/// cache's 30000 rows through the network, ~5 G multiply-adds): every core this process may
/// use, unless [`set_large_pass_threads`] set a limit.
pub fn large_pass_threads() -> usize {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let cores = *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    match LARGE_PASS_THREADS.load(std::sync::atomic::Ordering::Relaxed) {
        0 => cores,
        n => n,
    }
}

/// Limits [`large_pass_threads`] (`None`: every core again): benchmarks compare 1 thread
/// with 2.
pub fn set_large_pass_threads(n: Option<usize>) {
    LARGE_PASS_THREADS.store(n.unwrap_or(0), std::sync::atomic::Ordering::Relaxed);
}

/// Wakes the helper thread ahead of an instruction's passes, where they will split over it:
/// waking it at the first pass would cost more than the half-pass it takes.
pub(crate) fn wake_helper() {
    if pass_threads() >= 2 {
        pool::warm();
    }
}

/// Says on the test output, past the harness's capture, that a test compared nothing.
#[cfg(test)]
pub(crate) fn report_skipped(test: &str, why: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "test {test} ... SKIPPED: {why}");
}

#[cfg(test)]
mod tests;
