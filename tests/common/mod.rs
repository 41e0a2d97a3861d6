//! Support shared by every test binary (`tests/<subject>/main.rs` includes it as
//! `mod common`): the real `gaze serve` binary as a child process ([`Gaze`]: simulator,
//! oracle, SPNPB with a small trained checkpoint), a real Mosquitto broker on a free
//! loopback port with a generated configuration, an MQTT client that listens as Home
//! Assistant would, a local HTTP receiver for webhooks, local fakes of the chat platforms
//! ([`chat`]), and the means to run a test in a process of its own ([`alone`],
//! [`test_path`]).
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

pub mod chat;

/// The name libtest knows a test by, for `--exact`: `module` is the caller's
/// `module_path!()` (`daemon::store_crash`), whose first part is the binary's crate.
pub fn test_path(module: &str, test: &str) -> String {
    match module.split_once("::") {
        Some((_, inner)) => format!("{inner}::{test}"),
        None => test.to_string(),
    }
}

/// The variable that tells a test binary started by [`alone`] which test it runs.
const ALONE: &str = "GAZE_TESTS_ALONE";

/// Whether this process runs the calling test's body. A test that changes what the whole
/// process shares — environment variables, signal handlers — and so may not run beside
/// the other tests of its binary starts with
/// `if !alone(module_path!(), "its_name") { return; }`: the first call runs this test
/// binary again, filtered to that one test, checks that the child ran exactly it and that
/// it passed (its output is in the failure's message), and returns false; in the child it
/// returns true. `module` is the caller's `module_path!()`, `test` its function's name.
pub fn alone(module: &str, test: &str) -> bool {
    let name = test_path(module, test);
    if std::env::var(ALONE).is_ok_and(|n| n == name) {
        return true;
    }
    let out = Command::new(std::env::current_exe().unwrap())
        .args([name.as_str(), "--exact", "--nocapture", "--test-threads=1"])
        .env(ALONE, &name)
        .stdin(Stdio::null())
        .output()
        .expect("the test binary runs again");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && stdout.contains("test result: ok. 1 passed"),
        "{name} in a process of its own: {}\n--- stdout\n{stdout}\n--- stderr\n{stderr}",
        out.status
    );
    false
}

/// Waits for `cond`, failing with `what` after `limit` (a deadline for a test that would
/// otherwise hang, not a timing assertion).
pub fn wait_for(what: &str, limit: Duration, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < limit, "timed out after {limit:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A free loopback port (bound and released).
/// Appends every line a child writes to `stream` (its stderr, taken) to `log`, on a thread
/// of its own, until the child closes it.
pub fn collect_lines(stream: impl std::io::Read + Send + 'static, log: Arc<Mutex<String>>) {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines().map_while(Result::ok) {
            log.lock().unwrap().push_str(&format!("{line}\n"));
        }
    });
}

pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A folder with a small trained SPNPB checkpoint, as the daemon's `model.dir`.
pub fn models_dir(root: &Path) -> PathBuf {
    let models = root.join("models");
    std::fs::create_dir_all(&models).unwrap();
    let n_v = gaze::config::Config::default().vlm.oracle.dim;
    let data = gaze::spnpb::synthetic::SyntheticWorld::new(n_v).dataset(&[("E0-B0", -1.0), ("E1-B0", 1.0)], 40, 3);
    let cfg = gaze::spnpb::TrainConfig { max_epochs: 2, ..gaze::spnpb::TrainConfig::default() };
    gaze::spnpb::train(&data, &cfg, |_| {}).unwrap().model.save(models.join("small.safetensors")).unwrap();
    models
}

/// The daemon's configuration for the tests: port 0, the models folder, a fast arm, no
/// start-up exploration, no search after a look's attempts miss (a look without a model
/// misses, and the whole coverage takes minutes; tests/api/search.rs tests the search);
/// `extra` is appended (e.g. `[mqtt]`, `[[webhooks]]`).
pub fn config_toml(models: &Path, extra: &str) -> String {
    format!(
        r#"[server]
bind = "127.0.0.1:0"

[model]
dir = "{models}"
estimate_poses = 0
train_on_start = false

[sim]
scenes_dir = "{scenes}"

[service]
settle_ms = 50

[spnpb.control.search]
enabled = false

{extra}
"#,
        models = models.display(),
        scenes = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes"),
    )
}

/// `gaze serve` as a child process.
pub struct Gaze {
    child: Option<Child>,
    pub base: String,
    output: Arc<Mutex<String>>,
    http: ureq::Agent,
    /// The daemon's token (`GAZE_SERVER__TOKEN`), sent with every read: a token protects
    /// reads too.
    token: Option<String>,
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into()
}

impl Gaze {
    /// Starts `gaze serve --config <dir>/gaze.toml` with `toml`, and waits for its address.
    pub fn start(dir: &Path, toml: &str, env: &[(&str, &str)]) -> Gaze {
        let cfg = dir.join("gaze.toml");
        std::fs::write(&cfg, toml).unwrap();
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_gaze"));
        cmd.arg("--config")
            .arg(&cfg)
            .arg("serve")
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .env("RUST_LOG", std::env::var("TEST_LOG_GAZE").unwrap_or_else(|_| "info".into()))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        for (k, v) in env {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().expect("gaze serve starts");
        let output = Arc::new(Mutex::new(String::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let out = child.stdout.take().unwrap();
        let o = output.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if let Some(rest) = line.strip_prefix("gaze is listening on ") {
                    let _ = tx.send(rest.split_whitespace().next().unwrap_or("").to_string());
                }
                o.lock().unwrap().push_str(&format!("{line}\n"));
            }
        });
        collect_lines(child.stderr.take().unwrap(), output.clone());
        let base = match rx.recv_timeout(Duration::from_secs(120)) {
            Ok(b) => b,
            Err(_) => {
                let _ = child.kill();
                panic!("gaze serve did not start:\n{}", output.lock().unwrap());
            }
        };
        let token = env.iter().find(|(k, _)| *k == "GAZE_SERVER__TOKEN").map(|(_, v)| v.to_string());
        let g = Gaze { child: Some(child), base, output, http: agent(), token };
        wait_for("an active model", Duration::from_secs(60), || g.get("/api/v1/models")["active"].is_string());
        g
    }

    /// Everything the daemon wrote to stdout and stderr so far.
    pub fn output(&self) -> String {
        self.output.lock().unwrap().clone()
    }

    pub fn get(&self, path: &str) -> Value {
        self.get_text(path).1.parse().unwrap_or(Value::Null)
    }

    pub fn get_text(&self, path: &str) -> (u16, String) {
        let mut req = self.http.get(&format!("{}{path}", self.base));
        if let Some(t) = &self.token {
            req = req.header("authorization", format!("Bearer {t}"));
        }
        let mut r = req.call().unwrap();
        (r.status().as_u16(), r.body_mut().read_to_string().unwrap_or_default())
    }

    pub fn post(&self, path: &str, body: Value) -> (u16, Value) {
        let (s, t) = self.post_with(path, body, None);
        (s, t.parse().unwrap_or(Value::Null))
    }

    /// A POST with an optional bearer token: status and body text.
    pub fn post_with(&self, path: &str, body: Value, token: Option<&str>) -> (u16, String) {
        let mut req = self.http.post(&format!("{}{path}", self.base)).header("content-type", "application/json");
        if let Some(t) = token {
            req = req.header("authorization", format!("Bearer {t}"));
        }
        let mut r = req.send(body.to_string()).unwrap();
        (r.status().as_u16(), r.body_mut().read_to_string().unwrap_or_default())
    }

    /// `kill -9`.
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM, and wait for the orderly stop.
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            // SAFETY: kill(2) on our own child's pid.
            unsafe {
                libc::kill(c.id() as i32, libc::SIGTERM);
            }
            let _ = c.wait();
        }
    }
}

impl Drop for Gaze {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// Where the `mosquitto` binary is, if anywhere (`MOSQUITTO_BIN`, the PATH, /usr/sbin).
pub fn mosquitto_bin() -> Option<PathBuf> {
    if let Some(b) = std::env::var_os("MOSQUITTO_BIN") {
        return Some(b.into());
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin".into(), "/usr/local/sbin".into()])
        .map(|d| d.join("mosquitto"))
        .find(|p| p.is_file())
}

/// The broker for a test, or `None` (with a SKIPPED line) when Mosquitto is not installed
/// and this is not CI; on CI (`CI` set) a missing broker fails the test.
pub fn broker_or_skip(test: &str, users: &[(&str, &str)]) -> Option<Broker> {
    match mosquitto_bin() {
        Some(bin) => Some(Broker::start(bin, users)),
        None if std::env::var_os("CI").is_some() => {
            panic!("{test}: mosquitto is not installed (bash scripts/install-debian-deps.sh installs it)")
        }
        None => {
            eprintln!("SKIPPED {test}: mosquitto is not installed (bash scripts/install-debian-deps.sh)");
            None
        }
    }
}

/// A Mosquitto broker on a free loopback port, no persistence (a restart forgets every
/// retained message).
pub struct Broker {
    bin: PathBuf,
    child: Option<Child>,
    pub port: u16,
    conf: PathBuf,
    _dir: tempfile::TempDir,
    log: Arc<Mutex<String>>,
}

impl Broker {
    fn start(bin: PathBuf, users: &[(&str, &str)]) -> Broker {
        let dir = tempfile::tempdir().unwrap();
        let port = free_port();
        let mut conf = format!("listener {port} 127.0.0.1\npersistence false\nlog_dest stderr\nlog_type all\n");
        if users.is_empty() {
            conf.push_str("allow_anonymous true\n");
        } else {
            let pw = dir.path().join("passwd");
            std::fs::write(&pw, "").unwrap();
            for (u, p) in users {
                let passwd = bin.with_file_name("mosquitto_passwd");
                let passwd = if passwd.is_file() { passwd } else { "mosquitto_passwd".into() };
                let ok = Command::new(passwd).arg("-b").arg(&pw).arg(u).arg(p).status().unwrap();
                assert!(ok.success(), "mosquitto_passwd failed");
            }
            conf.push_str(&format!("allow_anonymous false\npassword_file {}\n", pw.display()));
        }
        let path = dir.path().join("mosquitto.conf");
        std::fs::write(&path, conf).unwrap();
        let mut b = Broker { bin, child: None, port, conf: path, _dir: dir, log: Arc::default() };
        b.run();
        b
    }

    fn run(&mut self) {
        let mut child = Command::new(&self.bin)
            .arg("-c")
            .arg(&self.conf)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("mosquitto starts");
        collect_lines(child.stderr.take().unwrap(), self.log.clone());
        self.child = Some(child);
        let port = self.port;
        wait_for("mosquitto to listen", Duration::from_secs(10), || TcpStream::connect(("127.0.0.1", port)).is_ok());
    }

    pub fn url(&self) -> String {
        format!("mqtt://127.0.0.1:{}", self.port)
    }

    /// Everything the broker logged (every packet: `log_type all`).
    pub fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    /// Kills the broker (SIGKILL: no goodbye to the clients).
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Starts it again on the same port.
    pub fn restart(&mut self) {
        self.stop();
        self.run();
    }
}

impl Drop for Broker {
    fn drop(&mut self) {
        self.stop();
    }
}

/// One message received.
#[derive(Debug, Clone)]
pub struct Message {
    pub topic: String,
    pub payload: Vec<u8>,
    pub retain: bool,
    pub at: Instant,
}

impl Message {
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.payload).into_owned()
    }
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.payload).unwrap_or(Value::Null)
    }
}

/// An MQTT client that subscribes as Home Assistant would and keeps every message; it
/// reconnects (and subscribes again) on its own.
pub struct Listener {
    client: rumqttc::Client,
    pub messages: Arc<Mutex<Vec<Message>>>,
    connected: Arc<Mutex<u32>>,
}

impl Listener {
    pub fn connect(port: u16, topics: &[&str], login: Option<(&str, &str)>) -> Listener {
        let mut o = rumqttc::MqttOptions::new(format!("ha-test-{}", free_port()), "127.0.0.1", port);
        o.set_keep_alive(Duration::from_secs(5));
        o.set_max_packet_size(8 << 20, 1 << 20);
        if let Some((u, p)) = login {
            o.set_credentials(u, p);
        }
        let (client, mut conn) = rumqttc::Client::new(o, 64);
        let messages: Arc<Mutex<Vec<Message>>> = Arc::default();
        let connected: Arc<Mutex<u32>> = Arc::default();
        let (m, c2, cl) = (messages.clone(), connected.clone(), client.clone());
        let topics: Vec<String> = topics.iter().map(|t| t.to_string()).collect();
        std::thread::spawn(move || {
            for ev in conn.iter() {
                match ev {
                    Ok(rumqttc::Event::Incoming(rumqttc::Packet::ConnAck(_))) => {
                        for t in &topics {
                            let _ = cl.try_subscribe(t.clone(), rumqttc::QoS::AtLeastOnce);
                        }
                        *c2.lock().unwrap() += 1;
                    }
                    Ok(rumqttc::Event::Incoming(rumqttc::Packet::Publish(p))) => m.lock().unwrap().push(Message {
                        topic: p.topic.clone(),
                        payload: p.payload.to_vec(),
                        retain: p.retain,
                        at: Instant::now(),
                    }),
                    Ok(_) => {}
                    Err(_) => std::thread::sleep(Duration::from_millis(100)),
                }
            }
        });
        let l = Listener { client, messages, connected };
        wait_for("the test's MQTT client to connect", Duration::from_secs(10), || *l.connected.lock().unwrap() > 0);
        // Let the subscriptions settle before anything is published.
        std::thread::sleep(Duration::from_millis(300));
        l
    }

    pub fn publish(&self, topic: &str, payload: &[u8], retain: bool) {
        self.client.publish(topic, rumqttc::QoS::AtLeastOnce, retain, payload.to_vec()).unwrap();
    }

    /// Messages so far (a copy).
    pub fn all(&self) -> Vec<Message> {
        self.messages.lock().unwrap().clone()
    }

    /// How many messages so far (a mark for [`Listener::since`]).
    pub fn mark(&self) -> usize {
        self.messages.lock().unwrap().len()
    }

    /// Messages after `mark` on `topic`.
    pub fn since(&self, mark: usize, topic: &str) -> Vec<Message> {
        self.messages.lock().unwrap()[mark..].iter().filter(|m| m.topic == topic).cloned().collect()
    }

    /// The last message on `topic`.
    pub fn last(&self, topic: &str) -> Option<Message> {
        self.messages.lock().unwrap().iter().rev().find(|m| m.topic == topic).cloned()
    }

    /// Waits for a message after `mark` on `topic` that `pred` accepts.
    pub fn wait(
        &self,
        what: &str,
        mark: usize,
        topic: &str,
        limit: Duration,
        pred: impl Fn(&Message) -> bool,
    ) -> Message {
        let mut found = None;
        wait_for(what, limit, || {
            found = self.since(mark, topic).into_iter().find(|m| pred(m));
            found.is_some()
        });
        found.unwrap()
    }
}

/// One request a [`Receiver`] got.
#[derive(Debug, Clone)]
pub struct Received {
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Received {
    pub fn header(&self, name: &str) -> Option<String> {
        self.headers.iter().find(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v.clone())
    }
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or(Value::Null)
    }
}

/// What a receiver answers to the n-th request (0-based): a status, or hang (never
/// answer while the test runs).
pub type Answer = Box<dyn Fn(usize) -> Option<u16> + Send + Sync>;

/// A local HTTP/1.1 receiver for webhooks: records every request, answers as told.
pub struct Receiver {
    pub port: u16,
    pub got: Arc<Mutex<Vec<Received>>>,
}

impl Receiver {
    /// Listens on `port` (0: a free one).
    pub fn start(port: u16, answer: Answer) -> Receiver {
        let listener = TcpListener::bind(("127.0.0.1", port)).unwrap();
        let port = listener.local_addr().unwrap().port();
        let got: Arc<Mutex<Vec<Received>>> = Arc::default();
        let g = got.clone();
        let answer = Arc::new(answer);
        std::thread::spawn(move || {
            for stream in listener.incoming().flatten() {
                let (g, answer) = (g.clone(), answer.clone());
                std::thread::spawn(move || serve(stream, g, answer));
            }
        });
        Receiver { port, got }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.port)
    }

    pub fn received(&self) -> Vec<Received> {
        self.got.lock().unwrap().clone()
    }
}

/// Header names and values, in the order received.
pub type Headers = Vec<(String, String)>;

/// One HTTP/1.1 request off a keep-alive connection: the request line, the headers and a
/// `Content-Length` body. `None` when the peer closed or the body was cut short.
#[allow(dead_code)] // each test binary uses a part of this module
pub fn read_request(reader: &mut impl BufRead) -> Option<(String, Headers, Vec<u8>)> {
    let mut line = String::new();
    if reader.read_line(&mut line).unwrap_or(0) == 0 {
        return None;
    }
    let mut headers = Vec::new();
    loop {
        let mut h = String::new();
        if reader.read_line(&mut h).unwrap_or(0) == 0 {
            return None;
        }
        let h = h.trim_end();
        if h.is_empty() {
            break;
        }
        if let Some((k, v)) = h.split_once(':') {
            headers.push((k.trim().to_string(), v.trim().to_string()));
        }
    }
    let len = headers
        .iter()
        .find(|(k, _)| k.eq_ignore_ascii_case("content-length"))
        .and_then(|(_, v)| v.parse().ok())
        .unwrap_or(0usize);
    let mut body = vec![0; len];
    reader.read_exact(&mut body).ok()?;
    Some((line, headers, body))
}

fn serve(stream: TcpStream, got: Arc<Mutex<Vec<Received>>>, answer: Arc<Answer>) {
    let mut reader = BufReader::new(stream.try_clone().unwrap());
    let mut stream = stream;
    loop {
        let Some((_, headers, body)) = read_request(&mut reader) else { return };
        let n = {
            let mut g = got.lock().unwrap();
            g.push(Received { headers, body });
            g.len() - 1
        };
        match answer(n) {
            Some(status) => {
                let resp = format!("HTTP/1.1 {status} X\r\ncontent-length: 2\r\ncontent-type: text/plain\r\n\r\nok");
                if stream.write_all(resp.as_bytes()).is_err() {
                    return;
                }
            }
            None => loop {
                std::thread::sleep(Duration::from_secs(3600));
            },
        }
    }
}
