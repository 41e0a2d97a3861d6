//! The product's own parts running as the daemon, and the binary's commands: the daemon
//! with simulator, oracle and SPNPB brain (`spnpb`), restarts over what crashes and broken
//! disks leave (`damage`), continual learning, live data and the visual memory under
//! `kill -9` (`retrain_crash`, `live_crash`, `memory_crash`), the daemon's CI-sized
//! experiments `gaze eval live|drift|search --quick` (`eval_*`), room novelty (a
//! measurement, ignored by default), the `gaze` binary as a user meets it (`cli`) and the
//! container's file set (`container`).

#[path = "../common/mod.rs"]
mod common;

mod cli;
mod container;
mod damage;
mod eval_drift_quick;
mod eval_live_quick;
mod eval_search_quick;
mod live_crash;
mod memory_crash;
mod memory_recall;
mod retrain_crash;
mod room_novelty;
mod spnpb;
