//! The HTTP API: the daemon over real HTTP on a free loopback port, the simulator behind it
//! and a brain test double (see `support::DoubleBrain`) in place of SPNPB; the `[server]`
//! settings from the environment (`server_config`) and the per-address connection shares
//! against the real `gaze serve` binary (`slow_body`).

#[path = "../common/mod.rs"]
mod common;

mod browser;
mod connections;
mod errors;
mod live;
mod look;
mod looks;
mod memory;
mod mycobot;
mod page;
mod page_features;
mod search;
mod security;
mod server_config;
mod slow_body;
mod streams;
mod support;
mod training;
mod views;
