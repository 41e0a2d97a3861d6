//! Experiments in the simulator: data collection, and the paper's evaluations
//! (`gaze eval basic|advanced`).

pub mod collect;
pub mod experiment;
pub mod live;
pub mod plot;
pub mod report;
pub mod results;
pub mod run;

use std::path::PathBuf;

use anyhow::{bail, Result};

pub use experiment::{Experiment, Instruction, State};
pub use results::{EvalReport, EvalSettings};
pub use run::run;

/// `gaze eval`: runs one of the paper's experiments in the simulator.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// `basic` (five objects, E0–E2 × B0/B1), `advanced` (the cluttered desk, E0–E9), or
    /// `live` (the daemon itself through a script of sessions, `eval::live`).
    pub experiment: String,
    /// The reduced run for CI: 60 s trials, at most 150 epochs, 40 s online updates.
    #[arg(long)]
    pub quick: bool,
    /// Output folder. Default: reports/<experiment> (reports/<experiment>-quick with --quick).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Seed of everything the run draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `live` only: the seeds to run, `A..B` (both included), `N` or a comma list; default
    /// `--seed`.
    #[arg(long)]
    pub seeds: Option<String>,
    /// Torch threads. Default 1: on the 2-core reference machine one thread trains faster
    /// than two (`cargo bench --bench spnpb -- train/`: 321 vs 446 ms per epoch).
    #[arg(long, default_value_t = 1)]
    pub threads: i32,
}

/// Runs `gaze eval`; fails when a sanity check does not hold.
pub fn eval_cli(cfg: &crate::config::Config, args: EvalArgs) -> Result<()> {
    if !(1..=64).contains(&args.threads) {
        bail!("--threads must be within 1–64");
    }
    if args.experiment == "live" {
        return live_cli(cfg, args);
    }
    if args.seeds.is_some() {
        bail!("--seeds is for `gaze eval live`; use --seed N with basic and advanced");
    }
    let Some(exp) = Experiment::by_name(&args.experiment) else {
        bail!("unknown experiment {:?}: use basic, advanced or live", args.experiment);
    };
    let mut st = if args.quick { EvalSettings::quick(cfg, args.seed) } else { EvalSettings::full(cfg, args.seed) };
    st.threads = args.threads;
    let out = args.out.unwrap_or_else(|| {
        let d = run::default_out(&exp);
        if args.quick {
            d.with_file_name(format!("{}-quick", exp.name))
        } else {
            d
        }
    });
    let started = std::time::Instant::now();
    let report = run(cfg, &exp, &st, &out, |line| {
        eprintln!("[{:6.1} s] {line}", started.elapsed().as_secs_f64());
    })?;
    println!("{}", report::markdown(&report));
    println!("wrote {} files to {}", report.files.len(), out.display());
    let failed: Vec<&results::Check> = report.checks.iter().filter(|c| !c.passed).collect();
    if !failed.is_empty() {
        bail!(
            "{} sanity check(s) failed: {}",
            failed.len(),
            failed.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join("; ")
        );
    }
    Ok(())
}

fn live_cli(cfg: &crate::config::Config, args: EvalArgs) -> Result<()> {
    let seeds = match &args.seeds {
        Some(s) => live::parse_seeds(s)?,
        None => vec![args.seed],
    };
    let mut st = if args.quick { live::LiveSettings::quick(seeds) } else { live::LiveSettings::full(seeds) };
    st.threads = args.threads;
    let out = args.out.unwrap_or_else(|| live::default_out(args.quick));
    let started = std::time::Instant::now();
    let report = live::run(cfg, &st, &out, |line| {
        eprintln!("[{:6.1} s] {line}", started.elapsed().as_secs_f64());
    })?;
    println!("{}", live::markdown(&report));
    println!("wrote {} files to {}", report.files.len(), out.display());
    let failed: Vec<&results::Check> = report.checks.iter().filter(|c| !c.passed).collect();
    if !failed.is_empty() {
        bail!(
            "{} sanity check(s) failed: {}",
            failed.len(),
            failed.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join("; ")
        );
    }
    Ok(())
}
