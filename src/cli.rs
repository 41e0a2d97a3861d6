//! The `gaze` command line.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};

use crate::config::Config;
use crate::sim::clock::ManualClock;
use crate::sim::SimWorld;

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
    /// Firmware emulators, for trying the drivers without hardware.
    #[command(subcommand)]
    Emulate(EmulateCommand),
}

#[derive(Debug, Subcommand)]
pub enum EmulateCommand {
    /// Emulates a MyCobot 280's firmware on a pseudo-terminal and prints its device path.
    Mycobot(crate::arm::mycobot::EmulateArgs),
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
        Command::Emulate(EmulateCommand::Mycobot(args)) => crate::arm::mycobot::run_emulator_cli(args),
    }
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
