//! `gaze bench`: what this machine's CPU does with gaze's hot paths, as time and as a share
//! of what the CPU could do.
//!
//! First the machine's limits at each thread count: the fp32 FMA peak (independent chains of
//! vector multiply-adds on registers, `spnpb::fma_peak`) and libtorch's fp32 matrix product
//! at 1024³ (and bf16 where the CPU has it natively). Then, on a synthetic model of the
//! paper's shapes (N_v = 512, hidden {100, 300, 500}), the view-control plan after a p change
//! and at the same p, the PB update cycle (200 samples × 3 steps), a training epoch (6000
//! samples at batch 200) and CLIP ViT-B/32 (random weights) on one image and one
//! instruction. Each figure is the best and the median of several runs, with its
//! multiply-add count (from the shapes, [`Ops`]), its GFLOP/s and that as a share of the
//! FMA peak measured in the same sitting. `--peer` runs `scripts/bench-peer.py` (the same
//! procedures in plain PyTorch) right after, and prints the ratios.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use rand::SeedableRng;
use serde::Serialize;

use crate::arm::JointLimits;
use crate::spnpb::synthetic::SyntheticWorld;
use crate::spnpb::{train, ControlConfig, PbConfig, PbPrecision, PbUpdater, Spnpb, TrainConfig, ViewController};
use crate::vlm::clip::{Clip, ClipConfig, ClipOptions, Precision};

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Thread counts to measure at, comma-separated (default: 1 and every core).
    #[arg(long, value_delimiter = ',')]
    pub threads: Vec<usize>,
    /// Only these parts, comma-separated: peak, plan, pb, train, clip (default: all).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Fewer runs: rough figures in about a minute.
    #[arg(long)]
    pub quick: bool,
    /// Also run the peer (the same procedures in plain PyTorch, `scripts/bench-peer.py`)
    /// with this Python; `scripts/peer-venv.sh` makes one and prints its path.
    #[arg(long)]
    pub peer: Option<PathBuf>,
    /// Write every figure as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

const PARTS: [&str; 5] = ["peak", "plan", "pb", "train", "clip"];

/// One timed figure.
#[derive(Debug, Clone, Serialize)]
pub struct Figure {
    pub name: String,
    pub threads: usize,
    /// Which implementation ran (the candidate cache, the PB pass, CLIP's precision).
    pub implementation: String,
    pub best_ms: f64,
    pub median_ms: f64,
    pub runs: usize,
    /// Multiply-adds of one run (from the shapes).
    pub mult_adds: f64,
    /// 2 × multiply-adds ÷ best time.
    pub gflops: f64,
    /// `gflops` ÷ the fp32 FMA peak at this thread count (measured in this sitting).
    pub share_of_peak: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Limits {
    pub threads: usize,
    pub fma_peak_gflops: f64,
    pub sgemm_1024_gflops: f64,
    pub bf16_gemm_1024_gflops: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub cpu: String,
    pub backend: String,
    pub limits: Vec<Limits>,
    pub figures: Vec<Figure>,
    pub peer: Option<serde_json::Value>,
}

/// Multiply-add counts of gaze's passes, from the network's shapes.
pub struct Ops {
    /// Layer widths: N_u + N_p, hidden…, and the outputs (2 × (N_v + 4) with variance).
    widths: Vec<usize>,
    n_u: usize,
}

impl Ops {
    pub fn new(model: &Spnpb) -> Ops {
        let cfg = model.net_config();
        let n_s = model.n_v() + 4;
        let mut widths = vec![crate::store::N_U + if cfg.parametric_bias { cfg.n_p } else { 0 }];
        widths.extend(&cfg.hidden);
        widths.push(if cfg.stochastic { 2 * n_s } else { n_s });
        Ops { widths, n_u: crate::store::N_U }
    }

    fn hidden(&self) -> f64 {
        self.widths[..self.widths.len() - 1].windows(2).map(|w| (w[0] * w[1]) as f64).sum()
    }

    fn full_forward(&self) -> f64 {
        self.widths.windows(2).map(|w| (w[0] * w[1]) as f64).sum()
    }

    fn last_hidden(&self) -> f64 {
        self.widths[self.widths.len() - 2] as f64
    }

    /// The fast controller's passes at one p: the screen (one dot product per candidate),
    /// the exact re-scoring of `keep` rows, and the line search (n_epoch × (a gradient of
    /// top_k rows, about two forward passes, and top_k × n_rates rows)), each row through the
    /// hidden layers and a folded 5-column output.
    pub fn plan_same_p(&self, c: &ControlConfig) -> f64 {
        let row = self.hidden() + 5.0 * self.last_hidden();
        let rows = c.screen_keep.min(c.n_init) + c.n_epoch * c.top_k * (2 + c.n_rates);
        (c.n_init as f64) * self.last_hidden() + rows as f64 * row
    }

    /// [`Ops::plan_same_p`] plus the candidate cache: N_init rows through the hidden layers
    /// (the first layer's u part only: p enters as a bias) and the 4-column τ̂ head.
    pub fn plan_new_p(&self, c: &ControlConfig) -> f64 {
        let first_p = ((self.widths[0] - self.n_u) * self.widths[1]) as f64;
        let cache = (c.n_init as f64) * (self.hidden() - first_p + 4.0 * self.last_hidden());
        cache + self.plan_same_p(c)
    }

    /// One PB update cycle: `steps` × (the forward pass and the backward pass to p of `rows`).
    pub fn pb_cycle(&self, rows: usize, steps: usize) -> f64 {
        let first = (self.widths[0] * self.widths[1]) as f64;
        (steps * rows) as f64 * (2.0 * self.full_forward() - first)
    }

    /// One training epoch: the training rows forward, backward to the inputs and to the
    /// weights (3 products per layer), and the held-out rows forward.
    pub fn epoch(&self, train_rows: usize, val_rows: usize) -> f64 {
        3.0 * train_rows as f64 * self.full_forward() + val_rows as f64 * self.full_forward()
    }
}

/// Multiply-adds of CLIP's image tower on one image and the text tower on `tokens` tokens.
pub fn clip_ops(c: &ClipConfig, tokens: usize) -> (f64, f64) {
    let v = &c.vision_config;
    let grid = (v.image_size / v.patch_size) as f64;
    let (t, d, f) = (grid * grid + 1.0, v.hidden_size as f64, v.intermediate_size as f64);
    let layer = |t: f64, d: f64, f: f64| t * d * (4.0 * d + 2.0 * f) + 2.0 * t * t * d;
    let patch = grid * grid * (v.num_channels * v.patch_size * v.patch_size) as f64 * d;
    let image = patch + v.num_hidden_layers as f64 * layer(t, d, f) + d * c.projection_dim as f64;
    let x = &c.text_config;
    let (d, f) = (x.hidden_size as f64, x.intermediate_size as f64);
    let text = x.num_hidden_layers as f64 * layer(tokens as f64, d, f) + d * c.projection_dim as f64;
    (image, text)
}

fn time(runs: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    (t[0], t[t.len() / 2])
}

fn sgemm_gflops(kind: tch::Kind, runs: usize) -> f64 {
    let a = tch::Tensor::randn([1024, 1024], (kind, tch::Device::Cpu));
    let b = tch::Tensor::randn([1024, 1024], (kind, tch::Device::Cpu));
    let (best, _) = time(runs, || drop(a.mm(&b)));
    2.0 * 1024f64.powi(3) / (best * 1e-3) / 1e9
}

pub fn bench_cli(args: BenchArgs) -> Result<()> {
    for p in &args.only {
        if !PARTS.contains(&p.as_str()) {
            bail!("--only {p:?}: the parts are {}", PARTS.join(", "));
        }
    }
    let want = |p: &str| args.only.is_empty() || args.only.iter().any(|o| o == p);
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = if args.threads.is_empty() {
        let mut t = vec![1, cores];
        t.dedup();
        t
    } else {
        args.threads.clone()
    };
    if let Some(t) = threads.iter().find(|t| **t == 0 || **t > 256) {
        bail!("--threads {t}: give thread counts within 1–256");
    }
    let runs = if args.quick { 3 } else { 10 };
    let backend = crate::spnpb::Backend::detect();
    let mut report = Report {
        cpu: crate::cpu::description(),
        backend: format!("{} ({})", backend.name(), backend.what()),
        limits: Vec::new(),
        figures: Vec::new(),
        peer: None,
    };
    println!("CPU: {}; SPNPB backend: {}", report.cpu, report.backend);
    for &t in &threads {
        tch::set_num_threads(t as i32);
        let bf16 = crate::cpu::native_bf16().then(|| sgemm_gflops(tch::Kind::BFloat16, runs));
        let l = Limits {
            threads: t,
            fma_peak_gflops: crate::spnpb::fma_peak(t, if args.quick { 0.2 } else { 0.5 }),
            sgemm_1024_gflops: sgemm_gflops(tch::Kind::Float, runs),
            bf16_gemm_1024_gflops: bf16,
        };
        println!(
            "{t} thread(s): fp32 FMA peak {:.1} GFLOP/s; libtorch fp32 product 1024³ {:.1} GFLOP/s ({:.0} % of peak){}",
            l.fma_peak_gflops,
            l.sgemm_1024_gflops,
            100.0 * l.sgemm_1024_gflops / l.fma_peak_gflops,
            l.bf16_gemm_1024_gflops.map_or(String::new(), |g| format!("; bf16 {g:.1} GFLOP/s"))
        );
        report.limits.push(l);
    }
    let peak = |t: usize| report.limits.iter().find(|l| l.threads == t).map_or(f64::NAN, |l| l.fma_peak_gflops);
    let mut figures = Vec::new();
    let mut add = |name: &str, t: usize, implementation: String, (best, median): (f64, f64), n: usize, ops: f64| {
        let gflops = 2.0 * ops / (best * 1e-3) / 1e9;
        let f = Figure {
            name: name.into(),
            threads: t,
            implementation,
            best_ms: best,
            median_ms: median,
            runs: n,
            mult_adds: ops,
            gflops,
            share_of_peak: gflops / peak(t),
        };
        println!(
            "  {:<28} {t}t  best {:>9.2} ms  median {:>9.2} ms  {:>7.3} G mult-adds  {:>6.1} GFLOP/s  {:>5.1} % of peak  [{}]",
            f.name,
            f.best_ms,
            f.median_ms,
            f.mult_adds / 1e9,
            f.gflops,
            100.0 * f.share_of_peak,
            f.implementation
        );
        figures.push(f);
    };

    if want("plan") || want("pb") || want("train") {
        const TRIALS: [(&str, f32); 6] =
            [("E0-B0", -1.0), ("E1-B0", -0.6), ("E2-B0", -0.2), ("E0-B1", 0.2), ("E1-B1", 0.6), ("E2-B1", 1.0)];
        let world = SyntheticWorld::new(512);
        let data = world.dataset(&TRIALS, 1000, 42);
        // The weights' values do not change the work: a short training gives the model.
        tch::set_num_threads(cores as i32);
        let model = train(&data, &TrainConfig { max_epochs: 3, ..TrainConfig::default() }, |_| {})
            .context("training the benchmark's model")?
            .model;
        let ops = Ops::new(&model);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let qs: Vec<Vec<f32>> = (0..5).map(|i| world.sample(-0.6, i as f64, &mut rng).v).collect();
        for &t in &threads {
            tch::set_num_threads(t as i32);
            crate::spnpb::set_large_pass_threads(Some(t));
            if want("plan") {
                let cfg = ControlConfig::default();
                let mut vc = ViewController::new(cfg.clone(), JointLimits::default())?;
                let mut i = 0usize;
                let p0 = model.pb_table().values[1].clone();
                let timed = time(runs, || {
                    // A p never seen before each run: the cache is rebuilt.
                    i += 1;
                    let p: Vec<f32> = p0.iter().map(|x| x + 1e-4 * i as f32).collect();
                    let r = vc.look(&model, &qs[i % qs.len()], &p).expect("plan");
                    assert!(!r.cache_hit);
                });
                let imp = vc.implementation().unwrap_or("plain").to_string();
                add("plan after a p change", t, imp.clone(), timed, runs, ops.plan_new_p(&cfg));
                i += 1;
                let p: Vec<f32> = p0.iter().map(|x| x - 1e-4 * i as f32).collect();
                let r = vc.look(&model, &qs[0], &p)?;
                let phases: Vec<String> =
                    r.phases.iter().map(|ph| format!("{} {:.1} ms", ph.name, ph.elapsed.as_secs_f64() * 1e3)).collect();
                println!("    one such plan's phases: {}", phases.join(", "));
                let timed = time(runs * 3, || {
                    i += 1;
                    let r = vc.look(&model, &qs[i % qs.len()], &p0).expect("plan");
                    std::hint::black_box(r);
                });
                add("plan at the same p", t, imp, timed, runs * 3, ops.plan_same_p(&cfg));
            }
            if want("pb") {
                let cfg = PbConfig { threads: t, ..PbConfig::default() };
                let mut up = PbUpdater::new(&model, cfg.clone())?;
                for i in 0..200 {
                    up.push(&model, &world.sample(0.6, i as f64, &mut rng))?;
                }
                let timed = time(runs * 3, || drop(up.update(&model).expect("update")));
                add(
                    "PB update cycle 200 × 3",
                    t,
                    up.implementation().to_string(),
                    timed,
                    runs * 3,
                    ops.pb_cycle(200, cfg.epochs),
                );
            }
            if want("train") {
                let cfg = TrainConfig { max_epochs: 1, ..TrainConfig::default() };
                let n_val = data
                    .trials
                    .iter()
                    .map(|t| (t.samples.len() as f64 * cfg.val_fraction).floor() as usize)
                    .sum::<usize>();
                let n_train = data.len() - n_val;
                let precision = match cfg.precision {
                    PbPrecision::Bf16 if backend.bf16() => "bf16",
                    _ => "fp32",
                };
                let timed = time(runs.min(5), || drop(train(&data, &cfg, |_| {}).expect("epoch")));
                add("training epoch 6000 @ 200", t, precision.into(), timed, runs.min(5), ops.epoch(n_train, n_val));
            }
        }
        crate::spnpb::set_large_pass_threads(None);
    }
    if want("clip") {
        let config = ClipConfig::vit_b32();
        let image = image::RgbImage::from_fn(640, 480, |x, y| {
            image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x + y) % 239) as u8])
        });
        let text = "find the red mug on the desk";
        let mut precisions = vec![Precision::F32];
        if crate::cpu::native_bf16() {
            precisions.push(Precision::Bf16);
        }
        for precision in precisions {
            let clip = Clip::random(config.clone(), 7, ClipOptions { precision, ..Default::default() })?;
            let tokens = clip.tokenizer().encode(text)?.len();
            let (img_ops, txt_ops) = clip_ops(&config, tokens);
            let name = format!("{precision:?}").to_lowercase();
            let pixels = clip.preprocess().batch(&[&image])?;
            for &t in &threads {
                tch::set_num_threads(t as i32);
                // The tower alone, as the peer times it; the 640×480 → 224² preprocessing
                // beside it.
                let timed = time(runs, || drop(clip.encode_pixels(&pixels).expect("image")));
                add("CLIP image (ViT-B/32)", t, name.clone(), timed, runs, img_ops);
                let timed = time(runs, || drop(clip.preprocess().batch(&[&image]).expect("pixels")));
                add("CLIP preprocess 640×480", t, "image crate".into(), timed, runs, 0.0);
                let timed = time(runs * 2, || drop(clip.encode_texts(&[text]).expect("text")));
                add(&format!("CLIP text ({tokens} tokens)"), t, name.clone(), timed, runs * 2, txt_ops);
            }
        }
    }
    report.figures = figures;
    if let Some(py) = &args.peer {
        report.peer = Some(run_peer(py, &threads, &args, &report)?);
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_vec_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("figures written to {}", path.display());
    }
    Ok(())
}

/// Runs `scripts/bench-peer.py` with `python` at the same thread counts and prints gaze's
/// ratio against it for the figures both have.
fn run_peer(
    python: &std::path::Path,
    threads: &[usize],
    args: &BenchArgs,
    report: &Report,
) -> Result<serde_json::Value> {
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/bench-peer.py");
    let only: Vec<&str> = ["plan", "pb", "train", "clip"]
        .into_iter()
        .filter(|p| args.only.is_empty() || args.only.iter().any(|o| o == p))
        .map(|p| if p == "train" { "epoch" } else { p })
        .collect();
    if only.is_empty() {
        return Ok(serde_json::Value::Null);
    }
    let list = |v: &[usize]| v.iter().map(|t| t.to_string()).collect::<Vec<_>>().join(",");
    println!("peer: {} {} (plain PyTorch, same shapes)…", python.display(), script.display());
    let out = std::process::Command::new(python)
        .arg(&script)
        .args(["--only", &only.join(","), "--threads", &list(threads)])
        .args(if args.quick { vec!["--runs", "3"] } else { vec![] })
        .env("OMP_WAIT_POLICY", "PASSIVE")
        .stderr(std::process::Stdio::inherit())
        .output()
        .with_context(|| format!("running the peer with {}", python.display()))?;
    if !out.status.success() {
        bail!("the peer failed ({}); scripts/peer-venv.sh sets up its Python", out.status);
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("the peer's JSON")?;
    let pairs = [
        ("plan_new_p_ms", "plan after a p change"),
        ("pb_update_ms", "PB update cycle 200 × 3"),
        ("epoch_s", "training epoch 6000 @ 200"),
        ("clip_image_ms", "CLIP image (ViT-B/32)"),
    ];
    for r in v["results"].as_array().into_iter().flatten() {
        let t = r["threads"].as_u64().unwrap_or(0) as usize;
        for (key, name) in pairs {
            let Some(peer) = r[key].as_f64() else { continue };
            let peer_ms = if key == "epoch_s" { peer * 1e3 } else { peer };
            for f in report.figures.iter().filter(|f| f.threads == t && f.name == name) {
                println!(
                    "  {name:<28} {t}t  gaze {:>9.2} ms [{}]  peer {:>9.2} ms  → {:.2}× the peer",
                    f.best_ms,
                    f.implementation,
                    peer_ms,
                    peer_ms / f.best_ms
                );
            }
        }
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The multiply-add counts, against a hand count of the paper's shapes: the plan's cache
    /// is 30000 × (4·100 + 100·300 + 300·500 + 500·4), its screen 30000 × 500; CLIP's image
    /// tower is 12 layers of 50 tokens at width 768 (MLP 3072) plus the patch embedding.
    #[test]
    fn operation_counts_follow_the_shapes() {
        let world = SyntheticWorld::new(512);
        let data = world.dataset(&[("a", -0.5), ("b", 0.5)], 20, 1);
        let model = train(&data, &TrainConfig { max_epochs: 1, ..TrainConfig::default() }, |_| {}).unwrap().model;
        let ops = Ops::new(&model);
        let c = ControlConfig::default();
        let cache = 30000.0 * (4.0 * 100.0 + 100.0 * 300.0 + 300.0 * 500.0 + 500.0 * 4.0);
        assert_eq!(ops.plan_new_p(&c) - ops.plan_same_p(&c), cache);
        let row = 6.0 * 100.0 + 100.0 * 300.0 + 300.0 * 500.0 + 5.0 * 500.0;
        let rows = (c.screen_keep + c.n_epoch * c.top_k * (2 + c.n_rates)) as f64;
        assert_eq!(ops.plan_same_p(&c), 30000.0 * 500.0 + rows * row);
        let full = 6.0 * 100.0 + 100.0 * 300.0 + 300.0 * 500.0 + 500.0 * 1032.0;
        assert_eq!(ops.pb_cycle(200, 3), 600.0 * (2.0 * full - 600.0));
        let (image, text) = clip_ops(&ClipConfig::vit_b32(), 9);
        let layer = |t: f64, d: f64, f: f64| t * d * (4.0 * d + 2.0 * f) + 2.0 * t * t * d;
        let want = 49.0 * 3072.0 * 768.0 + 12.0 * layer(50.0, 768.0, 3072.0) + 768.0 * 512.0;
        assert_eq!(image, want);
        assert!((image / 1e9 - 4.41).abs() < 0.01, "{image}");
        assert_eq!(text, 12.0 * layer(9.0, 512.0, 2048.0) + 512.0 * 512.0);
    }

    /// The FMA peak comes out as a rate a CPU can have (not 0, NaN or infinite from a
    /// calibration gone wrong; below any CPU's vector peak).
    #[test]
    fn the_fma_peak_is_a_finite_rate() {
        // Only that it is a rate: under an emulator (qemu in CI) it is far
        // below one GFLOP/s, and a speed bound in a test is a timed assertion.
        let one = crate::spnpb::fma_peak(1, 0.05);
        assert!(one.is_finite() && one > 0.0, "{one} GFLOP/s");
    }
}
