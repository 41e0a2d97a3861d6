//! `gaze eval basic --quick`, the CI-sized run of the paper's basic experiment: the command
//! itself (the binary), its exit status (it fails when a sanity check does not hold) and
//! the files it promises.

use std::process::Command;

#[test]
fn eval_basic_quick_runs_and_passes_its_checks() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("basic");
    let run = Command::new(env!("CARGO_BIN_EXE_gaze"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["eval", "basic", "--quick", "--out"])
        .arg(&out)
        .env("OMP_WAIT_POLICY", "PASSIVE")
        .output()
        .expect("run gaze eval");
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "gaze eval basic --quick failed\n--- stdout\n{stdout}\n--- stderr\n{stderr}");

    for f in [
        "results.json",
        "results.md",
        "pb_map.png",
        "pb_distance.png",
        "view_control.png",
        "sequence.jpg",
        "dataset.safetensors",
        "models/pb-st.safetensors",
        "models/none.safetensors",
    ] {
        let p = out.join(f);
        assert!(p.metadata().map(|m| m.len() > 0).unwrap_or(false), "missing or empty: {}", p.display());
    }
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    // The paper's shape: 6 trials, 4 variants, 3 states × 25 instructions per variant; and
    // a fifth, PB+ST trained the daemon's way (its loss in the name).
    assert_eq!(r["trials"].as_array().unwrap().len(), 6);
    let training = r["training"].as_array().unwrap();
    let variants: Vec<&str> = training.iter().map(|t| t["variant"].as_str().unwrap()).collect();
    let fix = format!("PB+ST/{}", gaze::spnpb::TrainConfig::default().loss.label());
    assert_eq!(variants, ["PB+ST", "ST", "PB", "None", fix.as_str()]);
    // σ̂'s calibration on the held-out parts for the stochastic variants only.
    for t in training {
        let c = &t["held_out"]["calibration"];
        let stochastic = ["PB+ST", "ST"].contains(&t["variant"].as_str().unwrap()) || t["variant"] == fix.as_str();
        assert_eq!(c.is_object(), stochastic, "{t}");
        if stochastic {
            let (c1, c2) = (c["within_1sigma"].as_f64().unwrap(), c["within_2sigma"].as_f64().unwrap());
            assert!(0.0 < c1 && c1 < c2 && c2 <= 1.0, "{c}");
        }
    }
    let results_md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(results_md.contains("within 1σ̂ / 2σ̂") && results_md.contains(&fix), "{results_md}");
    let summary = r["summary"].as_array().unwrap();
    for s in summary {
        assert_eq!(s["n"], 25, "{s}");
        assert!(s["mean_mm"].as_f64().unwrap().is_finite());
    }
    assert_eq!(summary.len(), 3 * 8, "3 states × (5 variants + PB+ST at trained p_k + 2 references)");
    assert_eq!(r["sequence"].as_array().unwrap().len(), 5);
    assert_eq!(r["reading"], "a");
    let checks = r["checks"].as_array().unwrap();
    assert!(checks.len() >= 4);
    assert!(checks.iter().all(|c| c["passed"] == true), "{checks:?}");
    // The loaded model is the one that ran: its PB table has the six trained states.
    let m = gaze::spnpb::Spnpb::load(out.join("models/pb-st.safetensors")).unwrap();
    assert_eq!(m.pb_table().names.len(), 6);
}

#[test]
fn eval_rejects_an_unknown_experiment() {
    let run = Command::new(env!("CARGO_BIN_EXE_gaze"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["eval", "fancy", "--quick", "--out", "/nonexistent/never-written"])
        .output()
        .expect("run gaze eval");
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("unknown experiment") && stderr.contains("basic, advanced, live, drift or search"),
        "{stderr}"
    );
}
