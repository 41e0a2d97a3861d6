//! `/look` latency with and without webhooks whose receiver is slow (answers after 2 s)
//! or down: the `gaze serve` binary of this build (simulator, oracle, SPNPB with a small
//! checkpoint) as a child process. Two figures per setting: the round trip of `POST /look` with
//! `"wait": false` (the control path up to the queue: what Home Assistant's
//! `rest_command` waits for) and of a whole look (`"wait": true`: planning, motion,
//! settling, the frame). Figures, not assertions: `cargo bench --bench webhooks`.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

#[path = "../tests/common/mod.rs"]
mod support;

const LOOKS: usize = 8;
const INSTRUCTIONS: [&str; 4] = ["find the mug", "find the clock", "find the bottle", "find the headphones"];

/// A receiver that reads each request and answers 200 after `delay`.
fn slow_receiver(delay: Duration) -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = l.local_addr().unwrap().port();
    std::thread::spawn(move || {
        for s in l.incoming().flatten() {
            std::thread::spawn(move || {
                let mut r = BufReader::new(s.try_clone().unwrap());
                let mut s = s;
                loop {
                    let (mut line, mut len) = (String::new(), 0usize);
                    if r.read_line(&mut line).unwrap_or(0) == 0 {
                        return;
                    }
                    loop {
                        let mut h = String::new();
                        if r.read_line(&mut h).unwrap_or(0) == 0 {
                            return;
                        }
                        if h.trim().is_empty() {
                            break;
                        }
                        if let Some(v) = h.to_ascii_lowercase().strip_prefix("content-length:") {
                            len = v.trim().parse().unwrap_or(0);
                        }
                    }
                    let mut body = vec![0; len];
                    if r.read_exact(&mut body).is_err() {
                        return;
                    }
                    std::thread::sleep(delay);
                    if s.write_all(b"HTTP/1.1 200 OK\r\ncontent-length: 0\r\n\r\n").is_err() {
                        return;
                    }
                }
            });
        }
    });
    port
}

fn stats(mut xs: Vec<f64>) -> (f64, f64, f64) {
    xs.sort_by(f64::total_cmp);
    let q = |p: f64| xs[((xs.len() - 1) as f64 * p).round() as usize];
    (q(0.5), q(0.9), xs.iter().sum::<f64>() / xs.len() as f64)
}

fn run(label: &str, webhook: Option<String>, root: &Path) -> (f64, f64) {
    let hook = match webhook {
        Some(url) => format!(
            "[[webhooks]]\nname = \"bench\"\nurl = \"{url}\"\nevents = [\"*\"]\nsecret = \"bench-secret-123\"\n\
             include_snapshot = true\ntimeout_s = 30\nmax_attempts = 1000\nbackoff_initial_s = 0.1\nbackoff_max_s = 1.0\n"
        ),
        None => String::new(),
    };
    let toml = support::config_toml(&root.join("models"), &hook).replace(
        "settle_ms = 50",
        &format!("settle_ms = 50\nwebhooks_dir = \"{}\"", root.join(format!("outbox-{label}")).display()),
    );
    let dir = root.join(format!("run-{label}"));
    std::fs::create_dir_all(&dir).unwrap();
    let mut g = support::Gaze::start(&dir, &toml, &[]);
    let base = g.base.clone();
    let http: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into();
    let post = |body: Value| -> (u16, Value, f64) {
        let t = Instant::now();
        let mut r = http
            .post(&format!("{base}/api/v1/look"))
            .header("content-type", "application/json")
            .send_json(body)
            .unwrap();
        let ms = t.elapsed().as_secs_f64() * 1e3;
        (r.status().as_u16(), r.body_mut().read_json().unwrap_or(Value::Null), ms)
    };
    let (mut accepted, mut whole) = (Vec::new(), Vec::new());
    // One look first, so that every setting starts warm.
    post(json!({ "instruction": "find the mug" }));
    for i in 0..LOOKS {
        let (s, b, ms) = post(json!({ "instruction": INSTRUCTIONS[i % 4], "wait": false }));
        assert_eq!(s, 202, "{b}");
        accepted.push(ms);
        let job = b["status_url"].as_str().unwrap().to_string();
        let t = Instant::now();
        while g.get(&job)["status"] != "done" {
            assert!(t.elapsed() < Duration::from_secs(120), "the look did not finish");
            std::thread::sleep(Duration::from_millis(20));
        }
        let (s, b, ms) = post(json!({ "instruction": INSTRUCTIONS[(i + 1) % 4] }));
        assert_eq!(s, 200, "{b}");
        whole.push(ms);
    }
    let pending = g.get("/api/v1/webhooks")["hooks"][0]["pending"].as_u64();
    g.stop();
    let (a50, a90, _) = stats(accepted);
    let (w50, w90, wmean) = stats(whole);
    println!(
        "{label:<28} wait:false median {a50:6.1} ms  p90 {a90:6.1} ms | whole look median {w50:7.1} ms  p90 {w90:7.1} ms  mean {wmean:7.1} ms | webhook events pending at the end: {}",
        pending.map(|p| p.to_string()).unwrap_or_else(|| "-".into())
    );
    (a50, w50)
}

fn main() {
    // `cargo test --benches` runs bench targets with --bench absent: nothing to do then.
    if !std::env::args().any(|a| a == "--bench") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    support::models_dir(dir.path());
    println!("/look latency, {LOOKS} looks per setting, the gaze binary of this build");
    let (a0, w0) = run("no webhook", None, dir.path());
    let slow = slow_receiver(Duration::from_secs(2));
    let (a1, w1) = run("receiver answering after 2 s", Some(format!("http://127.0.0.1:{slow}/hook")), dir.path());
    let down = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let (a2, w2) = run("receiver down", Some(format!("http://127.0.0.1:{down}/hook")), dir.path());
    let (a3, w3) = run("no webhook (again)", None, dir.path());
    println!(
        "ratios of medians to the mean of both runs without a webhook: slow receiver {:.2} / {:.2}, receiver down {:.2} / {:.2} (wait:false / whole look)",
        a1 / ((a0 + a3) / 2.0),
        w1 / ((w0 + w3) / 2.0),
        a2 / ((a0 + a3) / 2.0),
        w2 / ((w0 + w3) / 2.0)
    );
}
