//! The model side: SPNPB (`spnpb_core`, `gaze train` in `spnpb_cli`), CLIP (loading, the
//! reference fixture, `gaze clip fetch` against a local copy of the hub), the simulator and
//! its oracle, the dataset store under crashes (`store_crash`), and the paper's basic
//! experiment at CI size (`gaze eval basic --quick`, `eval_quick`).

#[path = "../common/mod.rs"]
mod common;

mod clip_fetch;
mod clip_loading;
mod clip_reference;
mod eval_quick;
mod oracle;
mod simulator;
mod spnpb_cli;
mod spnpb_core;
mod store_crash;
