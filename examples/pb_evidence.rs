//! Chooses the PB updater's evidence rule (`pb.evidence_window`, `pb.evidence_margin`) on
//! a model's own training trials, never on the states a benchmark measures: for windows of
//! the newest W samples of each training trial (the collection's one to three samples per
//! pose), the mean NLL at every trained p_k and at p = 0.
//!
//! For each margin it reports how often the rule would
//! - jump away from a correct p (another p_k beats the trial's own by more than the margin),
//! - miss a wrong p (started at another trial's p_k, the own p_k does not win by the margin),
//! - stay at p = 0 (the start without a stored p).
//!
//! `cargo run --release --example pb_evidence -- <model folder> [model] [window]`, e.g. the
//! `models/` folder of a daemon (its `bootstrap.safetensors` and `dataset/`).
use gaze::spnpb::{PbConfig, PbUpdater, Spnpb};
use gaze::store::{Sample, Store};

fn main() {
    let mut args = std::env::args().skip(1);
    let dir = args.next().expect("usage: pb_evidence <model folder> [model] [window]");
    let model = args.next().unwrap_or("bootstrap".into());
    let window: usize = args.next().map(|w| w.parse().expect("window: a number")).unwrap_or(24);
    let m = Spnpb::load(format!("{dir}/{model}.safetensors")).expect("a checkpoint");
    let (store, _) = Store::open(format!("{dir}/dataset")).expect("a dataset store");
    let tab = m.pb_table();
    println!("trained p_k:");
    for (n, p) in tab.names.iter().zip(&tab.values) {
        println!("  {n}: {p:?}");
    }
    let cfg = PbConfig {
        n_max: window,
        n_thre: window - 1,
        evidence_window: 0,
        // fp32 products: no fused lanes to set up for every window.
        precision: gaze::spnpb::PbPrecision::F32,
        ..PbConfig::default()
    }
    .paper();
    // (own loss, best other loss, loss at p = 0, per other p_j: loss there) per window
    let mut rows: Vec<(f64, f64, f64, Vec<f64>)> = Vec::new();
    for (k, name) in tab.names.iter().enumerate() {
        let Some(trial) = store.trial(name) else { continue };
        let samples: Vec<&Sample> = trial.samples.iter().collect();
        for start in (0..samples.len().saturating_sub(window)).step_by(window / 2) {
            let mut up = PbUpdater::new(&m, cfg.clone()).unwrap();
            for s in &samples[start..start + window] {
                up.push(&m, s).unwrap();
            }
            let losses: Vec<f64> = tab.values.iter().map(|p| up.loss_at(&m, p).unwrap()).collect();
            let own = losses[k];
            let others: Vec<f64> = losses.iter().enumerate().filter(|(j, _)| *j != k).map(|(_, l)| *l).collect();
            let best_other = others.iter().copied().fold(f64::INFINITY, f64::min);
            let zero = up.loss_at(&m, &vec![0.0; m.n_p()]).unwrap();
            rows.push((own, best_other, zero, others));
        }
    }
    let n = rows.len() as f64;
    println!("{} windows of {window} samples", rows.len());
    let mut gaps: Vec<f64> = rows.iter().map(|r| r.1 - r.0).collect();
    gaps.sort_by(f64::total_cmp);
    let q = |v: &[f64], f: f64| v[((v.len() - 1) as f64 * f) as usize];
    println!(
        "best other p_k minus own p_k: min {:.3}, 5 % {:.3}, median {:.3}",
        gaps[0],
        q(&gaps, 0.05),
        q(&gaps, 0.5)
    );
    println!("margin  false jumps  missed (from another p_k)  stays at p = 0");
    for margin in [0.0, 0.01, 0.02, 0.03, 0.05, 0.08, 0.1, 0.15, 0.2] {
        let false_jumps = rows.iter().filter(|r| r.1 < r.0 - margin).count() as f64 / n;
        let (mut missed, mut tries) = (0.0, 0.0);
        for r in &rows {
            for l in &r.3 {
                tries += 1.0;
                // From p_j: the rule jumps to the best p_k if it beats p_j by the margin;
                // it is right only when the best is the own p_k.
                let best = r.0.min(r.1);
                if best >= l - margin || r.0 > r.1 {
                    missed += 1.0;
                }
            }
        }
        let stays = rows.iter().filter(|r| r.0.min(r.1) >= r.2 - margin).count() as f64 / n;
        println!(
            "{margin:6.2}  {:10.1} %  {:24.1} %  {:13.1} %",
            100.0 * false_jumps,
            100.0 * missed / tries,
            100.0 * stays
        );
    }
}
