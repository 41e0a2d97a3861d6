//! The `gaze` command line: what `src/main.rs` runs. Its subcommands' own code is here too
//! (`clip`, `doctor`, `emulate`, `train`; `gaze eval` is `crate::eval`'s), and so is
//! `anyhow`: the library below reports typed errors.

pub mod bench;
pub mod clip;
pub mod doctor;
pub mod emulate;
pub mod train;

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};

use crate::config::Config;
use crate::sim::clock::ManualClock;
use crate::sim::SimWorld;

/// The `gaze` binary: the process's environment for libtorch, logging, the command line,
/// then [`run`]. An error is printed as `Error: …` with its causes, exit status 1.
pub fn main() -> std::process::ExitCode {
    // libgomp's default busy-waiting makes torch's threads fight other processes for a
    // small machine's cores (measured: 20× slower on a shared 2-core machine); it must be
    // set before libtorch starts its thread pool.
    if std::env::var_os("OMP_WAIT_POLICY").is_none() {
        std::env::set_var("OMP_WAIT_POLICY", "PASSIVE");
    }
    // RUST_BACKTRACE=1 is for panics: a user's error (a missing file, a bad flag) is a
    // message, not a 20-frame backtrace. RUST_LIB_BACKTRACE=1 still gets them.
    if std::env::var_os("RUST_LIB_BACKTRACE").is_none() {
        std::env::set_var("RUST_LIB_BACKTRACE", "0");
    }
    // The HTTP and MQTT clients log URLs (a Home Assistant webhook's path is its secret,
    // a camera URL may carry a password) and raw bytes at debug and trace: they stay at
    // info whatever RUST_LOG says.
    let filter = ["ureq=info", "ureq_proto=info", "rumqttc=info"]
        .iter()
        .fold(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()), |f, d| {
            f.add_directive(d.parse().expect("a valid directive"))
        });
    // Colours only on a terminal: `docker logs`, journald and files get plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr()) && std::env::var_os("NO_COLOR").is_none();
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi).init();
    let cli = Cli::parse();
    if cli.command.is_one_shot() {
        quit_quietly_on_closed_stdout();
    }
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // As `fn main() -> anyhow::Result<()>` reports it.
            eprintln!("Error: {e:?}");
            std::process::ExitCode::FAILURE
        }
    }
}

#[derive(Debug, Parser)]
#[command(
    name = "gaze",
    version,
    about = "Points a camera on a low-cost, low-rigidity robot arm where a sentence says"
)]
pub struct Cli {
    /// Configuration file (TOML). Defaults to config/default.toml when it exists.
    #[arg(long, global = true, env = "GAZE_CONFIG")]
    pub config: Option<PathBuf>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// The simulator.
    #[command(subcommand)]
    Sim(SimCommand),
    /// Trains an SPNPB model from recorded trials.
    Train(train::TrainArgs),
    /// Checks the configuration against this machine (arm port and angles, camera, CLIP
    /// weights, model folder, what was moved to quarantine) without moving the arm.
    Doctor(DoctorArgs),
    /// CLIP weights: fetch them from the Hugging Face hub or a mirror, convert a PyTorch
    /// checkpoint.
    #[command(subcommand)]
    Clip(clip::ClipCommand),
    /// Firmware emulators, for trying the drivers without hardware.
    #[command(subcommand)]
    Emulate(EmulateCommand),
    /// Runs the daemon: the arm, camera, model and the HTTP/WebSocket API.
    Serve(ServeArgs),
    /// Asks a running daemon to look where a sentence says, prints the result and saves the
    /// snapshot.
    Look(LookArgs),
    /// Reproduces the paper's experiments in the simulator (data, training of the four
    /// variants, PB map, online update, view control), with tables and figures.
    Eval(crate::eval::EvalArgs),
    /// Asks the daemon on this machine whether it answers (`GET /api/v1/healthz`); exits 0
    /// when it does. The container's HEALTHCHECK, which needs no curl in the image.
    Healthcheck(HealthcheckArgs),
    /// Home Assistant over MQTT.
    #[command(subcommand)]
    Mqtt(MqttCommand),
    /// Chat bots (Telegram, Slack, Discord; docs/chat.md).
    #[command(subcommand)]
    Chat(ChatCommand),
    /// Measures this CPU's fp32 peak and gaze's hot paths against it (view control, the PB
    /// update, a training epoch, CLIP), at 1 thread and every core; `--peer` compares plain
    /// PyTorch in the same sitting.
    Bench(bench::BenchArgs),
}

#[derive(Debug, Subcommand)]
pub enum ChatCommand {
    /// Discord: register gaze's slash commands for the application of `[discord]`.
    #[command(subcommand)]
    Discord(DiscordCommand),
}

#[derive(Debug, Subcommand)]
pub enum DiscordCommand {
    /// Registers /look, /snapshot, /home, /stop and /status (overwrites the application's
    /// global commands); needs discord.application_id and discord.bot_token.
    Register,
}

#[derive(Debug, Args)]
pub struct HealthcheckArgs {
    /// The daemon's address; default: `server.bind` of the configuration, with a wildcard
    /// address (0.0.0.0, [::]) asked on loopback.
    #[arg(long)]
    pub url: Option<String>,
    /// Seconds to wait for the answer.
    #[arg(long, default_value_t = 5.0)]
    pub timeout: f64,
}

#[derive(Debug, Subcommand)]
pub enum MqttCommand {
    /// Clears this node's retained discovery documents (and state, image, availability)
    /// on the broker of `[mqtt]`, so that the device leaves Home Assistant.
    Remove,
}

impl Command {
    /// Whether the command runs, prints and ends (as opposed to serving until stopped).
    pub fn is_one_shot(&self) -> bool {
        !matches!(self, Command::Serve(_) | Command::Emulate(_))
    }
}

/// Makes a write to a closed stdout end the process quietly, as other command-line tools
/// do (`gaze look … | head -2`), instead of a "failed printing to stdout" panic: the
/// default action of SIGPIPE, which Rust's runtime sets to "ignore". Only for one-shot
/// commands: the daemon must survive clients that hang up.
pub fn quit_quietly_on_closed_stdout() {
    // SAFETY: restores the default disposition of one signal before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

#[derive(Debug, Args)]
pub struct DoctorArgs {
    /// Where a running daemon answers, asked when it holds the arm's port (default: from
    /// server.bind).
    #[arg(long, env = "GAZE_URL")]
    pub url: Option<String>,
}

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Address to listen on (overrides server.bind / GAZE_SERVER__BIND).
    #[arg(long)]
    pub bind: Option<String>,
}

#[derive(Debug, Args)]
pub struct LookArgs {
    /// What to look at, e.g. "find the mug".
    pub instruction: String,
    /// The daemon's base URL.
    #[arg(long, env = "GAZE_URL", default_value = "http://127.0.0.1:8080")]
    pub url: String,
    /// Bearer token, when the daemon requires one.
    #[arg(long, env = "GAZE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Where to save the snapshot (JPEG).
    #[arg(short, long, default_value = "look.jpg")]
    pub output: PathBuf,
    /// Print the daemon's whole JSON reply.
    #[arg(long)]
    pub json: bool,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 120.0)]
    pub timeout: f64,
}

#[derive(Debug, Subcommand)]
pub enum EmulateCommand {
    /// Emulates a MyCobot 280's firmware on a pseudo-terminal and prints its device path.
    Mycobot(emulate::EmulateArgs),
}

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Renders what the simulated camera sees at given joint angles.
    Render(RenderArgs),
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    /// Scene name (config/scenes/<name>.toml) or path.
    #[arg(long)]
    pub scene: Option<String>,
    /// Environment state, e.g. E1.
    #[arg(long)]
    pub env: Option<String>,
    /// Body state, e.g. B0 or B1.
    #[arg(long)]
    pub body: Option<String>,
    /// Commanded angles of joints 1–4, degrees, comma-separated.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_value = "0,0,0,0")]
    pub joints: Vec<f64>,
    /// Output PNG.
    #[arg(short, long, default_value = "view.png")]
    pub output: PathBuf,
    /// Also write the object-id map as a PNG (each object a colour).
    #[arg(long)]
    pub ids: Option<PathBuf>,
}

/// Reads the configuration named on the command line, or config/default.toml.
pub fn load_config(path: Option<&PathBuf>) -> Result<Config> {
    let default = PathBuf::from("config/default.toml");
    let file = match path {
        Some(p) => Some(p.clone()),
        None if default.exists() => Some(default),
        None => None,
    };
    Ok(Config::load(file.as_deref())?)
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Sim(SimCommand::Render(args)) => sim_render(load_config(cli.config.as_ref())?, args),
        Command::Serve(args) => serve(load_config(cli.config.as_ref())?, args),
        Command::Look(args) => look(args),
        Command::Eval(args) => crate::eval::eval_cli(&load_config(cli.config.as_ref())?, args),
        Command::Train(args) => train::train_cli(args),
        Command::Bench(args) => bench::bench_cli(args),
        Command::Doctor(args) => doctor(load_config(cli.config.as_ref())?, args),
        Command::Healthcheck(args) => healthcheck(&load_config(cli.config.as_ref())?, args),
        Command::Clip(cmd) => clip::clip_cli(&load_config(cli.config.as_ref())?.vlm.clip_dir, cmd),
        Command::Emulate(EmulateCommand::Mycobot(args)) => emulate::run_emulator_cli(args),
        Command::Mqtt(MqttCommand::Remove) => mqtt_remove(load_config(cli.config.as_ref())?),
        Command::Chat(ChatCommand::Discord(DiscordCommand::Register)) => {
            discord_register(load_config(cli.config.as_ref())?)
        }
    }
}

fn discord_register(cfg: Config) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("starting the runtime")?;
    let names = rt.block_on(crate::integrations::chat::discord::register(&cfg.integrations().chat))?;
    println!("registered {} commands: /{}", names.len(), names.join(", /"));
    Ok(())
}

fn mqtt_remove(cfg: Config) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("starting the runtime")?;
    let topics = rt.block_on(crate::integrations::mqtt::remove(&cfg.mqtt))?;
    println!("cleared {} retained topics of node {}:", topics.len(), cfg.mqtt.node());
    for t in topics {
        println!("  {t}");
    }
    Ok(())
}

fn serve(mut cfg: Config, args: ServeArgs) -> Result<()> {
    if let Some(b) = args.bind {
        cfg.server.bind = b;
        cfg.validate()?;
    }
    // Refuse an unsafe address before anything starts moving.
    crate::api::checked_bind(&cfg.server)?;
    let parts = crate::service::build_parts(&cfg).context("setting up the daemon")?;
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting the runtime")?;
    rt.block_on(async move {
        let daemon = crate::daemon::Daemon::start(cfg, parts).await?;
        println!(
            "gaze is listening on {}  (API: {}/api/v1, OpenAPI: {}/api/v1/openapi.json)",
            daemon.url(),
            daemon.url(),
            daemon.url()
        );
        crate::daemon::termination().await;
        tracing::info!("stopping: motion, streams, brain");
        daemon.stop().await?;
        anyhow::Ok(())
    })?;
    Ok(())
}

/// The URL `gaze healthcheck` asks when none is given: the configured bind address, with a
/// wildcard host replaced by loopback.
pub fn local_url(bind: &str) -> String {
    let (host, port) = bind.rsplit_once(':').unwrap_or((bind, "8080"));
    let host = match host {
        "0.0.0.0" | "" => "127.0.0.1",
        "[::]" => "[::1]",
        h => h,
    };
    format!("http://{host}:{port}")
}

fn healthcheck(cfg: &Config, args: HealthcheckArgs) -> Result<()> {
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        bail!("--timeout must be a positive number of seconds");
    }
    let url = args.url.unwrap_or_else(|| local_url(&cfg.server.bind));
    let client = crate::api::client::Client::new(
        &url,
        cfg.server.token.clone(),
        std::time::Duration::from_secs_f64(args.timeout),
    );
    let h = client.get_json("/api/v1/healthz")?;
    println!(
        "{url}: {} (arm {}, camera {}, model {})",
        h["status"].as_str().unwrap_or("?"),
        if h["arm_online"] == true { "online" } else { "offline" },
        if h["camera_online"] == true { "online" } else { "offline" },
        h["model"].as_str().unwrap_or("none yet")
    );
    Ok(())
}

fn look(args: LookArgs) -> Result<()> {
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        bail!("--timeout must be a positive number of seconds");
    }
    let client =
        crate::api::client::Client::new(&args.url, args.token, std::time::Duration::from_secs_f64(args.timeout));
    let r = client.look(&args.instruction)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", render_look(&r, &args.instruction));
    }
    if let Some(url) = r["snapshot_url"].as_str() {
        let jpeg = client.get_bytes(url)?;
        std::fs::write(&args.output, jpeg).with_context(|| format!("writing {}", args.output.display()))?;
        println!("snapshot saved to {}", args.output.display());
    }
    Ok(())
}

/// What `gaze look` prints for each kind of reply `POST /look` gives: a look the VLM
/// judged, a view the instruction layer resolved (a preset, a relative move, back: what
/// was done), a preset saved, a watch started.
pub fn render_look(r: &serde_json::Value, asked: &str) -> String {
    let f = |v: &serde_json::Value| v.as_f64().map(|x| format!("{x:.2}")).unwrap_or_else(|| "?".into());
    let joints =
        r["joints"]["commanded"].as_array().map(|a| a.iter().map(f).collect::<Vec<_>>().join(", ")).unwrap_or_default();
    let instruction = r["instruction"].as_str().unwrap_or(asked);
    match r["resolved_as"].as_str() {
        Some("save_preset") => {
            let p = &r["preset"];
            let joints =
                p["commanded"].as_array().map(|a| a.iter().map(f).collect::<Vec<_>>().join(", ")).unwrap_or_default();
            format!(
                "saved this view as preset \"{}\"{} at joints [{joints}]°; say its name to come back to it\n",
                p["name"].as_str().unwrap_or("?"),
                if r["replaced"] == true { " (it replaces the old one)" } else { "" }
            )
        }
        Some("watch") => {
            let w = &r["watch"];
            format!(
                "watching (watch {}): every {} s, whether the view shows \"{}\"; GET /api/v1/watches follows it\n",
                w["id"],
                w["every_s"],
                w["condition"].as_str().unwrap_or("?")
            )
        }
        Some("memory") => match r["last_seen"].as_object() {
            Some(m) => format!(
                "last saw \"{}\" at {} ({} s ago), joints [{}]°, confidence {}; POST /api/v1/memory/{}/go goes there\n",
                r["query"].as_str().unwrap_or(asked),
                m["at"].as_str().unwrap_or("?"),
                f(&m["age_s"]),
                m["joints"]["commanded"]
                    .as_array()
                    .map(|a| a.iter().map(f).collect::<Vec<_>>().join(", "))
                    .unwrap_or_default(),
                f(&m["confidence"]),
                m["id"]
            ),
            None => format!("not seen in the {} frames remembered\n", r["remembered"]),
        },
        Some(kind @ ("preset" | "relative" | "back")) => format!(
            "\"{instruction}\" ({kind}): {}\njoints [{joints}]°, took {} ms\n",
            r["action"].as_str().unwrap_or("done"),
            f(&r["timings"]["total_ms"])
        ),
        _ => {
            let attempts = r["attempts"].as_array().map(Vec::len).unwrap_or(0);
            let t = &r["timings"];
            // The search's line, as the chat bots caption it, when the attempts missed.
            let searched = match &r["search"] {
                serde_json::Value::Object(s) => {
                    let n = |k: &str| s.get(k).map_or("?".into(), |v| v.to_string());
                    let found = s.get("found_at").is_some_and(|v| !v.is_null());
                    format!(
                        "searched the room: {}{}, {} s\n",
                        if found {
                            format!("found at view {} of {}", n("views"), n("planned"))
                        } else {
                            format!("not found in {} of {} view(s)", n("views"), n("planned"))
                        },
                        match s.get("from_memory").and_then(serde_json::Value::as_u64) {
                            Some(m) if m > 0 => format!(" ({m} where the memory last saw it)"),
                            _ => String::new(),
                        },
                        s.get("seconds").map_or("?".into(), f)
                    )
                }
                _ => String::new(),
            };
            format!(
                "looking at \"{instruction}\": joints [{joints}]°\n{} (confidence {}, {attempts} view(s) tried)\n{searched}\
                 predicted score {} ± {}, model {}, p {}\n\
                 took {} ms (text {} ms, optimization {} ms, motion {} ms, capture {} ms)\n",
                if r["found"] == true { "found it" } else { "not found: the best view seen is shown" },
                f(&r["confidence"]),
                f(&r["predicted"]["score"]),
                f(&r["predicted"]["sigma"]),
                r["model"].as_str().unwrap_or("?"),
                r["pb"],
                f(&t["total_ms"]),
                f(&t["text_embedding_ms"]),
                f(&t["optimization_ms"]),
                f(&t["motion_ms"]),
                f(&t["capture_ms"])
            )
        }
    }
}

fn doctor(cfg: Config, args: DoctorArgs) -> Result<()> {
    let checks = doctor::run_with(&cfg, &doctor::DoctorOptions { url: args.url });
    for c in &checks {
        let mark = match (c.ok, c.warn) {
            (false, _) => "FAIL",
            (true, true) => "WARN",
            (true, false) => "ok  ",
        };
        println!("{mark} {:<22} {}", c.what, c.detail);
    }
    let failed = checks.iter().filter(|c| !c.ok).count();
    if failed > 0 {
        bail!("{failed} check(s) failed");
    }
    println!("everything the configuration needs is in place");
    Ok(())
}

fn sim_render(mut cfg: Config, args: RenderArgs) -> Result<()> {
    if let Some(s) = args.scene {
        cfg.sim.scene = s;
    }
    if let Some(e) = args.env {
        cfg.sim.env = e;
    }
    if let Some(b) = args.body {
        cfg.sim.body = b;
    }
    let u: [f64; 4] = args.joints.as_slice().try_into().context("--joints needs four angles")?;
    let target = cfg.arm.limits.target(&u)?;
    cfg.sim.start_angles = *target.angles();
    let clock = Arc::new(ManualClock::new());
    let mut world = SimWorld::new(&cfg.sim, clock.clone())?;
    // Let the arm settle (and ring down) at the pose before the picture is taken.
    clock.advance(2.0);
    let r = world.render();
    r.image.save(&args.output).with_context(|| format!("writing {}", args.output.display()))?;
    let actual = world.joints.actual();
    let cmd = world.commanded_camera_pose();
    let act = world.actual_camera_pose();
    let angle = cmd.forward.angle(&act.forward).to_degrees();
    println!(
        "scene {} env {} body {}: wrote {} ({}×{})",
        world.scene.spec.name,
        world.env.env,
        world.body,
        args.output.display(),
        r.image.width(),
        r.image.height()
    );
    println!(
        "commanded joints {:?}°, actual {:?}° (camera axis {:.2}° off the rigid-arm axis)",
        u,
        actual[..4].iter().map(|a| (a * 100.0).round() / 100.0).collect::<Vec<_>>(),
        angle
    );
    let names = world.object_names();
    let view = crate::camera::SimView {
        width: r.image.width(),
        height: r.image.height(),
        ids: r.ids.clone(),
        objects: names.clone(),
        light: world.env.light,
        person: world.env.person,
        sight_mm: world.sight_distances(),
    };
    let mut shares = view.shares();
    shares.sort_by(|a, b| b.1.total_cmp(&a.1));
    if shares.is_empty() {
        println!("no object is visible");
    }
    for (name, share) in shares {
        println!("  visible: {name:<14} {:5.1}% of the image", share * 100.0);
    }
    if let Some(p) = args.ids {
        let palette = |id: u16| -> [u8; 3] {
            if id == 0 {
                return [0, 0, 0];
            }
            let h = (id as u32).wrapping_mul(2654435761);
            [(h >> 24) as u8 | 64, (h >> 16) as u8 | 64, (h >> 8) as u8 | 64]
        };
        let img = image::RgbImage::from_fn(r.image.width(), r.image.height(), |x, y| {
            image::Rgb(palette(r.ids[(y * r.image.width() + x) as usize]))
        });
        img.save(&p).with_context(|| format!("writing {}", p.display()))?;
    }
    if r.image.width() == 0 {
        bail!("empty image");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::render_look;
    use serde_json::json;

    #[test]
    fn gaze_look_prints_each_kind_of_reply_as_what_it_is() {
        let saved = json!({ "resolved_as": "save_preset", "replaced": false,
            "preset": { "name": "desk", "commanded": [1.0, 2.0, 3.0, 4.0] } });
        let t = render_look(&saved, "save this view as desk");
        assert!(
            t.contains("preset \"desk\"") && t.contains("1.00, 2.00, 3.00, 4.00") && !t.contains("confidence"),
            "{t}"
        );
        let watch = json!({ "resolved_as": "watch", "watch": { "id": 3, "every_s": 5.0, "condition": "someone is at the desk" } });
        let t = render_look(&watch, "tell me when someone is at the desk");
        assert!(t.contains("watch 3") && t.contains("someone is at the desk") && !t.contains("joints"), "{t}");
        let moved = json!({ "resolved_as": "relative", "instruction": "a little more to the left",
            "action": "turned the view 5° left; joint 1 stopped at its limit",
            "joints": { "commanded": [90.0, 0.0, 0.0, 0.0] }, "timings": { "total_ms": 812.0 } });
        let t = render_look(&moved, "a little more to the left");
        assert!(t.contains("joint 1 stopped at its limit") && t.contains("(relative)") && !t.contains("score"), "{t}");
        let look = json!({ "resolved_as": "vlm", "instruction": "find the mug", "found": true, "confidence": 0.91,
            "attempts": [{}, {}], "joints": { "commanded": [1.0, 2.0, 3.0, 4.0] },
            "predicted": { "score": 0.3, "sigma": 0.05 }, "model": "m", "pb": [0.1, 0.2],
            "timings": { "total_ms": 1000.0 } });
        let t = render_look(&look, "find the mug");
        assert!(t.contains("found it (confidence 0.91, 2 view(s) tried)") && t.contains("model m"), "{t}");
        assert!(!t.contains("searched"), "{t}");
        let mut searched = look.clone();
        searched["search"] =
            json!({ "views": 2, "planned": 45, "from_memory": 1, "found_at": 4, "ended": "found", "seconds": 5.2 });
        let t = render_look(&searched, "find the mug");
        assert!(t.contains("searched the room: found at view 2 of 45 (1 where the memory last saw it)"), "{t}");
        searched["search"] = json!({ "views": 45, "planned": 45, "from_memory": 0, "found_at": null, "ended": "covered", "seconds": 120.0 });
        assert!(render_look(&searched, "find the mug").contains("searched the room: not found in 45 of 45 view(s)"));
    }
}
