//! `gaze eval search --quick`, the CI-sized run of the search-and-memory experiment: the
//! binary, its exit status (it fails when a check does not hold), its report, and two
//! seeds at a time (`--jobs 2`) giving each seed's looks in seed order.

use std::process::Command;

#[test]
fn eval_search_quick_searches_remembers_and_passes_its_checks() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("search");
    let run = Command::new(env!("CARGO_BIN_EXE_gaze"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["eval", "search", "--quick", "--seeds", "0..1", "--jobs", "2", "--out"])
        .arg(&out)
        .env("OMP_WAIT_POLICY", "PASSIVE")
        .output()
        .expect("run gaze eval search");
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "gaze eval search --quick failed\n--- stdout\n{stdout}\n--- stderr\n{stderr}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    let looks = r["looks"].as_array().unwrap();
    let seeds: Vec<u64> = looks.iter().map(|l| l["seed"].as_u64().unwrap()).collect();
    assert!(seeds.windows(2).all(|w| w[0] <= w[1]) && seeds.contains(&0) && seeds.contains(&1), "{seeds:?}");
    // Every look lists each of its views; a search's views are marked.
    for l in looks {
        let trace = l["trace"].as_array().unwrap();
        assert_eq!(trace.len() as u64, l["views"].as_u64().unwrap(), "{l}");
        let searched = trace.iter().filter(|t| t["search"] == true).count() as u64;
        assert_eq!(searched, l["search_views"].as_u64().unwrap(), "{l}");
        if l["phase"] == "off" {
            assert_eq!(searched, 0, "{l}");
        }
    }
    // The memory was asked after each state's patrol with the search on.
    let q = r["memory_queries"].as_array().unwrap();
    assert!(q.len() >= 6, "{} questions", q.len());
    assert!(r["memory"]["right_rate"].as_f64().unwrap() > 0.0);
    let checks = r["checks"].as_array().unwrap();
    assert!(checks.len() >= 4);
    assert!(checks.iter().all(|c| c["passed"] == true), "{checks:?}");
    assert!(out.join("results.md").metadata().unwrap().len() > 0);
}
