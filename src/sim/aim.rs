//! Aiming by kinematics: the joint angles (within the limits) whose rigid-arm camera
//! axis passes closest to a point. Used by tests and by the experiments as the
//! "perfect knowledge" reference; the learner never sees it.

use nalgebra::Point3;

use crate::arm::JointLimits;
use crate::kinematics::ArmModel;

/// Joints 1–4 (deg) that point the camera of `model` at `target`, and the remaining
/// line-of-sight distance (mm). Coarse grid, then a shrinking pattern search.
pub fn aim_at(model: &ArmModel, limits: &JointLimits, target: &Point3<f64>) -> ([f64; 4], f64) {
    let hold = limits.hold;
    let cost = |u: &[f64; 4]| {
        let q = [u[0], u[1], u[2], u[3], hold[0], hold[1]].map(f64::to_radians);
        model.camera(&q).line_of_sight_distance(target)
    };
    let r = &limits.working;
    let mut best = ([0.0; 4], f64::INFINITY);
    let steps = [24usize, 9, 4, 4];
    let at = |j: usize, i: usize| r[j].min + r[j].span() * i as f64 / (steps[j] - 1) as f64;
    for a in 0..steps[0] {
        for b in 0..steps[1] {
            for c in 0..steps[2] {
                for d in 0..steps[3] {
                    let u = [at(0, a), at(1, b), at(2, c), at(3, d)];
                    let e = cost(&u);
                    if e < best.1 {
                        best = (u, e);
                    }
                }
            }
        }
    }
    let mut step: [f64; 4] = std::array::from_fn(|j| r[j].span() / steps[j] as f64);
    while step.iter().any(|s| *s > 1e-3) {
        let mut improved = false;
        for j in 0..4 {
            for sign in [-1.0, 1.0] {
                let mut u = best.0;
                u[j] = (u[j] + sign * step[j]).clamp(r[j].min, r[j].max);
                let e = cost(&u);
                if e < best.1 {
                    best = (u, e);
                    improved = true;
                }
            }
        }
        if !improved {
            step.iter_mut().for_each(|s| *s *= 0.5);
        }
    }
    best
}
