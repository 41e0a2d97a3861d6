//! Experiments in the simulator: data collection, and the paper's evaluations
//! (`gaze eval basic|advanced`).

pub mod drift;
pub mod experiment;
pub mod live;
pub mod plot;
pub mod report;
pub mod results;
pub mod run;
pub mod search;
pub mod seeds;

use std::path::PathBuf;

use anyhow::{bail, Result};

pub use experiment::{Experiment, Instruction, State};
pub use results::{EvalReport, EvalSettings};
pub use run::run;

/// `gaze eval`: runs one of the paper's experiments in the simulator.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// `basic` (five objects, E0–E2 × B0/B1), `advanced` (the cluttered desk, E0–E9), or
    /// `live` (the daemon itself through a script of sessions, `eval::live`), or `drift`
    /// (rooms never trained on, and the daemon's continual learning, `eval::drift`), or
    /// `search` (objects moved where no trained state had them, the search off and on,
    /// `eval::search`).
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
    /// The seeds to run, `A..B` (both included), `N` or a comma list. With basic and
    /// advanced: each seed into <out>/seed-N (reused when already run with the same
    /// settings), then the aggregate across seeds (`eval::seeds`) into <out>.
    #[arg(long)]
    pub seeds: Option<String>,
    /// Seeds run at a time: basic and advanced with --seeds (default: 2 where there are two
    /// cores or more), search and drift (default 1); each uses --threads torch threads.
    #[arg(long)]
    pub jobs: Option<usize>,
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
    if args.experiment == "drift" {
        return drift_cli(cfg, args);
    }
    if args.experiment == "search" {
        return search_cli(cfg, args);
    }
    let Some(exp) = Experiment::by_name(&args.experiment) else {
        bail!("unknown experiment {:?}: use basic, advanced, live, drift or search", args.experiment);
    };
    if let Some(spec) = &args.seeds {
        return seeds_cli(cfg, &exp, live::parse_seeds(spec)?, args);
    }
    if args.jobs.is_some() {
        bail!("--jobs runs several seeds at a time: give --seeds A..B too");
    }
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
    fail_on(&report.checks)
}

/// Fails, naming them, when sanity checks did not hold.
fn fail_on(checks: &[results::Check]) -> Result<()> {
    let failed: Vec<&str> = checks.iter().filter(|c| !c.passed).map(|c| c.name.as_str()).collect();
    if !failed.is_empty() {
        bail!("{} sanity check(s) failed: {}", failed.len(), failed.join("; "));
    }
    Ok(())
}

fn seeds_cli(cfg: &crate::config::Config, exp: &Experiment, mut seeds: Vec<u64>, args: EvalArgs) -> Result<()> {
    seeds.sort_unstable();
    seeds.dedup();
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let jobs = args.jobs.unwrap_or(cores.min(2));
    if !(1..=64).contains(&jobs) {
        bail!("--jobs must be within 1–64");
    }
    let out = args.out.unwrap_or_else(|| seeds::default_out(exp, args.quick));
    let started = std::time::Instant::now();
    let report = seeds::run_seeds(cfg, exp, &seeds, args.quick, args.threads, jobs, &out, |line| {
        eprintln!("[{:6.1} s] {line}", started.elapsed().as_secs_f64());
    })?;
    println!("{}", seeds::markdown(&report));
    println!("wrote {} files to {}", report.files.len(), out.display());
    let failed: Vec<String> = report
        .seeds
        .iter()
        .filter(|s| !s.failed_checks.is_empty())
        .map(|s| format!("seed {}: {}", s.seed, s.failed_checks.join(", ")))
        .collect();
    if !failed.is_empty() {
        bail!("sanity checks failed at {} of {} seeds: {}", failed.len(), report.seeds.len(), failed.join("; "));
    }
    Ok(())
}

fn live_cli(cfg: &crate::config::Config, args: EvalArgs) -> Result<()> {
    if args.jobs.is_some() {
        bail!("--jobs is for basic and advanced with --seeds; `gaze eval live` runs its seeds in turn");
    }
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
    fail_on(&report.checks)
}

fn drift_cli(cfg: &crate::config::Config, args: EvalArgs) -> Result<()> {
    let seeds = match &args.seeds {
        Some(s) => live::parse_seeds(s)?,
        None => vec![args.seed],
    };
    let mut st = if args.quick { drift::DriftSettings::quick(seeds) } else { drift::DriftSettings::full(seeds) };
    st.threads = args.threads;
    st.jobs = args.jobs.unwrap_or(1);
    // The policy under test is the configuration's (`[retrain]`), with the script's idle
    // time and, in the quick run, its epochs.
    st.retrain = crate::service::brain::retrain::RetrainConfig {
        idle_s: st.retrain.idle_s,
        epochs: st.retrain.epochs,
        ..cfg.retrain.clone()
    };
    let out = args.out.unwrap_or_else(|| drift::default_out(args.quick));
    let started = std::time::Instant::now();
    let report = drift::run(cfg, &st, &out, |line| {
        eprintln!("[{:6.1} s] {line}", started.elapsed().as_secs_f64());
    })?;
    println!("{}", drift::markdown(&report));
    println!("wrote {} files to {}", report.files.len(), out.display());
    fail_on(&report.checks)
}

fn search_cli(cfg: &crate::config::Config, args: EvalArgs) -> Result<()> {
    let seeds = match &args.seeds {
        Some(s) => live::parse_seeds(s)?,
        None => vec![args.seed],
    };
    let mut st = if args.quick { search::SearchSettings::quick(seeds) } else { search::SearchSettings::full(seeds) };
    st.threads = args.threads;
    st.jobs = args.jobs.unwrap_or(1);
    // The search under test is the configuration's (`[spnpb.control.search]`), on.
    st.search = crate::spnpb::SearchConfig { enabled: true, ..cfg.spnpb.control.search.clone() };
    let out = args.out.unwrap_or_else(|| search::default_out(args.quick));
    let started = std::time::Instant::now();
    let report = search::run(cfg, &st, &out, |line| {
        eprintln!("[{:6.1} s] {line}", started.elapsed().as_secs_f64());
    })?;
    println!("{}", search::markdown(&report));
    println!("wrote {} files to {}", report.files.len(), out.display());
    fail_on(&report.checks)
}
