//! `gaze train`: trains a model on a dataset store and writes a checkpoint.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};

use crate::spnpb::{train, StochasticLoss, TrainConfig};
use crate::store::Store;

/// Arguments of `gaze train`.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// The trials to train on: a dataset store folder (what the daemon recorded,
    /// `<model.dir>/dataset`, e.g. models/dataset) or a dataset file `gaze eval` wrote
    /// (reports/<experiment>/dataset.safetensors).
    #[arg(long)]
    pub data: PathBuf,
    /// Checkpoint to write, e.g. models/basic.safetensors.
    #[arg(long)]
    pub out: PathBuf,
    /// Train on these trials only (comma-separated names); default: every trial.
    #[arg(long, value_delimiter = ',')]
    pub trials: Vec<String>,
    /// Training configuration (TOML with the fields of `TrainConfig`; `[net]` for the
    /// network). Flags below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Ablation variant: pb+st (SPNPB), st, pb or none.
    #[arg(long)]
    pub variant: Option<String>,
    /// Loss of the stochastic variants: faithful (the default), beta-nll, or nll (the
    /// paper's). See docs/guide/learning.md.
    #[arg(long)]
    pub loss: Option<String>,
    /// β of `--loss beta-nll`, in [0, 1] (default 0.5).
    #[arg(long)]
    pub beta: Option<f64>,
    /// Upper bound on epochs.
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Random seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Torch threads. Default 1, as `gaze eval`: on a 2-core machine torch's own choice
    /// (2) trained 5.7× slower (15 epochs of 3000 samples: 22.6 s against 3.9 s).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Print nothing but errors.
    #[arg(long)]
    pub quiet: bool,
}

/// Builds the training configuration from `--config` and the flags.
pub fn config_from_args(args: &TrainArgs) -> anyhow::Result<TrainConfig> {
    let mut cfg = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("{} is not a valid training configuration", p.display()))?
        }
        None => TrainConfig::default(),
    };
    if let Some(v) = &args.variant {
        let (pbias, st) = match v.to_ascii_lowercase().as_str() {
            "pb+st" | "spnpb" => (true, true),
            "st" => (false, true),
            "pb" => (true, false),
            "none" => (false, false),
            other => anyhow::bail!("unknown variant {other:?}; use pb+st, st, pb or none"),
        };
        cfg.net.parametric_bias = pbias;
        cfg.net.stochastic = st;
    }
    if let Some(l) = &args.loss {
        cfg.loss = match l.to_ascii_lowercase().replace('_', "-").as_str() {
            "nll" | "paper" => StochasticLoss::Nll,
            "beta-nll" | "β-nll" => StochasticLoss::BetaNll,
            "faithful" => StochasticLoss::Faithful,
            other => anyhow::bail!("unknown loss {other:?}; use faithful, beta-nll or nll (the paper's)"),
        };
    }
    if let Some(b) = args.beta {
        if cfg.loss != StochasticLoss::BetaNll {
            anyhow::bail!("--beta is β of the beta-nll loss; add --loss beta-nll");
        }
        cfg.beta = b;
    }
    if let Some(e) = args.epochs {
        cfg.max_epochs = e;
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// Reads `--data` (a store folder or a `.safetensors` dataset file) and keeps `--trials`.
fn load_data(args: &TrainArgs) -> anyhow::Result<crate::store::Dataset> {
    let names: Vec<&str> = args.trials.iter().map(String::as_str).collect();
    if args.data.is_file() {
        let all = crate::store::Dataset::read_safetensors(&args.data)
            .with_context(|| format!("cannot read the dataset file {}", args.data.display()))?;
        if names.is_empty() {
            return Ok(all);
        }
        let trials = names
            .iter()
            .map(|n| {
                all.trials.iter().find(|t| t.name == *n).cloned().with_context(|| {
                    let known: Vec<&str> = all.trials.iter().map(|t| t.name.as_str()).collect();
                    format!("{} has no trial {n:?} (it has {})", args.data.display(), known.join(", "))
                })
            })
            .collect::<anyhow::Result<_>>()?;
        return Ok(crate::store::Dataset { n_v: all.n_v, trials });
    }
    let (store, report) =
        Store::open(&args.data).with_context(|| format!("cannot open the dataset store {}", args.data.display()))?;
    for t in &report.torn {
        eprintln!(
            "warning: trial {}: skipped a torn tail of {} bytes at byte {} ({})",
            t.trial, t.bytes, t.offset, t.reason
        );
    }
    for (p, why) in &report.skipped {
        eprintln!("warning: skipped {}: {why}", p.display());
    }
    Ok(if names.is_empty() { store.dataset() } else { store.select(&names)? })
}

/// Runs `gaze train`: loads the store, trains with a progress bar and a loss line per
/// epoch, prints the learned p_k per trial, writes the checkpoint.
pub fn train_cli(args: TrainArgs) -> anyhow::Result<()> {
    let cfg = config_from_args(&args)?;
    if !(1..=64).contains(&args.threads) {
        anyhow::bail!("--threads must be within 1–64");
    }
    tch::set_num_threads(args.threads as i32);
    let data = load_data(&args)?;
    if !args.quiet {
        println!(
            "training {}{} on {} samples in {} trials (N_v = {}), up to {} epochs",
            cfg.net.variant(),
            if cfg.net.stochastic { format!(" ({} loss)", cfg.loss.label()) } else { String::new() },
            data.len(),
            data.trials.len(),
            data.n_v,
            cfg.max_epochs
        );
    }
    // A progress bar on a terminal; elsewhere (a log file, a pipe) a line every 10 epochs,
    // as `gaze eval` prints.
    let terminal = std::io::stderr().is_terminal();
    let bar = if args.quiet || !terminal { ProgressBar::hidden() } else { ProgressBar::new(cfg.max_epochs as u64) };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} epochs  {elapsed_precise}  {msg}").expect("valid template"),
    );
    let trained = train(&data, &cfg, |r| {
        let val = r.val_loss.map_or(String::new(), |v| format!("  held-out {v:.5}"))
            + &r.val_mean_error.map_or(String::new(), |v| format!("  mean error {v:.5}"));
        if !terminal && !args.quiet && (r.epoch == 1 || r.epoch % 10 == 0) {
            println!("epoch {:4}/{}  train {:.5}{val}", r.epoch, cfg.max_epochs, r.train_loss);
        }
        bar.println(format!("epoch {:4}  train {:.5}{val}", r.epoch, r.train_loss));
        bar.set_position(r.epoch as u64);
        bar.set_message(format!("loss {:.4}", r.train_loss));
    })?;
    bar.finish_and_clear();
    let m = &trained.model;
    if !args.quiet {
        println!(
            "done in {:.1} s: {} epochs, kept epoch {}{}",
            trained.elapsed.as_secs_f64(),
            trained.history.len(),
            trained.best_epoch,
            if trained.stopped_early { " (early stop)" } else { "" }
        );
        if let Some(h) = &trained.held_out {
            let c = h.calibration.map_or(String::new(), |c| {
                format!(
                    ", {:.1} % of residuals within 1σ̂ and {:.1} % within 2σ̂ (a Gaussian: 68.3 / 95.4)",
                    100.0 * c.within_1sigma,
                    100.0 * c.within_2sigma
                )
            });
            println!("held out: error of the mean {:.5}{c}", h.mean_error);
        }
        if m.n_p() > 0 {
            println!("learned parametric bias per trial:");
            for (name, p) in m.pb_table().names.iter().zip(&m.pb_table().values) {
                let labels =
                    data.trials.iter().find(|t| &t.name == name).map(|t| t.labels.join(" ")).unwrap_or_default();
                let ps: Vec<String> = p.iter().map(|x| format!("{x:+.4}")).collect();
                println!("  {name:<24} p = [{}]  {labels}", ps.join(", "));
            }
        }
    }
    m.save(&args.out).with_context(|| format!("cannot write the checkpoint {}", args.out.display()))?;
    if !args.quiet {
        println!("wrote {}", args.out.display());
    }
    Ok(())
}
