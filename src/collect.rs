//! Random-motion data collection in the simulator, as in the paper's experiments: joint
//! targets fed at random, samples taken at 10 Hz.
//!
//! The motion (a choice the paper leaves open, written down here): a new target, uniform
//! in the joint ranges, is sent once the arm has reached the last one and held it for a
//! random `hold_s`; samples are taken at `hz` while the arm holds a target, from
//! `settle_s` after it arrived (u is the commanded target, so a sample taken in transit
//! would pair u with a view from somewhere else on the way). A trial ends when it holds
//! `seconds × hz` samples: the paper's count (1000 for 100 s at 10 Hz), taken over more
//! simulated time than that, since the arm spends most of it moving.
//!
//! Used by `gaze eval` (the paper's experiments) and by the daemon's first start in the
//! simulator (`service::brain::bootstrap`, trials in a simulated copy of the room on a manual
//! clock): it sits below both, beside the store whose samples it makes.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use std::sync::atomic::{AtomicBool, Ordering};

use crate::arm::{Arm, JointLimits};
use crate::camera::Camera;
use crate::sim::arm::SimArm;
use crate::sim::camera::SimCamera;
use crate::sim::clock::ManualClock;
use crate::sim::SharedWorld;
use crate::store::Sample;
use crate::vlm::VisionLanguage;

/// Why a trial could not be collected.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    #[error(transparent)]
    Limit(#[from] crate::arm::LimitError),
    #[error(transparent)]
    Arm(#[from] crate::arm::ArmError),
    #[error(transparent)]
    Camera(#[from] crate::camera::CameraError),
    #[error(transparent)]
    Vlm(#[from] crate::vlm::VlmError),
    /// Stopped from outside (`collect_random_motion_until`'s flag) before the trial was full.
    #[error("stopped before the trial was recorded")]
    Stopped,
}

/// How to collect one trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollectConfig {
    pub seconds: f64,
    pub hz: f64,
    /// Motion speed, 1–100.
    pub speed: u8,
    /// Hold time at each target after settling, seconds (uniform in this range). Default
    /// 0.1–0.3 s: one to three samples per pose. Longer holds give the same number of
    /// samples from fewer poses (at 1–2 s, about 15 samples each and some 70 poses per 1000
    /// samples), and the model then memorizes poses instead of learning the room.
    pub hold_s: [f64; 2],
    /// Wait after the servos arrive before sampling, seconds (the links ring).
    pub settle_s: f64,
    pub seed: u64,
}

impl Default for CollectConfig {
    fn default() -> Self {
        CollectConfig { seconds: 100.0, hz: 10.0, speed: 80, hold_s: [0.1, 0.3], settle_s: 0.4, seed: 0 }
    }
}

/// A uniform random target of joints 1–4 within `limits`.
pub fn random_u(limits: &JointLimits, rng: &mut impl Rng) -> [f64; 4] {
    std::array::from_fn(|j| {
        let r = limits.working[j];
        rng.gen_range(r.min..=r.max)
    })
}

/// Runs random motion for `cfg.seconds` of simulated time and returns the samples.
pub fn collect_random_motion(
    world: &SharedWorld,
    clock: &ManualClock,
    vlm: &mut dyn VisionLanguage,
    limits: &JointLimits,
    cfg: &CollectConfig,
) -> Result<Vec<Sample>, CollectError> {
    collect_random_motion_until(world, clock, vlm, limits, cfg, &AtomicBool::new(false))
}

/// [`collect_random_motion`], ending with [`CollectError::Stopped`] as soon as `stop` turns
/// true (a daemon that stops during its first start's recording).
pub fn collect_random_motion_until(
    world: &SharedWorld,
    clock: &ManualClock,
    vlm: &mut dyn VisionLanguage,
    limits: &JointLimits,
    cfg: &CollectConfig,
    stop: &AtomicBool,
) -> Result<Vec<Sample>, CollectError> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut arm = SimArm::new(world.clone(), limits.clone());
    let mut cam = SimCamera::new(world.clone());
    let model = world.lock().expect("sim world poisoned").model.clone();
    let n = (cfg.seconds * cfg.hz).round() as usize;
    let dt = 1.0 / cfg.hz;
    let mut target = limits.target(&random_u(limits, &mut rng))?;
    arm.send_target(&target, cfg.speed)?;
    let mut arrived = f64::INFINITY;
    let mut hold = 0.0;
    let mut samples = Vec::with_capacity(n);
    let mut frames = Vec::with_capacity(EMBED_BATCH);
    // Bounded: even a stuck arm cannot keep this loop going for ever.
    let max_steps = n * 100 + 1000;
    for _ in 0..max_steps {
        if samples.len() >= n {
            break;
        }
        if stop.load(Ordering::Relaxed) {
            return Err(CollectError::Stopped);
        }
        clock.advance(dt);
        let now = world.lock().expect("sim world poisoned").now();
        if arm.is_moving()? {
            continue;
        }
        if arrived.is_infinite() {
            arrived = now;
            hold = rng.gen_range(cfg.hold_s[0]..=cfg.hold_s[1]);
        }
        if now >= arrived + cfg.settle_s + hold {
            target = limits.target(&random_u(limits, &mut rng))?;
            arm.send_target(&target, cfg.speed)?;
            arrived = f64::INFINITY;
            continue;
        }
        if now < arrived + cfg.settle_s {
            continue;
        }
        let measured = arm.read_angles()?;
        let tau = model.gravity_torques(&measured.map(f64::to_radians));
        let frame = cam.capture()?;
        let meta = {
            let w = world.lock().expect("sim world poisoned");
            let pose = w.actual_camera_pose();
            serde_json::json!({
                "scene": w.scene.spec.name, "env": w.env.env, "body": w.body,
                "camera_position_mm": [pose.position.x, pose.position.y, pose.position.z],
                "camera_forward": [pose.forward.x, pose.forward.y, pose.forward.z],
            })
        };
        samples.push(Sample {
            t: now,
            u: target.controlled().map(|x| x as f32),
            joints: measured.map(|x| x as f32),
            tau: tau.map(|x| x as f32),
            v: Vec::new(),
            meta: Some(meta),
        });
        frames.push(frame);
        if frames.len() == EMBED_BATCH {
            embed_pending(vlm, &mut frames, &mut samples)?;
        }
    }
    embed_pending(vlm, &mut frames, &mut samples)?;
    Ok(samples)
}

/// Frames are embedded in batches (CLIP prefers them) and then dropped.
const EMBED_BATCH: usize = 32;

fn embed_pending(
    vlm: &mut dyn VisionLanguage,
    frames: &mut Vec<crate::camera::Frame>,
    samples: &mut [Sample],
) -> Result<(), CollectError> {
    if frames.is_empty() {
        return Ok(());
    }
    let refs: Vec<&crate::camera::Frame> = frames.iter().collect();
    let vs = vlm.embed_images(&refs)?;
    let start = samples.len() - frames.len();
    for (s, v) in samples[start..].iter_mut().zip(vs) {
        s.v = v;
    }
    frames.clear();
    Ok(())
}
