//! A synthetic sensor model for tests and benchmarks: `s = f(u, c)` with a hidden
//! condition `c` per trial (standing in for a camera-mount angle or a scene change), so a
//! PB model must learn one p per condition to fit it.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::arm::JointLimits;
use crate::store::{Dataset, Sample, Trial};

/// The fixed function; the same `n_v` gives the same function in every process.
#[derive(Debug, Clone)]
pub struct SyntheticWorld {
    n_v: usize,
    a: Vec<[f32; 4]>,
    b: Vec<f32>,
    phase: Vec<f32>,
    limits: JointLimits,
    /// Standard deviation of the noise added to v (before L2 normalization).
    pub noise: f32,
}

impl SyntheticWorld {
    pub fn new(n_v: usize) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(0x5eed_0f0a_11aa);
        let a = (0..n_v).map(|_| [0; 4].map(|_: i32| rng.gen_range(-2.0f32..2.0))).collect();
        let b = (0..n_v).map(|_| rng.gen_range(-2.0f32..2.0)).collect();
        let phase = (0..n_v).map(|_| rng.gen_range(0.0f32..std::f32::consts::TAU)).collect();
        SyntheticWorld { n_v, a, b, phase, limits: JointLimits::default(), noise: 0.01 }
    }

    /// One sample at a random commanded u (within the default joint ranges) under
    /// condition `c`.
    pub fn sample(&self, c: f32, t: f64, rng: &mut impl Rng) -> Sample {
        let w = &self.limits.working;
        let u: [f32; 4] = [0, 1, 2, 3].map(|i| rng.gen_range(w[i].min..=w[i].max) as f32);
        self.sample_at(u, c, t, rng)
    }

    /// One sample at commanded `u` (degrees) under condition `c`.
    pub fn sample_at(&self, u: [f32; 4], c: f32, t: f64, rng: &mut impl Rng) -> Sample {
        let un = [u[0] / 165.0, u[1] / 45.0, (u[2] + 11.25) / 11.25, (u[3] + 11.25) / 11.25];
        let noise = Normal::new(0.0, self.noise.max(0.0) as f64).expect("valid std");
        let mut v: Vec<f32> = (0..self.n_v)
            .map(|d| {
                let arg: f32 =
                    self.a[d].iter().zip(&un).map(|(a, x)| a * x).sum::<f32>() + c * self.b[d] + self.phase[d];
                arg.sin() + noise.sample(rng) as f32
            })
            .collect();
        crate::vlm::l2_normalize(&mut v);
        let r = |deg: f32| deg.to_radians();
        let tau = [0.0, 0.3 * r(u[1]).cos() + 0.02 * c, 0.1 * r(u[1] + u[2]).cos(), 0.05 * r(u[1] + u[2] + u[3]).cos()];
        let joints = [u[0], u[1], u[2], u[3], 0.0, 0.0];
        Sample { t, u, joints, tau, v, meta: None }
    }

    /// A dataset with one trial per `(name, c)`, `n` samples each.
    pub fn dataset(&self, trials: &[(&str, f32)], n: usize, seed: u64) -> Dataset {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Dataset {
            n_v: self.n_v,
            trials: trials
                .iter()
                .map(|(name, c)| Trial {
                    name: name.to_string(),
                    labels: vec![format!("c={c}")],
                    samples: (0..n).map(|i| self.sample(*c, i as f64 * 0.1, &mut rng)).collect(),
                })
                .collect(),
        }
    }
}
