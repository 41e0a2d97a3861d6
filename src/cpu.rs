//! What this CPU can do that decides which implementation of a pass runs.

/// Whether this CPU does bfloat16 arithmetic natively (AVX512-BF16; every CPU with AMX has
/// it). Elsewhere libtorch emulates its bf16 products: on a 2-core AMD EPYC with AVX2 and
/// no AVX-512, a training epoch of the first start's 6 trials took 4.4 s in bf16 against
/// 0.42 s in fp32 (0.17 s in bf16 on an AMX machine), so bf16 is used only where this
/// holds.
pub fn native_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
