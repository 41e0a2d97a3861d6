//! Every fused implementation against the reference, on the same inputs.

use tch::{Device, Kind, Tensor};

use super::*;
use crate::arm::JointLimits;
use crate::spnpb::synthetic::SyntheticWorld;
use crate::spnpb::{net, train, ControlConfig, TrainConfig, ViewController};
use crate::store::{Dataset, N_U};

/// A model trained with `cfg` on `data`, and the first `rows` samples of trial `trial`
/// normalized as the PB updater buffers them: (u [rows, N_u], s [rows, N_s]).
fn model_and_rows(data: &Dataset, cfg: &TrainConfig, trial: usize, rows: usize) -> (Spnpb, Tensor, Tensor) {
    let m = train(data, cfg, |_| {}).unwrap().model;
    let samples = &data.trials[trial].samples[..rows];
    let u: Vec<f32> = samples.iter().flat_map(|s| s.u).collect();
    let s: Vec<f32> = samples.iter().flat_map(|s| s.v.iter().chain(&s.tau).copied()).collect();
    let _g = tch::no_grad_guard();
    let u = m.normalize_u(&Tensor::from_slice(&u).view([rows as i64, N_U as i64])).contiguous();
    let s = m.normalize_s(&Tensor::from_slice(&s).view([rows as i64, -1])).contiguous();
    (m, u, s)
}

fn norm(v: &[f32]) -> f32 {
    v.iter().map(|x| x * x).sum::<f32>().sqrt()
}

/// The reference's hand-written backward pass agrees with autograd through the trainable
/// network.
#[test]
fn reference_pass_matches_autograd() {
    tch::set_num_threads(1);
    let data = SyntheticWorld::new(6).dataset(&[("a", -1.0), ("b", 1.0)], 60, 2);
    for stochastic in [true, false] {
        let mut cfg = TrainConfig { max_epochs: 2, batch_size: 30, ..TrainConfig::default() };
        cfg.net.stochastic = stochastic;
        let (m, u, s) = model_and_rows(&data, &cfg, 1, 50);
        let p = [0.3f32, -0.7];
        let (loss, g) = tch::no_grad(|| TorchPass::new(&m).loss_and_grad(&m, &u, &s, &p));
        let pv = Tensor::from_slice(&p).set_requires_grad(true);
        let x = Tensor::cat(&[u.shallow_clone(), pv.view([1, 2]).expand([50, 2], false)], 1);
        let l = net::loss(m.net_config(), &m.net().forward(&x), &s);
        let ga = Tensor::run_backward(&[&l], &[&pv], false, false).pop().unwrap();
        assert!((l.double_value(&[]) - loss).abs() < 1e-5 * loss.abs().max(1.0), "{loss} vs {l:?}");
        let ga: Vec<f32> = Vec::try_from(&ga).unwrap();
        for (a, b) in g.iter().zip(&ga) {
            assert!((a - b).abs() <= 1e-4 * b.abs().max(1e-3), "manual {g:?} vs autograd {ga:?}");
        }
    }
}

/// The fp32 pass on the blocked kernels gives the reference's loss and gradient to fp32's
/// precision (the rational tanh, the polynomial exp and the order of sums differ), for both
/// losses, on 1 and 2 threads, with row counts that do not fill the register blocks.
#[test]
fn gemm_f32_pass_matches_the_reference() {
    if !super::gemm::available() {
        report_skipped("gemm_f32_pass_matches_the_reference", "no fp32 kernels for this CPU");
        return;
    }
    tch::set_num_threads(1);
    let data = SyntheticWorld::new(64).dataset(&[("a", -1.0), ("b", 1.0)], 300, 4);
    for stochastic in [true, false] {
        let mut cfg = TrainConfig { max_epochs: 20, val_fraction: 0.0, ..TrainConfig::default() };
        cfg.net.stochastic = stochastic;
        let (m, u_all, s_all) = model_and_rows(&data, &cfg, 0, 200);
        for rows in [1, 13, 200] {
            let _g = tch::no_grad_guard();
            let (u, s) = (u_all.narrow(0, 0, rows).contiguous(), s_all.narrow(0, 0, rows).contiguous());
            for threads in [1, 2] {
                let mut pass = pb_pass(&m, PbPrecision::F32, 200, threads, Backend::Reference);
                assert_eq!(pass.name(), "gemm_f32");
                for p in [[0.0f32, 0.0], [0.5, 0.2], [-1.0, 2.0]] {
                    let (lr, a) = TorchPass::new(&m).loss_and_grad(&m, &u, &s, &p);
                    let (lg, b) = pass.loss_and_grad(&m, &u, &s, &p);
                    let ctx = format!("stochastic {stochastic}, {rows} rows, {threads} threads, p {p:?}");
                    assert!((lr - lg).abs() < 1e-5 * lr.abs().max(1.0), "{ctx}: loss {lr} vs {lg}");
                    let scale = norm(&a).max(1e-6);
                    for (x, y) in a.iter().zip(&b) {
                        assert!((x - y).abs() < 1e-3 * scale, "{ctx}: gradient {a:?} vs {b:?}");
                    }
                }
            }
        }
    }
}

/// The fused bf16 lanes (libtorch's products, and AMX tiles where the CPU has them) give
/// nearly the fp32 reference's loss and gradient, for both losses, on a model of the
/// paper's size trained until its variances are small.
#[test]
fn fused_lanes_are_close_to_the_reference() {
    tch::set_num_threads(1);
    let data = SyntheticWorld::new(64).dataset(&[("a", -1.0), ("b", 1.0)], 300, 4);
    let mut backends = vec![Backend::Portable];
    if amx_available() {
        backends.push(Backend::Amx);
    } else {
        report_skipped("fused_lanes_are_close_to_the_reference (AMX lanes)", "no AMX on this CPU");
    }
    for stochastic in [true, false] {
        let mut cfg = TrainConfig { max_epochs: 40, val_fraction: 0.0, ..TrainConfig::default() };
        cfg.net.stochastic = stochastic;
        let (m, u, s) = model_and_rows(&data, &cfg, 0, 150);
        let _g = tch::no_grad_guard();
        for &backend in &backends {
            let mut fused = pb_pass(&m, PbPrecision::Bf16, 200, 2, backend);
            assert_eq!(fused.name(), if backend == Backend::Amx { "lanes_bf16_amx" } else { "lanes_bf16_torch" });
            for p in [[0.0f32, 0.0], [0.5, 0.2], [-1.0, 2.0]] {
                let (l32, a) = TorchPass::new(&m).loss_and_grad(&m, &u, &s, &p);
                let (l16, b) = fused.loss_and_grad(&m, &u, &s, &p);
                assert!((l32 - l16).abs() < 5e-3 * l32.abs().max(1.0), "{backend:?}: {l32} vs {l16}");
                let dot: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
                let (na, nb) = (norm(&a), norm(&b));
                assert!(
                    dot / (na * nb) > 0.99 && (na - nb).abs() < 0.05 * na,
                    "{backend:?}, stochastic {stochastic}, p {p:?}: f32 {a:?} vs bf16 {b:?}"
                );
            }
        }
    }
}

/// The AMX lanes and the libtorch lanes, both bf16, agree to bf16 rounding, however the
/// rows split over lanes.
#[test]
#[cfg_attr(not(target_arch = "x86_64"), ignore = "AMX exists only on x86_64")]
fn amx_lanes_agree_with_libtorch_lanes() {
    if !amx_available() {
        report_skipped("amx_lanes_agree_with_libtorch_lanes", "no AMX on this CPU");
        return;
    }
    tch::set_num_threads(1);
    let data = SyntheticWorld::new(64).dataset(&[("a", -0.3), ("b", 0.3)], 300, 5);
    for stochastic in [true, false] {
        let mut cfg = TrainConfig { max_epochs: 5, val_fraction: 0.0, ..TrainConfig::default() };
        cfg.net.stochastic = stochastic;
        let (m, u_all, s_all) = model_and_rows(&data, &cfg, 1, 200);
        for (rows, threads) in [(200, 1), (200, 2), (137, 2), (101, 1)] {
            let (u, s) = (u_all.narrow(0, 0, rows), s_all.narrow(0, 0, rows));
            let p = [0.2f32, -0.1];
            let mut torch = pb_pass(&m, PbPrecision::Bf16, 200, threads, Backend::Portable);
            let mut amx = pb_pass(&m, PbPrecision::Bf16, 200, threads, Backend::Amx);
            let (l1, g1) = torch.loss_and_grad(&m, &u, &s, &p);
            let (l2, g2) = amx.loss_and_grad(&m, &u, &s, &p);
            // Both round to bf16 at the products' inputs; the AMX pass keeps the
            // pre-activations in fp32, so they differ by bf16 rounding, not more.
            assert!((l1 - l2).abs() < 2e-4 * l1.abs().max(1.0), "loss {l1} vs {l2} ({rows} rows)");
            let n = norm(&g1);
            assert!(n > 0.0);
            for (a, b) in g1.iter().zip(&g2) {
                assert!((a - b).abs() < 0.01 * n, "gradient {g1:?} vs {g2:?} ({rows} rows, stochastic {stochastic})");
            }
        }
    }
}

/// A small model and 1000 random normalized candidates (the two threads' parts of 512 and
/// 488 rows leave partial blocks).
fn candidates_setup() -> (Spnpb, Tensor) {
    tch::set_num_threads(1);
    let data = SyntheticWorld::new(8).dataset(&[("a", -0.3), ("b", 0.3)], 100, 3);
    let cfg = TrainConfig { max_epochs: 5, val_fraction: 0.0, ..TrainConfig::default() };
    let m = train(&data, &cfg, |_| {}).unwrap().model;
    let u0 = Tensor::randn([1000, N_U as i64], (Kind::Float, Device::Cpu)).contiguous();
    (m, u0)
}

fn max_rel(got: &[f32], want: &[f32], floor: f32) -> f32 {
    assert_eq!(got.len(), want.len());
    got.iter().zip(want).map(|(x, y)| (x - y).abs() / y.abs().max(floor)).fold(0f32, f32::max)
}

/// The fp32 blocked, bf16 and byte-coded caches screen like the fp32 reference (libtorch's
/// products): the same ‖τ̂‖ and scores to their precision.
#[test]
fn every_cache_is_close_to_the_reference() {
    let (m, u0) = candidates_setup();
    let _g = tch::no_grad_guard();
    let w_q: Vec<f32> = (0..500).map(|j| ((j as f32) * 0.37).sin() * 0.1).collect();
    for p in [[0.1f32, -0.2], [0.6, 0.4]] {
        let pt = Tensor::from_slice(&p);
        let mut reference = TorchCandidates::new();
        reference.build(&m, &u0, &pt);
        let mut want = vec![0f32; 1000];
        reference.scores(&w_q, &mut want);
        let scale = want.iter().fold(0f32, |a, x| a.max(x.abs()));
        // The fp32 blocked kernels (where this CPU has them) to fp32's precision: the
        // rational tanh and the order of the sums are all that differ.
        if super::gemm::available() {
            for threads in [1, 2] {
                super::set_large_pass_threads(Some(threads));
                let mut c = candidate_cache(&m, ScreenPrecision::F32, Backend::Reference);
                assert_eq!(c.name(), "f32_blocked");
                c.build(&m, &u0, &pt);
                let mut got = vec![0f32; 1000];
                c.scores(&w_q, &mut got);
                let err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                assert!(err < 1e-4 * scale, "f32 blocked, {threads} threads: scores differ by {err} (scale {scale})");
                let e = max_rel(c.tau_norm(), reference.tau_norm(), 1e-3);
                assert!(e < 1e-4, "f32 blocked: ‖τ̂‖ relative error {e}");
            }
            super::set_large_pass_threads(None);
        }
        for precision in [ScreenPrecision::Bf16, ScreenPrecision::Int8] {
            let mut c = candidate_cache(&m, precision, Backend::Portable);
            c.build(&m, &u0, &pt);
            let mut got = vec![0f32; 1000];
            c.scores(&w_q, &mut got);
            let err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(err < 0.03 * scale, "{precision:?}: scores differ by {err} (scale {scale})");
            let e = max_rel(c.tau_norm(), reference.tau_norm(), 1e-3);
            assert!(e < 3e-2, "{precision:?}: ‖τ̂‖ relative error {e}");
        }
    }
}

/// The byte-coded cache built on AMX tiles against the libtorch build: the codes differ
/// by a step at most here and there, ‖τ̂‖ as the fp32 reference's.
#[test]
#[cfg_attr(not(target_arch = "x86_64"), ignore = "AMX exists only on x86_64")]
fn int8_cache_on_amx_matches_the_libtorch_build() {
    #[cfg(target_arch = "x86_64")]
    {
        let (m, u0) = candidates_setup();
        let Some(mut amx) = candidates_amx::AmxCandidates::new(&m) else {
            report_skipped("int8_cache_on_amx_matches_the_libtorch_build", "no AMX on this CPU");
            return;
        };
        let _g = tch::no_grad_guard();
        let mut torch = candidates::TorchBf16::new(&m, true);
        let mut reference = TorchCandidates::new();
        for p in [[0.1f32, -0.2], [0.6, 0.4]] {
            let pt = Tensor::from_slice(&p);
            amx.build(&m, &u0, &pt);
            torch.build(&m, &u0, &pt);
            reference.build(&m, &u0, &pt);
            assert_eq!(amx.h8.len(), 1000 * 500);
            assert_eq!(amx.h8.len(), torch.h8.len());
            // Both round bf16 products; the codes (step 1/127) differ by a step at most here
            // and there.
            let diffs: Vec<i32> = amx.h8.iter().zip(&torch.h8).map(|(x, y)| (*x as i32 - *y as i32).abs()).collect();
            let max = *diffs.iter().max().unwrap();
            let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
            assert!(max <= 2 && mean < 0.25, "codes differ by up to {max}, {mean} on average");
            // ‖τ̂‖ against fp32 activations: both builds carry bf16 rounding from the earlier
            // layers (measured: ~1 % at most, where ‖τ̂‖ is small against its terms).
            let (ea, eb) = (
                max_rel(amx.tau_norm(), reference.tau_norm(), 1e-3),
                max_rel(torch.tau_norm(), reference.tau_norm(), 1e-3),
            );
            assert!(ea < 3e-2 && eb < 3e-2, "‖τ̂‖ relative errors: AMX {ea}, libtorch {eb}");
        }
    }
}

/// The int8 screen on AMX tiles and through libtorch's products pick the same view: the
/// screen only chooses which candidates are re-scored exactly.
#[test]
#[cfg_attr(not(target_arch = "x86_64"), ignore = "AMX exists only on x86_64")]
fn int8_screen_on_amx_picks_the_view_the_libtorch_screen_picks() {
    if !amx_available() {
        report_skipped("int8_screen_on_amx_picks_the_view_the_libtorch_screen_picks", "no AMX on this CPU");
        return;
    }
    let (m, _) = candidates_setup();
    // 1000 candidates: the two threads' parts of 512 and 488 rows leave partial blocks.
    let cfg = ControlConfig { n_init: 1000, ..ControlConfig::default() };
    let mut amx = ViewController::with_backend(cfg.clone(), JointLimits::default(), Backend::Amx).unwrap();
    let mut torch = ViewController::with_backend(cfg, JointLimits::default(), Backend::Portable).unwrap();
    let q = [0.3f32, -0.2, 0.5, 0.1, -0.4, 0.2, 0.6, -0.1];
    for p in [[0.1f32, -0.2], [0.6, 0.4]] {
        let (a, b) = (amx.look(&m, &q, &p).unwrap(), torch.look(&m, &q, &p).unwrap());
        assert_eq!(amx.implementation(), Some("amx_int8"));
        assert_eq!(torch.implementation(), Some("torch_bf16_int8"));
        assert_eq!(a.u, b.u, "p {p:?}");
        assert_eq!(a.loss, b.loss);
    }
}
