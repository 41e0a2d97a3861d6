//! How the stochastic model's training loss was chosen (issue 36; not part of the daemon):
//! records the basic experiment's training trials at the given seeds (as `gaze eval basic`
//! records them), trains PB+ST with each loss and stopping rule, and PB for reference, and
//! prints what the kept weights do on the training trials' held-out parts — the last 10 %
//! of each trial in time, never an evaluation state: the mean's squared error (normalized
//! units), the Gaussian NLL, and the share of residuals within 1σ̂ and 2σ̂.
//!
//! `cargo run --release --example loss_choice -- 21 22 23` (one line per seed and
//! setting, then the means over seeds). See docs/results.md ("The stochastic model's loss").
use gaze::eval::{run::training_data, EvalSettings, Experiment};
use gaze::spnpb::{train, StochasticLoss, StopOn, TrainConfig};

fn main() {
    let seeds: Vec<u64> = std::env::args().skip(1).map(|a| a.parse().expect("seeds are numbers")).collect();
    let seeds = if seeds.is_empty() { vec![21, 22, 23] } else { seeds };
    let cfg = gaze::config::Config::load(Some(std::path::Path::new("config/default.toml"))).expect("config");
    tch::set_num_threads(1);
    let exp = Experiment::basic();
    let settings: Vec<(&str, StochasticLoss, f64, StopOn, bool)> = vec![
        ("PB (squared error), stop on loss", StochasticLoss::Nll, 0.0, StopOn::Loss, false),
        ("NLL (paper), stop on loss", StochasticLoss::Nll, 0.0, StopOn::Loss, true),
        ("NLL, stop on mean error", StochasticLoss::Nll, 0.0, StopOn::MeanError, true),
        ("β-NLL 0.5, stop on loss", StochasticLoss::BetaNll, 0.5, StopOn::Loss, true),
        ("β-NLL 0.5, stop on mean error", StochasticLoss::BetaNll, 0.5, StopOn::MeanError, true),
        ("β-NLL 1.0, stop on loss", StochasticLoss::BetaNll, 1.0, StopOn::Loss, true),
        ("β-NLL 1.0, stop on mean error", StochasticLoss::BetaNll, 1.0, StopOn::MeanError, true),
        ("faithful, stop on loss", StochasticLoss::Faithful, 0.0, StopOn::Loss, true),
        ("faithful, stop on mean error", StochasticLoss::Faithful, 0.0, StopOn::MeanError, true),
    ];
    let mut sums = vec![[0.0f64; 5]; settings.len()];
    for &seed in &seeds {
        let st = EvalSettings::full(&cfg, seed);
        let (data, _) = training_data(&cfg, &exp, &st).expect("recording the training trials");
        for (i, (name, loss, beta, stop_on, stochastic)) in settings.iter().enumerate() {
            let mut tc = TrainConfig { seed, loss: *loss, beta: *beta, stop_on: *stop_on, ..st.train.clone() };
            tc.net.stochastic = *stochastic;
            let m = train(&data, &tc, |_| {}).expect("training");
            let h = m.held_out.expect("a held-out split");
            let (c1, c2) = h.calibration.map_or((f64::NAN, f64::NAN), |c| (c.within_1sigma, c.within_2sigma));
            let nll = h.nll.unwrap_or(f64::NAN);
            println!(
                "seed {seed:>3} | {name:<34} | epoch {:>3}/{:>3} | mean error {:.4} | NLL {:>8.4} | within 1σ {:>5.1} % | 2σ {:>5.1} % | {:.0} s",
                m.best_epoch,
                m.history.len(),
                h.mean_error,
                nll,
                100.0 * c1,
                100.0 * c2,
                m.elapsed.as_secs_f64()
            );
            for (s, v) in sums[i].iter_mut().zip([h.mean_error, nll, c1, c2, m.best_epoch as f64]) {
                *s += v;
            }
        }
    }
    println!("\nmeans over seeds {seeds:?}:");
    let n = seeds.len() as f64;
    for ((name, ..), s) in settings.iter().zip(&sums) {
        println!(
            "{name:<34} | mean error {:.4} | NLL {:>8.4} | within 1σ {:>5.1} % | 2σ {:>5.1} % | kept epoch {:>5.1}",
            s[0] / n,
            s[1] / n,
            100.0 * s[2] / n,
            100.0 * s[3] / n,
            s[4] / n
        );
    }
}
