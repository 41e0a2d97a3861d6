//! The container without a Docker engine: `scripts/check-container.sh` builds the image's
//! runtime file set (scripts/runtime-root.sh, the Dockerfile's last stage) into a temporary
//! root and runs this build's `gaze` in it with chroot, as the Dockerfile's USER and with
//! only its ENV: it must refuse to start without a token, start with a token file, pass
//! the HEALTHCHECK, write only into its volume and stop on SIGTERM. Needs root (chroot);
//! says SKIPPED without it, and fails on CI.

#[test]
fn the_image_file_set_starts_as_its_user_with_its_environment() {
    let out = std::process::Command::new("bash")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/check-container.sh"))
        .arg(env!("CARGO_BIN_EXE_gaze"))
        .output()
        .expect("bash runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    eprintln!("{text}");
    assert!(out.status.success(), "scripts/check-container.sh failed:\n{text}");
}
