//! SPNPB benchmarks: a training epoch (and one timed training run to convergence), the
//! online PB update cycle (hand-written vs plain autograd), and view control (plain vs
//! fast; first instruction after a p change vs a repeated p), with the losses of plain and
//! fast on the same seed printed side by side.
//!
//! Shapes are the paper's: N_v = 512, N_p = 2, {6, 100, 300, 500, 1032}, 6000 samples.
//! Run with `cargo bench --bench spnpb`. PB update and control run at 1 and 2 torch threads
//! (`/1t`, `/2t`), training epochs too, in fp32 and bf16; the run to convergence at 1. Unless
//! `OMP_WAIT_POLICY` is set, the bench re-runs itself with `OMP_WAIT_POLICY=PASSIVE`,
//! because spinning OpenMP threads on a shared 2-core machine distort every figure.
//! `GAZE_BENCH_CONVERGE=0` skips the (1–2 minute) training runs to convergence, which run
//! only without a filter unless `GAZE_BENCH_CONVERGE=1`.

use std::time::{Duration, Instant};

use criterion::{black_box, Criterion};
use gaze::arm::JointLimits;
use gaze::spnpb::synthetic::SyntheticWorld;
use gaze::spnpb::{
    train, Backend, ControlConfig, ControlMethod, PbConfig, PbPrecision, PbUpdater, ScreenPrecision, Spnpb,
    TrainConfig, TrainedModel, ViewController,
};
use gaze::store::Dataset;
use rand::SeedableRng;
use tch::{Kind, Tensor};

const N_V: usize = 512;
const TRIALS: [(&str, f32); 6] =
    [("E0-B0", -1.0), ("E1-B0", -0.6), ("E2-B0", -0.2), ("E0-B1", 0.2), ("E1-B1", 0.6), ("E2-B1", 1.0)];

fn dataset() -> Dataset {
    SyntheticWorld::new(N_V).dataset(&TRIALS, 1000, 42)
}

fn train_model(data: &Dataset, epochs: usize) -> TrainedModel {
    let cfg = TrainConfig { max_epochs: epochs, ..TrainConfig::default() };
    train(data, &cfg, |_| {}).expect("training")
}

fn bench_train(c: &mut Criterion, data: &Dataset) {
    let mut g = c.benchmark_group("train");
    g.sample_size(10).measurement_time(Duration::from_secs(10));
    // One epoch over 6000 samples at batch 200 (0.9·6000 train + 600 held-out evaluated).
    for precision in [PbPrecision::F32, PbPrecision::Bf16] {
        let cfg = TrainConfig { max_epochs: 1, precision, ..TrainConfig::default() };
        for threads in [1, 2] {
            tch::set_num_threads(threads);
            g.bench_function(format!("epoch_6000_batch200/{precision:?}/{threads}t").to_lowercase(), |b| {
                b.iter(|| black_box(train(data, &cfg, |_| {}).unwrap()))
            });
        }
    }
    tch::set_num_threads(2);
    g.finish();
}

fn converge(data: &Dataset) {
    if std::env::var("GAZE_BENCH_CONVERGE").is_ok_and(|v| v == "0") {
        return;
    }
    // One thread: on the 2-core reference machine it trains faster than two.
    tch::set_num_threads(1);
    for precision in [PbPrecision::F32, PbPrecision::Bf16] {
        let t = Instant::now();
        let m = train(data, &TrainConfig { precision, ..TrainConfig::default() }, |_| {}).expect("training");
        let last = m.history.last().unwrap();
        println!(
            "train_to_convergence/{precision:?}/1t: {} samples, {:.1} s, {} epochs (kept {}{}), train loss {:.4}, \
             held-out {:.4}",
            data.len(),
            t.elapsed().as_secs_f64(),
            m.history.len(),
            m.best_epoch,
            if m.stopped_early { ", early stop" } else { ", hit max_epochs" },
            last.train_loss,
            last.best_val_loss.unwrap_or(f64::NAN)
        );
        for (n, p) in m.model.pb_table().names.iter().zip(&m.model.pb_table().values) {
            println!("  p[{n}] = {p:?}");
        }
    }
    tch::set_num_threads(2);
}

/// The same update cycle as `PbUpdater::update`, written plainly with autograd (the
/// baseline: W needs no gradient, p does).
struct PlainPb {
    u: Tensor,
    s: Tensor,
    p: Tensor,
    vel: Tensor,
}

impl PlainPb {
    fn cycle(&mut self, m: &Spnpb, lr: f64, mom: f64) {
        for _ in 0..3 {
            let pv = self.p.detach().set_requires_grad(true);
            let n = self.u.size()[0];
            let x = Tensor::cat(&[self.u.shallow_clone(), pv.view([1, -1]).expand([n, -1], false)], 1);
            let loss = m.training_loss(&m.forward_normalized(&x), &self.s);
            let g = Tensor::run_backward(&[&loss], &[&pv], false, false).pop().unwrap();
            tch::no_grad(|| {
                self.vel = &self.vel * mom + g;
                self.p = &self.p - &self.vel * lr;
            });
        }
    }
}

fn bench_pb(c: &mut Criterion, m: &Spnpb) {
    let world = SyntheticWorld::new(N_V);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let samples: Vec<_> = (0..200).map(|i| world.sample(0.6, i as f64, &mut rng)).collect();
    let cfg = PbConfig::default();
    // The fused update's threads are its own (row lanes, single-threaded products each).
    let mut fused: Vec<PbUpdater> =
        [1, 2].iter().map(|&threads| PbUpdater::new(m, PbConfig { threads, ..cfg.clone() }).unwrap()).collect();
    let mut up32 = PbUpdater::new(m, PbConfig { precision: PbPrecision::F32, ..cfg.clone() }).unwrap();
    // Today's fp32 baseline beside it: the hand-written pass on libtorch's products.
    let mut torch32 =
        PbUpdater::with_backend(m, PbConfig { precision: PbPrecision::F32, ..cfg.clone() }, Backend::Portable).unwrap();
    println!(
        "PB update passes: bf16 {}, f32 {}, libtorch f32 {}",
        fused[0].implementation(),
        up32.implementation(),
        torch32.implementation()
    );
    for s in &samples {
        fused.iter_mut().for_each(|up| up.push(m, s).unwrap());
        up32.push(m, s).unwrap();
        torch32.push(m, s).unwrap();
    }
    let u: Vec<f32> = samples.iter().flat_map(|s| s.u).collect();
    let sv: Vec<f32> = samples.iter().flat_map(|s| s.v.iter().chain(&s.tau).copied()).collect();
    let mut plain = PlainPb {
        u: m.normalize_u(&Tensor::from_slice(&u).view([200, 4])),
        s: m.normalize_s(&Tensor::from_slice(&sv).view([200, -1])),
        p: Tensor::zeros([2], (Kind::Float, tch::Device::Cpu)),
        vel: Tensor::zeros([2], (Kind::Float, tch::Device::Cpu)),
    };
    let mut g = c.benchmark_group("pb_update_cycle_200x3");
    for threads in [1, 2] {
        tch::set_num_threads(1);
        let up = &mut fused[threads - 1];
        g.bench_function(format!("fused_bf16/{threads}t"), |b| b.iter(|| black_box(up.update(m).unwrap())));
        tch::set_num_threads(threads as i32);
        g.bench_function(format!("hand_written_f32/{threads}t"), |b| b.iter(|| black_box(up32.update(m).unwrap())));
        g.bench_function(format!("hand_written_f32_libtorch/{threads}t"), |b| {
            b.iter(|| black_box(torch32.update(m).unwrap()))
        });
        g.bench_function(format!("plain_autograd_f32/{threads}t"), |b| {
            b.iter(|| plain.cycle(m, cfg.learning_rate, cfg.momentum))
        });
    }
    tch::set_num_threads(2);
    g.finish();
}

/// Instruction embeddings: the views at five poses, as an instruction "look where this is".
fn instructions(world: &SyntheticWorld) -> Vec<Vec<f32>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    [
        [100.0f32, 20.0, -5.0, -10.0],
        [-120.0, -30.0, -20.0, -2.0],
        [0.0, 0.0, -11.0, -11.0],
        [60.0, 40.0, -1.0, -20.0],
        [-40.0, 10.0, -15.0, -5.0],
    ]
    .into_iter()
    .map(|u| world.sample_at(u, -0.6, 0.0, &mut rng).v)
    .collect()
}

fn compare_losses(m: &Spnpb, qs: &[Vec<f32>], p: &[f32]) {
    let limits = JointLimits::default();
    let mk = |method, top_k| {
        ViewController::new(ControlConfig { method, top_k, ..ControlConfig::default() }, limits.clone()).unwrap()
    };
    let (mut plain, mut fast, mut fast4) =
        (mk(ControlMethod::Plain, 1), mk(ControlMethod::Fast, 1), mk(ControlMethod::Fast, 4));
    println!("control losses, same seed (plain reading (a) | fast reading (a) | fast top-4):");
    for (i, q) in qs.iter().enumerate() {
        let (a, b, c) = (plain.look(m, q, p).unwrap(), fast.look(m, q, p).unwrap(), fast4.look(m, q, p).unwrap());
        println!(
            "  q{i}: {:+.7} | {:+.7} (Δ {:+.1e}) | {:+.7} (Δ {:+.1e})   u plain {:?} fast {:?}  σ_score {:.4}",
            a.loss,
            b.loss,
            b.loss - a.loss,
            c.loss,
            c.loss - a.loss,
            a.u.map(|x| (x * 100.0).round() / 100.0),
            b.u.map(|x| (x * 100.0).round() / 100.0),
            b.score_std.unwrap_or(f64::NAN)
        );
    }
    println!("fast controller's candidate cache: {}", fast.implementation().unwrap_or("none"));
}

fn bench_control(c: &mut Criterion, m: &Spnpb) {
    let world = SyntheticWorld::new(N_V);
    let qs = instructions(&world);
    let p0 = m.pb_table().get("E1-B0").unwrap().to_vec();
    let p1 = m.pb_table().get("E2-B1").unwrap().to_vec();
    compare_losses(m, &qs, &p0);
    let limits = JointLimits::default();
    let mk =
        |method| ViewController::new(ControlConfig { method, ..ControlConfig::default() }, limits.clone()).unwrap();
    let mut g = c.benchmark_group("control_30000x100x2");
    g.sample_size(20).measurement_time(Duration::from_secs(8));
    let mut i = 0usize;
    for threads in [1, 2] {
        tch::set_num_threads(threads);
        // The fp32 candidate cache's threads (all cores unless limited).
        gaze::spnpb::set_large_pass_threads(Some(threads as usize));
        let mut plain = mk(ControlMethod::Plain);
        g.bench_function(format!("plain/{threads}t"), |b| {
            b.iter(|| {
                i += 1;
                black_box(plain.look(m, &qs[i % qs.len()], &p0).unwrap())
            })
        });
        let mut fast = mk(ControlMethod::Fast);
        let mut flip = false;
        g.bench_function(format!("fast_first_after_p_change/{threads}t"), |b| {
            b.iter(|| {
                flip = !flip;
                i += 1;
                let r = fast.look(m, &qs[i % qs.len()], if flip { &p0 } else { &p1 }).unwrap();
                assert!(!r.cache_hit);
                black_box(r)
            })
        });
        // Today's fp32 baseline: the candidate cache on libtorch's products.
        let mut torch = ViewController::with_backend(
            ControlConfig { screen: ScreenPrecision::F32, ..ControlConfig::default() },
            limits.clone(),
            Backend::Portable,
        )
        .unwrap();
        g.bench_function(format!("fast_first_after_p_change_libtorch_f32/{threads}t"), |b| {
            b.iter(|| {
                flip = !flip;
                i += 1;
                let r = torch.look(m, &qs[i % qs.len()], if flip { &p0 } else { &p1 }).unwrap();
                assert!(!r.cache_hit);
                black_box(r)
            })
        });
        let _ = fast.look(m, &qs[0], &p0).unwrap();
        g.bench_function(format!("fast_same_p/{threads}t"), |b| {
            b.iter(|| {
                i += 1;
                let r = fast.look(m, &qs[i % qs.len()], &p0).unwrap();
                assert!(r.cache_hit);
                black_box(r)
            })
        });
    }
    tch::set_num_threads(2);
    gaze::spnpb::set_large_pass_threads(None);
    g.finish();
}

fn main() {
    if std::env::var_os("OMP_WAIT_POLICY").is_none() {
        let status = std::process::Command::new(std::env::current_exe().expect("own path"))
            .args(std::env::args_os().skip(1))
            .env("OMP_WAIT_POLICY", "PASSIVE")
            .status()
            .expect("re-run the bench");
        std::process::exit(status.code().unwrap_or(1));
    }
    tch::set_num_threads(2);
    let data = dataset();
    let mut c = Criterion::default().configure_from_args();
    let filter_all = std::env::args().skip(1).all(|a| a.starts_with('-') || a == "spnpb");
    if filter_all || std::env::var("GAZE_BENCH_CONVERGE").is_ok_and(|v| v == "1") {
        converge(&data);
    }
    let t = Instant::now();
    let m = train_model(&data, 60).model;
    println!("bench model: 60 epochs in {:.1} s", t.elapsed().as_secs_f64());
    bench_train(&mut c, &data);
    bench_pb(&mut c, &m);
    bench_control(&mut c, &m);
    c.final_summary();
}
