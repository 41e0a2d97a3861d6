//! Experiments in the simulator: data collection, and the paper's evaluations.

pub mod collect;
