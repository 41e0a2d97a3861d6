//! `config/mycobot.toml` loads as a whole configuration, and its commented HTTP camera
//! example parses once uncommented.

use gaze::arm::mycobot::{MyCobotConfig, Variant};
use gaze::camera::http::HttpCameraConfig;
use gaze::camera::v4l::V4lConfig;

#[test]
fn shipped_config_parses_and_validates() {
    let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/mycobot.toml"));
    let cfg = gaze::config::Config::load(Some(path)).unwrap();
    assert_eq!(cfg.arm.kind, gaze::config::ArmKind::Mycobot);
    let arm: &MyCobotConfig = &cfg.arm.mycobot;
    arm.validate().unwrap();
    assert_eq!((arm.variant, arm.port(), arm.baud()), (Variant::M5, "/dev/ttyUSB0", 115_200));
    assert_eq!(cfg.arm.limits, gaze::arm::JointLimits::default());
    assert_eq!(cfg.camera.kind, gaze::config::CameraKind::V4l);
    let cam: &V4lConfig = &cfg.camera.v4l;
    cam.validate().unwrap();
    assert_eq!(cam.device, "/dev/video0");
    assert_eq!(cfg.vlm.kind, gaze::config::VlmKind::Clip);
    assert_eq!(cfg.vlm.clip_dir, std::path::PathBuf::from("models/clip-vit-base-patch32"));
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
