//! `gaze eval live --quick`, the CI-sized run of the daemon's own benchmark: the binary,
//! its exit status (it fails when a sanity check does not hold) and what it promises.

use std::process::Command;

#[test]
fn eval_live_quick_runs_the_daemon_and_passes_its_checks() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("live");
    let run = Command::new(env!("CARGO_BIN_EXE_gaze"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["eval", "live", "--quick", "--seed", "1", "--out"])
        .arg(&out)
        .env("OMP_WAIT_POLICY", "PASSIVE")
        .output()
        .expect("run gaze eval live");
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "gaze eval live --quick failed\n--- stdout\n{stdout}\n--- stderr\n{stderr}");
    for f in ["results.json", "results.md", "framing-after-switch.png"] {
        let p = out.join(f);
        assert!(p.metadata().map(|m| m.len() > 0).unwrap_or(false), "missing or empty: {}", p.display());
    }
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    // Three states × 10 looks, a cold start and a second start.
    let looks = r["looks"].as_array().unwrap();
    assert_eq!(looks.len(), 30);
    let starts: Vec<&str> = r["starts"].as_array().unwrap().iter().map(|s| s["kind"].as_str().unwrap()).collect();
    assert_eq!(starts, ["cold", "restart"]);
    for l in looks {
        let n = l["attempts"].as_u64().unwrap();
        assert!((1..=3).contains(&n), "{l}");
        assert_eq!(l["compute_ms"].as_array().unwrap().len() as u64, n);
    }
    let checks = r["checks"].as_array().unwrap();
    assert!(checks.len() >= 3);
    assert!(checks.iter().all(|c| c["passed"] == true), "{checks:?}");
}

#[test]
fn eval_live_rejects_bad_seeds() {
    let run = Command::new(env!("CARGO_BIN_EXE_gaze"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["eval", "live", "--seeds", "4..1"])
        .output()
        .expect("run gaze eval live");
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("--seeds"), "{stderr}");
}
