//! The daemon over real HTTP on a free loopback port, the simulator behind it and a brain
//! test double (see `support::DoubleBrain`) in place of SPNPB.

#[path = "../chat_support/mod.rs"]
mod chat_support;
#[path = "../integrations_support/mod.rs"]
mod integrations_support;

mod browser;
mod connections;
mod errors;
mod live;
mod look;
mod looks;
mod mycobot;
mod page;
mod security;
mod streams;
mod support;
mod training;
mod views;
