//! The simulator: a MyCobot-280-shaped arm that sags, rings and jitters like the real
//! one (`physics`), rooms with real-looking objects (`scene`), and a renderer that shows
//! what the camera at the arm's actual pose sees (`render`). [`SimWorld`] ties them
//! together; [`crate::sim::arm::SimArm`] and [`crate::sim::camera::SimCamera`] are its
//! two faces behind the same traits as the real hardware.

pub mod aim;
pub mod arm;
pub mod camera;
pub mod clock;
pub mod physics;
pub mod render;
pub mod scene;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use nalgebra::Point3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::arm::JointLimits;
use crate::kinematics::{ArmModel, CameraMount, CameraPose, MassModel};
use clock::Clock;
use physics::{JointPhysics, JointState};
use render::{Intrinsics, Rendered, Renderer};
use scene::{EnvState, Scene, SceneError};

/// A body state: how the camera is mounted and what the arm carries.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BodyState {
    /// Camera mount pitch, degrees (B0 = 0, B1 = 30 in the paper).
    pub mount_pitch_deg: f64,
    /// Extra payload at the camera, kg.
    #[serde(default)]
    pub payload_kg: f64,
}

/// The paper's body states: B0 (camera at 0°) and B1 (camera at 30°).
pub fn default_bodies() -> BTreeMap<String, BodyState> {
    BTreeMap::from([
        ("B0".to_string(), BodyState { mount_pitch_deg: 0.0, payload_kg: 0.0 }),
        ("B1".to_string(), BodyState { mount_pitch_deg: 30.0, payload_kg: 0.0 }),
    ])
}

/// Simulator configuration (`[sim]` in the config file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Scene name (a file `<scenes_dir>/<name>.toml`) or a path to a scene file.
    pub scene: String,
    pub scenes_dir: PathBuf,
    /// Environment state of the scene.
    pub env: String,
    /// Body state, a key of `bodies`.
    pub body: String,
    pub bodies: BTreeMap<String, BodyState>,
    pub physics: JointPhysics,
    pub masses: MassModel,
    /// Camera offset on the flange, mm (the pitch comes from the body state).
    pub camera_offset_mm: [f64; 3],
    pub camera: Intrinsics,
    /// Seed of the jitter, encoder and sensor noise.
    pub seed: u64,
    /// Joint angles the arm starts at, degrees.
    pub start_angles: [f64; 6],
    /// Environment states the first start's bootstrap records; empty (the default): every
    /// state of the scene but those marked `bootstrap = false`.
    pub bootstrap_envs: Vec<String>,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            scene: "basic".into(),
            scenes_dir: PathBuf::from("config/scenes"),
            env: "E0".into(),
            body: "B0".into(),
            bodies: default_bodies(),
            physics: JointPhysics::default(),
            masses: MassModel::default(),
            camera_offset_mm: CameraMount::default().offset_mm,
            camera: Intrinsics::default(),
            seed: 1,
            start_angles: [0.0; 6],
            bootstrap_envs: vec![],
        }
    }
}

/// Errors setting up the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error("unknown body state '{0}'; configured: {1}")]
    UnknownBody(String, String),
    #[error("invalid simulator configuration: {0}")]
    Config(String),
}

impl SimConfig {
    /// The body state named by `body`.
    pub fn body_state(&self, body: &str) -> Result<BodyState, SimError> {
        self.bodies.get(body).copied().ok_or_else(|| {
            SimError::UnknownBody(body.into(), self.bodies.keys().cloned().collect::<Vec<_>>().join(", "))
        })
    }

    pub fn validate(&self) -> Result<(), SimError> {
        self.physics.validate().map_err(SimError::Config)?;
        self.camera.validate().map_err(SimError::Config)?;
        self.body_state(&self.body)?;
        for (name, b) in &self.bodies {
            if !(b.mount_pitch_deg.is_finite() && b.mount_pitch_deg.abs() <= 90.0) {
                return Err(SimError::Config(format!("body {name}: mount_pitch_deg must be within [−90, 90]")));
            }
            if !(b.payload_kg.is_finite() && (0.0..=0.5).contains(&b.payload_kg)) {
                return Err(SimError::Config(format!(
                    "body {name}: payload_kg must be within [0, 0.5] (the 280's payload is 250 g)"
                )));
            }
        }
        Ok(())
    }
}

/// The simulated world: arm joints, scene state and renderer, advanced lazily to the
/// clock's time in fixed steps.
pub struct SimWorld {
    pub model: ArmModel,
    pub physics: JointPhysics,
    pub joints: JointState,
    pub scene: Arc<Scene>,
    pub env: EnvState,
    pub body: String,
    renderer: Renderer,
    clock: Arc<dyn Clock>,
    rng: ChaCha8Rng,
    object_names: Arc<Vec<String>>,
    frames: u64,
    seed: u64,
}

/// A world shared by the simulated arm and camera.
pub type SharedWorld = Arc<Mutex<SimWorld>>;

impl SimWorld {
    /// Builds a world from the configuration.
    pub fn new(cfg: &SimConfig, clock: Arc<dyn Clock>) -> Result<SimWorld, SimError> {
        cfg.validate()?;
        let scene = Arc::new(Scene::open(&cfg.scene, &cfg.scenes_dir)?);
        let body = cfg.body_state(&cfg.body)?;
        let mut masses = cfg.masses.clone();
        masses.payload_kg = body.payload_kg;
        let model = ArmModel {
            dh: crate::kinematics::mycobot_280_dh(),
            masses,
            mount: CameraMount { offset_mm: cfg.camera_offset_mm, pitch_deg: body.mount_pitch_deg },
        };
        let env = scene.env(&cfg.env)?;
        let mut joints = JointState::at_rest(cfg.start_angles, &model, &cfg.physics);
        joints.time = clock.now();
        Ok(SimWorld {
            object_names: Arc::new(scene.object_names()),
            model,
            physics: cfg.physics.clone(),
            joints,
            scene,
            env,
            body: cfg.body.clone(),
            renderer: Renderer::new(cfg.camera),
            clock,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            frames: 0,
            seed: cfg.seed,
        })
    }

    /// Wraps the world for sharing between the simulated arm and camera.
    pub fn shared(self) -> SharedWorld {
        Arc::new(Mutex::new(self))
    }

    /// Integrates the joints up to the clock's present time.
    pub fn sync(&mut self) {
        let now = self.clock.now();
        // A long pause (a stalled test, a laptop sleeping) should not cost minutes of
        // integration: beyond 10 s the arm is settled anyway.
        if now - self.joints.time > 10.0 {
            self.joints.time = now - 10.0;
        }
        while self.joints.time + physics::STEP_S <= now {
            self.joints.step(&self.model, &self.physics, &mut self.rng);
        }
    }

    /// Switches the environment state (the room changes; the arm stays where it is).
    pub fn set_env(&mut self, env: &str) -> Result<(), SceneError> {
        self.env = self.scene.env(env)?;
        Ok(())
    }

    /// Switches the body state (remounts the camera, changes the payload).
    pub fn set_body(&mut self, name: &str, body: BodyState) {
        self.model.mount.pitch_deg = body.mount_pitch_deg;
        self.model.masses.payload_kg = body.payload_kg;
        self.body = name.to_string();
    }

    /// The camera's pose at the arm's actual (deflected, jittering) joint angles.
    pub fn actual_camera_pose(&self) -> CameraPose {
        self.model.camera(&self.joints.actual().map(f64::to_radians))
    }

    /// The camera's pose if the arm were rigid and exactly at the commanded target.
    pub fn commanded_camera_pose(&self) -> CameraPose {
        self.model.camera(&self.joints.target.map(f64::to_radians))
    }

    /// Renders the view from the actual camera pose.
    pub fn render(&mut self) -> Rendered {
        self.sync();
        let pose = self.actual_camera_pose();
        self.frames += 1;
        let seed = self.seed.wrapping_mul(1_000_003).wrapping_add(self.frames);
        self.renderer.render(&self.scene, &self.env, &pose, seed)
    }

    /// Encoder reading of all six joints.
    pub fn measured_angles(&mut self) -> [f64; 6] {
        self.sync();
        self.joints.measured(&self.physics, &mut self.rng)
    }

    /// Canonical object names, indexed like the renderer's ids − 1.
    pub fn object_names(&self) -> Arc<Vec<String>> {
        self.object_names.clone()
    }

    /// Where the named object's centre is in the present environment state, mm.
    pub fn object_center(&self, name: &str) -> Option<Point3<f64>> {
        self.env.objects.iter().find(|o| self.scene.spec.objects[o.index].name == name).map(|o| o.center)
    }

    /// Distance (mm) from each object's centre to the actual camera's line of sight, now.
    pub fn sight_distances(&mut self) -> Vec<(String, f64)> {
        self.sync();
        let pose = self.actual_camera_pose();
        self.env
            .objects
            .iter()
            .map(|o| (self.scene.spec.objects[o.index].name.clone(), pose.line_of_sight_distance(&o.center)))
            .collect()
    }

    /// The present simulation time, s.
    pub fn now(&self) -> f64 {
        self.clock.now()
    }
}

/// Joint limits used by the simulator unless the configuration says otherwise.
pub fn default_limits() -> JointLimits {
    JointLimits::default()
}
