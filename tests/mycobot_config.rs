//! `config/mycobot.toml` fits the structs the integrator embeds under `[arm.mycobot]`,
//! `[camera.v4l]` and `[camera.http]`.

use gaze::arm::mycobot::{MyCobotConfig, Variant};
use gaze::camera::http::HttpCameraConfig;
use gaze::camera::v4l::V4lConfig;

fn file() -> toml::Table {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/mycobot.toml")).unwrap();
    toml::from_str(&text).unwrap()
}

#[test]
fn shipped_config_parses_and_validates() {
    let t = file();
    let arm: MyCobotConfig = t["arm"]["mycobot"].clone().try_into().unwrap();
    arm.validate().unwrap();
    assert_eq!((arm.variant, arm.port(), arm.baud()), (Variant::M5, "/dev/ttyUSB0", 115_200));
    assert_eq!(arm.limits, gaze::arm::JointLimits::default());
    let cam: V4lConfig = t["camera"]["v4l"].clone().try_into().unwrap();
    cam.validate().unwrap();
    assert_eq!(cam.device, "/dev/video0");
    assert_eq!(t["vlm"]["weights"].as_str(), Some("models/clip-vit-base-patch32"));
}

#[test]
fn commented_http_camera_example_parses_when_uncommented() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/mycobot.toml")).unwrap();
    let block: String = text
        .lines()
        .skip_while(|l| !l.starts_with("# [camera.http]"))
        .skip(1)
        .take_while(|l| l.starts_with("# "))
        .map(|l| format!("{}\n", &l[2..]))
        .collect();
    let cam: HttpCameraConfig = toml::from_str(&block).unwrap();
    cam.validate().unwrap();
}
