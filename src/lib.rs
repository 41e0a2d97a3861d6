//! gaze: points a camera on a low-cost, low-rigidity robot arm where a sentence says.
//!
//! The method is SPNPB (Kawaharazuka et al., Humanoids 2023): a network that predicts,
//! with uncertainty, what the camera will see (a CLIP embedding) and which gravity torques
//! the joints will carry for a commanded pose, under a parametric bias that adapts online.
//! See `docs/ARCHITECTURE.md` for the map of this crate.

pub mod api;
pub mod arm;
pub mod camera;
pub mod cli;
pub mod collect;
pub mod config;
pub mod cpu;
pub mod daemon;
pub mod eval;
pub mod integrations;
pub mod kinematics;
pub mod service;
pub mod sim;
pub mod spnpb;
pub mod store;
pub mod vlm;
