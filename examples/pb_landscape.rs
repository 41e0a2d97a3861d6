//! Diagnostic for the PB experiments (not part of the daemon): for a `gaze eval` output
//! folder, the NLL of a 200-sample buffer at every trained p_k, both for each training
//! trial's own last samples and for fresh random motion in the same state; with `SWEEP=1`
//! also where online updates from p = 0 end for a grid of learning rates and momenta.
//! `cargo run --release --example pb_landscape -- reports/basic [pb-st]`. See
//! `docs/results.md` ("Why the first runs failed").
use gaze::spnpb::{PbConfig, PbUpdater, Spnpb};
use gaze::store::{Dataset, Sample};

fn main() {
    let dir = std::env::args().nth(1).expect("usage: pb_landscape <gaze eval output folder> [model]");
    let model = std::env::args().nth(2).unwrap_or("pb-st".into());
    let m = Spnpb::load(format!("{dir}/models/{model}.safetensors")).unwrap();
    let data = Dataset::read_safetensors(format!("{dir}/dataset.safetensors")).unwrap();
    for t in &data.trials {
        let buf: Vec<&Sample> = t.samples.iter().rev().take(200).collect();
        println!("{} buffer → {}", t.name, nll_row(&m, &buf));
    }
    if std::env::var("SWEEP").is_ok() {
        sweep(&m, &data);
    }
    // Fresh data in each state, as the eval's online step collects it.
    let cfg = gaze::config::Config::load(Some(std::path::Path::new("config/default.toml"))).unwrap();
    for (k, t) in data.trials.iter().enumerate() {
        let label = |key: &str| t.labels.iter().find_map(|l| l.strip_prefix(&format!("{key}="))).map(str::to_string);
        let mut sim = cfg.sim.clone();
        sim.scene = label("scene").unwrap_or(sim.scene);
        sim.env = label("env").expect("trial has an env label");
        sim.body = label("body").expect("trial has a body label");
        sim.seed = 777 + k as u64;
        let clock = std::sync::Arc::new(gaze::sim::clock::ManualClock::new());
        let world = gaze::sim::SimWorld::new(&sim, clock.clone()).unwrap();
        let mut ocfg = cfg.vlm.oracle.clone();
        ocfg.noise_seed += 777 + k as u64;
        let mut vlm = gaze::vlm::oracle::OracleVlm::new(&world.scene, ocfg).unwrap();
        let w = world.shared();
        let c = gaze::collect::CollectConfig { seconds: 60.0, seed: 777 + k as u64, speed: 60, ..Default::default() };
        let fresh = gaze::collect::collect_random_motion(&w, &clock, &mut vlm, &cfg.arm.limits, &c).unwrap();
        let buf: Vec<&Sample> = fresh.iter().rev().take(200).collect();
        println!("fresh {} buffer → {}", t.name, nll_row(&m, &buf));
    }
}

/// The NLL of `buf` at every trained p_k (an update with a vanishing step reports it).
fn nll_row(m: &Spnpb, buf: &[&Sample]) -> String {
    let tab = m.pb_table();
    let mut row = vec![];
    for (name, pk) in tab.names.iter().zip(&tab.values) {
        let mut up = PbUpdater::new(m, PbConfig { learning_rate: 1e-9, ..PbConfig::default() }).unwrap();
        up.set_p(m, pk).unwrap();
        for s in buf {
            up.push(m, s).unwrap();
        }
        let r = up.update(m).unwrap().unwrap();
        row.push(format!("{name}:{:.4}", r.loss_first));
    }
    row.join("  ")
}

/// Where online updates from p = 0 end on each trial's sample stream, for a grid of
/// learning rates and momenta: how many trials end nearest their own trained p_k, and the
/// path length of p over the last 250 updates (how much it still jitters).
pub fn sweep(m: &Spnpb, data: &Dataset) {
    let tab = m.pb_table().clone();
    for lr in [0.05, 0.1, 0.2, 0.5] {
        for mom in [0.5, 0.9] {
            let mut right = 0;
            let mut ends = vec![];
            let mut path = 0.0f32;
            for t in &data.trials {
                let cfg = PbConfig { learning_rate: lr, momentum: mom, ..PbConfig::default() };
                let mut up = PbUpdater::new(m, cfg).unwrap();
                let mut last: Option<Vec<f32>> = None;
                for (i, s) in t.samples.iter().take(600).enumerate() {
                    up.push(m, s).unwrap();
                    let _ = up.update(m);
                    let p = up.p();
                    if let (Some(l), true) = (&last, i >= 350) {
                        path += l.iter().zip(&p).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
                    }
                    last = Some(p);
                }
                let (near, _) = tab.nearest(&up.p()).unwrap();
                if near == t.name {
                    right += 1;
                }
                ends.push(format!("{}->{}", t.name, near));
            }
            let n = data.trials.len();
            println!("lr {lr} mom {mom}: {right}/{n} right, path {:.2} per trial  {}", path / n as f32, ends.join(" "));
        }
    }
}
