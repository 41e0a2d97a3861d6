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

/// The CPU's model, core count and the features that decide gaze's paths, in one line (for
/// `gaze bench` and the logs): e.g. `AMD EPYC, 2 cores, x86_64 avx2 fma`.
pub fn description() -> String {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| {
            let (k, v) = l.split_once(':')?;
            matches!(k.trim(), "model name" | "Model" | "Hardware").then(|| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut features: Vec<&str> = vec![std::env::consts::ARCH];
    #[cfg(target_arch = "x86_64")]
    {
        for (name, on) in [
            ("avx2", std::arch::is_x86_feature_detected!("avx2")),
            ("fma", std::arch::is_x86_feature_detected!("fma")),
            ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
            ("avx512bf16", std::arch::is_x86_feature_detected!("avx512bf16")),
        ] {
            if on {
                features.push(name);
            }
        }
        // AMX as the kernel reports it in /proc/cpuinfo (whether this process may use it is
        // `spnpb::amx_available`'s question, a layer above).
        if cpuinfo.lines().any(|l| l.starts_with("flags") && l.split_whitespace().any(|f| f == "amx_tile")) {
            features.push("amx");
        }
    }
    #[cfg(target_arch = "aarch64")]
    features.push("neon");
    format!("{model}, {cores} core{}, {}", if cores == 1 { "" } else { "s" }, features.join(" "))
}
