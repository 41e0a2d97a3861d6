//! The hardware side: the HTTP camera against a local server (`camera_http`), the MyCobot
//! codec, configuration, driver and firmware emulator (`mycobot_*`, with pymycobot itself
//! in `mycobot_pymycobot`), and `gaze doctor` against the emulator (`doctor`).

#[path = "../common/mod.rs"]
mod common;

mod camera_http;
mod doctor;
mod mycobot_codec;
mod mycobot_config;
mod mycobot_driver;
mod mycobot_emulate_cli;
mod mycobot_pymycobot;
