//! The simulated arm's joints: how a cheap, flexible arm's real joint angles differ from
//! the commanded ones.
//!
//! Per joint, in order from motor to link:
//! 1. **Servo position loop.** The servo drives its own encoder reading ("motor" angle)
//!    toward the target at the commanded speed; this is what `get_angles` reports, plus
//!    encoder noise and the firmware's 0.01° resolution.
//! 2. **Backlash.** Between the servo horn and the link there is play of a few tenths of a
//!    degree. Under a gravity load the link rests against the loaded side of the play;
//!    when the load is small it stays where the motor last dragged it, so it depends on
//!    the direction of approach (a play operator).
//! 3. **Compliance.** Plastic gears, horns and links bend under the gravity torque τ: the
//!    static sag is `compliance × τ`, toward where gravity pulls (−τ, since τ is the torque
//!    that holds the arm up).
//! 4. **Link dynamics.** The link follows that equilibrium as a lightly damped oscillator
//!    (a few hertz), so it lags during motion and wobbles after a stop.
//! 5. **Jitter.** A small Ornstein–Uhlenbeck wander while holding, from servo hunting.
//!
//! The defaults are physical estimates, fixed here once (experiments must not tune them):
//! - compliance: hobby-grade serial-bus servos with plastic gears hold roughly
//!   0.2–0.3 N·m per degree; with horn and link flex, 4°/(N·m) for joints 2–3 and
//!   6°/(N·m) for the smaller wrist servo (joint 4). Joint 1 is vertical and carries no
//!   gravity torque. At J2 = 45° the arm carries ≈ 0.7 N·m there, so it sags ≈ 3°.
//! - backlash: 0.5–1.0° of play, typical of such servos' gear trains.
//! - jitter: 0.1–0.2° standard deviation, 0.3 s correlation time.
//! - link dynamics: 4 Hz natural frequency, damping ratio 0.2 (a long plastic arm
//!   with a webcam visibly rings for about a second after a fast stop).
//! - top speed: 120°/s at speed 100 (the 280's joints manage roughly this unloaded).

// Per-joint loops index several parallel arrays; indices read clearer than zips here.
#![allow(clippy::needless_range_loop)]

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::kinematics::ArmModel;

/// Integration step, seconds. Fixed so that a run is reproducible whatever the caller's
/// timing.
pub const STEP_S: f64 = 0.002;

/// Parameters of the joint model (see the module docs for their reasoning).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JointPhysics {
    /// Joint speed at speed setting 100, deg/s.
    pub top_speed_deg_s: f64,
    /// Static sag per N·m of gravity torque, deg/(N·m), joints 1–6.
    pub compliance_deg_per_nm: [f64; 6],
    /// Width of the play between servo and link, deg.
    pub backlash_deg: [f64; 6],
    /// Gravity torque above which the link rests against the loaded side of the play, N·m.
    pub backlash_load_nm: f64,
    /// Stationary standard deviation of the holding jitter, deg.
    pub jitter_deg: [f64; 6],
    /// Correlation time of the jitter, s.
    pub jitter_tau_s: f64,
    /// Natural frequency of the link oscillation, Hz.
    pub natural_freq_hz: f64,
    /// Damping ratio of the link oscillation.
    pub damping_ratio: f64,
    /// Standard deviation of the encoder reading, deg.
    pub encoder_noise_deg: f64,
}

impl Default for JointPhysics {
    fn default() -> Self {
        JointPhysics {
            top_speed_deg_s: 120.0,
            compliance_deg_per_nm: [0.0, 4.0, 4.0, 6.0, 6.0, 6.0],
            backlash_deg: [0.5, 0.8, 0.8, 1.0, 1.0, 1.0],
            backlash_load_nm: 0.02,
            jitter_deg: [0.1, 0.15, 0.15, 0.2, 0.2, 0.2],
            jitter_tau_s: 0.3,
            natural_freq_hz: 4.0,
            damping_ratio: 0.2,
            encoder_noise_deg: 0.05,
        }
    }
}

impl JointPhysics {
    /// Checks that the parameters are physically meaningful.
    pub fn validate(&self) -> Result<(), String> {
        let nonneg = |name: &str, v: &[f64]| {
            if v.iter().all(|x| x.is_finite() && *x >= 0.0) {
                Ok(())
            } else {
                Err(format!("sim physics: {name} must be finite and ≥ 0"))
            }
        };
        nonneg("compliance_deg_per_nm", &self.compliance_deg_per_nm)?;
        nonneg("backlash_deg", &self.backlash_deg)?;
        nonneg("jitter_deg", &self.jitter_deg)?;
        nonneg("backlash_load_nm, encoder_noise_deg", &[self.backlash_load_nm, self.encoder_noise_deg])?;
        let pos = [self.top_speed_deg_s, self.jitter_tau_s, self.natural_freq_hz, self.damping_ratio];
        if !pos.iter().all(|x| x.is_finite() && *x > 0.0) {
            return Err("sim physics: top_speed_deg_s, jitter_tau_s, natural_freq_hz, damping_ratio must be > 0".into());
        }
        if self.natural_freq_hz * std::f64::consts::TAU * STEP_S > 0.5 {
            return Err(format!(
                "sim physics: natural_freq_hz {} is too high for the {STEP_S} s step",
                self.natural_freq_hz
            ));
        }
        Ok(())
    }
}

/// The state of the six simulated joints.
#[derive(Debug, Clone)]
pub struct JointState {
    /// Last commanded target, deg.
    pub target: [f64; 6],
    /// Speed of the current motion, deg/s.
    pub speed: f64,
    /// Servo (encoder) angle, deg.
    pub motor: [f64; 6],
    /// Link side of the play, relative to the motor, deg (within ±backlash/2).
    pub play: [f64; 6],
    /// Link angle and rate (the oscillator), deg and deg/s.
    pub link: [f64; 6],
    pub link_rate: [f64; 6],
    /// Jitter offset, deg.
    pub jitter: [f64; 6],
    pub powered: bool,
    /// Simulation time, s.
    pub time: f64,
}

impl JointState {
    /// The arm at rest at `angles`, settled under gravity.
    pub fn at_rest(angles: [f64; 6], model: &ArmModel, phys: &JointPhysics) -> JointState {
        let mut s = JointState {
            target: angles,
            speed: 0.0,
            motor: angles,
            play: [0.0; 6],
            link: angles,
            link_rate: [0.0; 6],
            jitter: [0.0; 6],
            powered: true,
            time: 0.0,
        };
        s.link = s.equilibrium(model, phys);
        s
    }

    /// Whether the servos are still driving toward the target (what the firmware reports).
    pub fn is_moving(&self) -> bool {
        self.powered && self.motor.iter().zip(&self.target).any(|(m, t)| (m - t).abs() > 1e-9)
    }

    /// The actual joint angles the link takes (what the camera's pose follows), deg.
    pub fn actual(&self) -> [f64; 6] {
        std::array::from_fn(|j| self.link[j] + self.jitter[j])
    }

    /// Where the links would rest for the present motor angles: motor + play − C·τ,
    /// solved by fixed-point iteration because τ depends on the sagged pose.
    fn equilibrium(&self, model: &ArmModel, phys: &JointPhysics) -> [f64; 6] {
        let base: [f64; 6] = std::array::from_fn(|j| self.motor[j] + self.play[j]);
        let mut q = base;
        for _ in 0..4 {
            let tau = model.gravity_torques6(&q.map(f64::to_radians));
            q = std::array::from_fn(|j| base[j] - phys.compliance_deg_per_nm[j] * tau[j]);
        }
        q
    }

    /// Advances the simulation by one fixed step.
    pub fn step(&mut self, model: &ArmModel, phys: &JointPhysics, rng: &mut ChaCha8Rng) {
        let dt = STEP_S;
        // Link side of the play before the motor moves (absolute angle).
        let gear: [f64; 6] = std::array::from_fn(|j| self.motor[j] + self.play[j]);
        if self.powered {
            let max = self.speed * dt;
            for j in 0..6 {
                let d = self.target[j] - self.motor[j];
                self.motor[j] += d.clamp(-max, max);
            }
        }
        // Backlash: the loaded side under a gravity load, else a play operator (the link
        // side stays put until the motor drags it from one end of the play).
        let tau = model.gravity_torques6(&self.link.map(f64::to_radians));
        for j in 0..6 {
            let half = phys.backlash_deg[j] / 2.0;
            self.play[j] = if tau[j].abs() > phys.backlash_load_nm {
                -half * tau[j].signum()
            } else {
                (gear[j] - self.motor[j]).clamp(-half, half)
            };
        }
        let eq = self.equilibrium(model, phys);
        let w = std::f64::consts::TAU * phys.natural_freq_hz;
        for j in 0..6 {
            let acc = w * w * (eq[j] - self.link[j]) - 2.0 * phys.damping_ratio * w * self.link_rate[j];
            self.link_rate[j] += acc * dt;
            self.link[j] += self.link_rate[j] * dt;
        }
        // Ornstein–Uhlenbeck jitter with stationary std σ and correlation time T.
        let a = (-dt / phys.jitter_tau_s).exp();
        let b = (1.0 - a * a).sqrt();
        for j in 0..6 {
            let n: f64 = rng.sample(StandardNormal);
            self.jitter[j] = a * self.jitter[j] + b * phys.jitter_deg[j] * n;
        }
        self.time += dt;
    }

    /// What the encoders report: motor angles with noise, at 0.01° resolution.
    pub fn measured(&self, phys: &JointPhysics, rng: &mut ChaCha8Rng) -> [f64; 6] {
        std::array::from_fn(|j| {
            let n: f64 = rng.sample(StandardNormal);
            ((self.motor[j] + phys.encoder_noise_deg * n) * 100.0).round() / 100.0
        })
    }
}
