//! Diagnostic for the PB update's precision (not part of the daemon): the two-condition
//! synthetic model of `tests/model/spnpb_core.rs`, trained on each backend, and the paper's
//! online update from p = 0 on each backend, for a range of training seeds. Prints how far
//! p ends from the right p_k (as a fraction of the two p_k's distance), and the fp32 loss
//! of the buffer at the end, at the right p_k and at the wrong one, so a miss can be told
//! apart: a landscape whose minimum is elsewhere (the model) or a path that does not reach
//! it (the update). Forcing the bf16 backends on a CPU without native bf16 runs them on
//! libtorch's emulated bf16 (slow, but the same arithmetic).
//!
//! `cargo run --release --example pb_recovery -- [seeds, default 0..4] [trace]`; with
//! `grad` instead of `trace`, the loss and gradient each update backend computes at points
//! around the two p_k (fp32 against bf16: loss difference, the gradients' cosine and
//! lengths), for the model trained on each backend.
use gaze::spnpb::synthetic::SyntheticWorld;
use gaze::spnpb::{train_on, Backend, PbConfig, PbUpdater, TrainConfig};
use rand::SeedableRng;

const TWO: [(&str, f32); 2] = [("c-neg", -0.3), ("c-pos", 0.3)];

fn main() {
    tch::set_num_threads(1);
    let seeds: Vec<u64> = std::env::args().nth(1).map_or(vec![0, 1, 2, 3], |s| match s.split_once("..") {
        Some((a, b)) => (a.parse().unwrap()..b.parse().unwrap()).collect(),
        None => vec![s.parse().unwrap()],
    });
    let trace = std::env::args().nth(2).is_some_and(|a| a == "trace");
    let w = SyntheticWorld::new(8);
    if std::env::args().nth(2).is_some_and(|a| a == "grad") {
        return gradients(&w, &seeds);
    }
    if let Some(n) = std::env::args().nth(2).and_then(|a| a.strip_prefix("buffers=").map(|n| n.parse().unwrap())) {
        return buffers(&w, &seeds, n);
    }
    let backends = [Backend::Reference, Backend::Portable];
    println!("seed train  update    trial  d/dist  loss(end)  loss(right)  loss(wrong)");
    for &seed in &seeds {
        for &tb in &backends {
            let data = w.dataset(&TWO, 400, 1);
            let cfg =
                TrainConfig { max_epochs: 150, batch_size: 100, patience: 40, seed, ..TrainConfig::default() }.paper();
            let t = train_on(&data, &cfg, tb, |_| {}).unwrap();
            let m = t.model;
            let table = m.pb_table().clone();
            let dist = table.values[0].iter().zip(&table.values[1]).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
            for &ub in &backends {
                for (k, (name, c)) in TWO.into_iter().enumerate() {
                    let mut up = PbUpdater::with_backend(&m, PbConfig::default().paper(), ub).unwrap();
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(100 + k as u64);
                    for i in 0..150 {
                        up.push(&m, &w.sample(c, i as f64 * 0.1, &mut rng)).unwrap();
                        if let Some(r) = up.update(&m).unwrap() {
                            if trace {
                                println!("    {:?} loss {:.4} → {:.4}", r.p, r.loss_first, r.loss_last);
                            }
                        }
                    }
                    let p = up.p();
                    let right = &table.values[k];
                    let wrong = &table.values[1 - k];
                    let d = p.iter().zip(right).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
                    println!(
                        "{seed:>4} {:<9} {:<9} {name}  {:>5.2}  {:>9.4}  {:>11.4}  {:>11.4}   (best epoch {}, p_k distance {dist:.2})",
                        tb.name(),
                        ub.name(),
                        d / dist,
                        up.loss_at(&m, &p).unwrap(),
                        up.loss_at(&m, right).unwrap(),
                        up.loss_at(&m, wrong).unwrap(),
                        t.best_epoch,
                    );
                }
            }
        }
    }
}

/// Loss and gradient at `p` as the update on `backend` computes them: one step of plain
/// gradient descent (no momentum, clip or bound) from `p`, read back from the step.
fn loss_and_grad(m: &gaze::spnpb::Spnpb, buf: &[gaze::store::Sample], backend: Backend, p: &[f32]) -> (f64, Vec<f32>) {
    let lr = 1e-2;
    let cfg = PbConfig {
        epochs: 1,
        learning_rate: lr,
        momentum: 0.0,
        max_grad_norm: f64::INFINITY,
        bound_margin: f64::INFINITY,
        n_thre: buf.len() - 1,
        n_max: buf.len(),
        ..PbConfig::default().paper()
    };
    let mut up = PbUpdater::with_backend(m, cfg, backend).unwrap();
    for s in buf {
        up.push(m, s).unwrap();
    }
    up.set_p(m, p).unwrap();
    let r = up.update(m).unwrap().unwrap();
    let g = p.iter().zip(&r.p).map(|(a, b)| ((a - b) as f64 / lr) as f32).collect();
    (r.loss_first, g)
}

fn gradients(w: &SyntheticWorld, seeds: &[u64]) {
    for &seed in seeds {
        for tb in [Backend::Reference, Backend::Portable] {
            let data = w.dataset(&TWO, 400, 1);
            let cfg =
                TrainConfig { max_epochs: 150, batch_size: 100, patience: 40, seed, ..TrainConfig::default() }.paper();
            let m = train_on(&data, &cfg, tb, |_| {}).unwrap().model;
            let t = m.pb_table().clone();
            println!("seed {seed}, trained on {}: p_k {:?}", tb.name(), t.values);
            for (k, (name, c)) in TWO.into_iter().enumerate() {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(100 + k as u64);
                let buf: Vec<_> = (0..150).map(|i| w.sample(c, i as f64 * 0.1, &mut rng)).collect();
                let (a, b) = (&t.values[k], &t.values[1 - k]);
                let (mut worst_cos, mut worst_len, mut worst_loss) = (1.0f64, 0.0f64, 0.0f64);
                for i in -2..=8 {
                    for j in -3..=3 {
                        // Along the line from the right p_k to the other and beside it.
                        let f = i as f32 / 6.0;
                        let side = j as f32 * 0.15;
                        let d = [b[0] - a[0], b[1] - a[1]];
                        let p = [a[0] + f * d[0] - side * d[1], a[1] + f * d[1] + side * d[0]];
                        let (l32, g32) = loss_and_grad(&m, &buf, Backend::Reference, &p);
                        let (l16, g16) = loss_and_grad(&m, &buf, Backend::Portable, &p);
                        let dot: f64 = g32.iter().zip(&g16).map(|(x, y)| (x * y) as f64).sum();
                        let n32 = g32.iter().map(|x| (x * x) as f64).sum::<f64>().sqrt();
                        let n16 = g16.iter().map(|x| (x * x) as f64).sum::<f64>().sqrt();
                        let cos = dot / (n32 * n16).max(1e-30);
                        worst_cos = worst_cos.min(cos);
                        worst_len = worst_len.max((n16 / n32 - 1.0).abs());
                        worst_loss = worst_loss.max((l16 - l32).abs());
                        if j == 0 {
                            println!(
                                "  {name} f={f:+.2}: loss f32 {l32:9.4} bf16 {l16:9.4}  |g| {n32:8.4} {n16:8.4}  cos {cos:.4}"
                            );
                        }
                    }
                }
                println!("  {name}: worst over the grid: cos {worst_cos:.4}, |g| ratio off by {worst_len:.3}, loss off by {worst_loss:.4}");
            }
        }
    }
}

/// The same models and updates with `n` other draws of the buffer's random motion: how
/// often each update backend ends nearest the right p_k and within a quarter of the p_k
/// distance of it, and where the misses end.
fn buffers(w: &SyntheticWorld, seeds: &[u64], n: u64) {
    for &seed in seeds {
        for tb in [Backend::Reference, Backend::Portable] {
            let data = w.dataset(&TWO, 400, 1);
            let cfg =
                TrainConfig { max_epochs: 150, batch_size: 100, patience: 40, seed, ..TrainConfig::default() }.paper();
            let cache = std::env::temp_dir().join(format!("pb_recovery-centred-{seed}-{}.safetensors", tb.name()));
            let m = match gaze::spnpb::Spnpb::load(&cache) {
                Ok(m) => m,
                Err(_) => {
                    let m = train_on(&data, &cfg, tb, |_| {}).unwrap().model;
                    m.save(&cache).unwrap();
                    m
                }
            };
            let t = m.pb_table().clone();
            let dist = t.values[0].iter().zip(&t.values[1]).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
            let env = |k: &str| std::env::var(k).ok().map(|v| v.parse::<f64>().unwrap());
            let mut pb = PbConfig::default().paper();
            pb.learning_rate = env("PB_LR").unwrap_or(pb.learning_rate);
            pb.momentum = env("PB_MOM").unwrap_or(pb.momentum);
            pb.bound_margin = env("PB_BOUND").unwrap_or(pb.bound_margin);
            pb.max_grad_norm = env("PB_CLIP").unwrap_or(pb.max_grad_norm);
            let updates = env("PB_UPDATES").unwrap_or(50.0) as usize;
            let only = std::env::var("ONLY").ok();
            for ub in [Backend::Reference, Backend::Portable] {
                if only.as_deref().is_some_and(|o| o != ub.name() && o != format!("{}/{}", tb.name(), ub.name())) {
                    continue;
                }
                let mut misses = Vec::new();
                for draw in 0..n {
                    for (k, (_, c)) in TWO.into_iter().enumerate() {
                        let mut up = PbUpdater::with_backend(&m, pb.clone(), ub).unwrap();
                        if std::env::var_os("FROM_CENTROID").is_some() {
                            let c: Vec<f32> = (0..2).map(|d| (t.values[0][d] + t.values[1][d]) / 2.0).collect();
                            up.set_p(&m, &c).unwrap();
                        }
                        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1000 + 2 * draw + k as u64);
                        for i in 0..100 + updates {
                            up.push(&m, &w.sample(c, i as f64 * 0.1, &mut rng)).unwrap();
                            up.update(&m).unwrap();
                        }
                        let p = up.p();
                        let d = p.iter().zip(&t.values[k]).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
                        if d >= 0.25 * dist {
                            misses.push(format!("draw {draw} {}: p {p:?} d/dist {:.2}", TWO[k].0, d / dist));
                        }
                    }
                }
                println!(
                    "seed {seed} trained {:<9} updated {:<9}: {} of {} missed (p_k {:?})",
                    tb.name(),
                    ub.name(),
                    misses.len(),
                    2 * n,
                    t.values
                );
                for m in misses {
                    println!("    {m}");
                }
            }
        }
    }
}
