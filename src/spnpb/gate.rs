//! How well a model explains samples it was not trained on: the figures continual
//! learning's gate compares (`service::brain::retrain`).
//!
//! Only the image embedding counts (what view control uses; the torques follow from the
//! joint angles whatever the room). Two figures:
//! - the **ranking error**: for each sample i, the share of the other samples j whose
//!   predicted view v̂_j is more like the view v_i actually seen (cosine) than v̂_i, the
//!   prediction at i's own joints. 0: the model knows what is seen where; 0.5: chance.
//!   Only the most distinctive third of the views are ranked (farthest from the set's mean
//!   view: the ones that show an object rather than the wall or the desk, which look
//!   alike from many poses and rank near chance for any model).
//!   This is what view control needs — choosing the joints whose predicted view matches —
//!   and it is not drowned by what no model predicts (the SPNPB's held-out squared error
//!   is about the samples' own variance: most of an embedding's variation between nearby
//!   poses is not predictable from the joints, the objects' directions are);
//! - the squared error of v̂, in the embedding's own units, summed over its dimensions
//!   (reported; comparable between models with different normalizations).

use super::{Spnpb, SpnpbError};
use crate::store::Sample;

/// Squared errors of the predicted mean v̂ over a set of samples.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Errors {
    /// Σ over samples and dimensions of (v − v̂)².
    pub sse: f64,
    /// Σ over samples and dimensions of (v − v̄)², v̄ the samples' own mean.
    pub sst: f64,
    pub n: usize,
    /// Σ over ranked samples of their ranking error, and how many were ranked.
    pub rank_sum: f64,
    pub ranked: usize,
    /// Each ranked sample's ranking error, in an order fixed by the views seen alone, so
    /// two models' errors on one set pair up sample by sample ([`paired_gain`]).
    pub ranks: Vec<f64>,
    /// Each ranked sample's pose (its commanded joints' bits): the samples of one pose are
    /// taken while the arm holds it, a fraction of a second apart, and are not
    /// independent; [`paired_gain`]'s standard error counts a pose once.
    pub poses: Vec<[u32; crate::store::N_U]>,
}

impl Errors {
    /// Mean squared error per sample (summed over dimensions).
    pub fn mse(&self) -> f64 {
        if self.n == 0 {
            f64::NAN
        } else {
            self.sse / self.n as f64
        }
    }

    /// Share of the samples' variance the predictions explain, 1 − SSE/SST.
    pub fn explained(&self) -> f64 {
        if self.n == 0 || self.sst <= 0.0 {
            f64::NAN
        } else {
            1.0 - self.sse / self.sst
        }
    }

    /// Mean ranking error (0 best, 0.5 chance).
    pub fn rank_error(&self) -> f64 {
        if self.ranked == 0 {
            f64::NAN
        } else {
            self.rank_sum / self.ranked as f64
        }
    }

    /// Both sets together (each set's SST about its own mean, its ranks among its own).
    pub fn add(&mut self, o: Errors) {
        self.sse += o.sse;
        self.sst += o.sst;
        self.n += o.n;
        self.rank_sum += o.rank_sum;
        self.ranked += o.ranked;
        self.ranks.extend(o.ranks);
        self.poses.extend(o.poses);
    }
}

/// The errors of `model` at PB `p` on `samples`.
pub fn errors_at(model: &Spnpb, samples: &[Sample], p: &[f32]) -> Result<Errors, SpnpbError> {
    if samples.is_empty() {
        return Ok(Errors::default());
    }
    let nv = model.n_v();
    let mut mean = vec![0f64; nv];
    for s in samples {
        for (m, x) in mean.iter_mut().zip(&s.v) {
            *m += f64::from(*x);
        }
    }
    mean.iter_mut().for_each(|m| *m /= samples.len() as f64);
    let mut e = Errors { n: samples.len(), ..Default::default() };
    let mut predicted: Vec<Vec<f32>> = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(512) {
        let u: Vec<[f32; crate::store::N_U]> = chunk.iter().map(|s| s.u).collect();
        for (s, pr) in chunk.iter().zip(model.predict(&u, p)?) {
            for ((x, y), m) in s.v.iter().zip(&pr.v).zip(&mean) {
                e.sse += f64::from(x - y).powi(2);
                e.sst += (f64::from(*x) - m).powi(2);
            }
            predicted.push(pr.v);
        }
    }
    let seen: Vec<&[f32]> = samples.iter().map(|s| s.v.as_slice()).collect();
    for (i, r) in ranking_indexed(&predicted, &seen) {
        e.ranks.push(r);
        e.poses.push(samples[i].u.map(f32::to_bits));
    }
    e.rank_sum = e.ranks.iter().sum();
    e.ranked = e.ranks.len();
    Ok(e)
}

/// Most samples ranked against each other (evenly spaced beyond: the cost is quadratic).
const MAX_RANKED: usize = 400;

/// The ranking errors of predictions `pred` against the views `seen` (see the module
/// docs): their sum and how many samples were ranked (none below 3 samples).
pub fn ranking(pred: &[Vec<f32>], seen: &[&[f32]]) -> (f64, usize) {
    let each = ranking_each(pred, seen);
    (each.iter().sum(), each.len())
}

/// How much lower `candidate`'s ranking error is than `active`'s on the same samples, and
/// the standard error of that gain from the samples' paired differences: `(gain, se)`.
/// The standard error is cluster-robust by pose (the samples of one pose are one cluster:
/// Var = Σ_pose (Σ_{i∈pose} (d_i − d̄))² / (n² · G/(G−1)) for G poses), so three samples at
/// one pose do not count as three independent measurements. `None` when the two were not
/// ranked on one set (different lengths) or on fewer than 2 poses.
pub fn paired_gain(active: &Errors, candidate: &Errors) -> Option<(f64, f64)> {
    let n = active.ranks.len();
    if n < 2 || candidate.ranks.len() != n {
        return None;
    }
    let d: Vec<f64> = active.ranks.iter().zip(&candidate.ranks).map(|(a, c)| a - c).collect();
    let mean = d.iter().sum::<f64>() / n as f64;
    // Without poses (sets made by hand), every sample is its own cluster.
    let key = |i: usize| active.poses.get(i).map_or([i as u32, u32::MAX, 0, 0], |p| *p);
    // Ordered, so that the sum's rounding is the same in every run.
    let mut sums: std::collections::BTreeMap<[u32; crate::store::N_U], f64> = std::collections::BTreeMap::new();
    for (i, x) in d.iter().enumerate() {
        *sums.entry(key(i)).or_default() += x - mean;
    }
    let g = sums.len();
    if g < 2 {
        return None;
    }
    let var = sums.values().map(|s| s * s).sum::<f64>() / (n as f64).powi(2) * (g as f64 / (g - 1) as f64);
    Some((mean, var.sqrt()))
}

/// Each ranked sample's ranking error (see [`ranking`]), the most distinctive view first.
pub fn ranking_each(pred: &[Vec<f32>], seen: &[&[f32]]) -> Vec<f64> {
    ranking_indexed(pred, seen).into_iter().map(|(_, r)| r).collect()
}

/// [`ranking_each`] with each ranked sample's index in `pred`/`seen`.
pub fn ranking_indexed(pred: &[Vec<f32>], seen: &[&[f32]]) -> Vec<(usize, f64)> {
    let n = pred.len().min(seen.len());
    if n < 3 {
        return vec![];
    }
    let pick: Vec<usize> =
        if n > MAX_RANKED { (0..MAX_RANKED).map(|k| k * n / MAX_RANKED).collect() } else { (0..n).collect() };
    let unit = |v: &[f32]| -> Vec<f32> {
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        v.iter().map(|x| x / norm).collect()
    };
    let p: Vec<Vec<f32>> = pick.iter().map(|&i| unit(&pred[i])).collect();
    let s: Vec<Vec<f32>> = pick.iter().map(|&i| unit(seen[i])).collect();
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    let m = pick.len();
    // The most distinctive third of the views (at least 3).
    let dim = s[0].len();
    let mean: Vec<f32> = (0..dim).map(|d| s.iter().map(|v| v[d]).sum::<f32>() / m as f32).collect();
    let mut by_distance: Vec<(f32, usize)> =
        (0..m).map(|i| (s[i].iter().zip(&mean).map(|(x, y)| (x - y).powi(2)).sum::<f32>(), i)).collect();
    by_distance.sort_by(|a, b| b.0.total_cmp(&a.0));
    let ranked: Vec<usize> = by_distance.iter().take((m / 3).max(3)).map(|x| x.1).collect();
    let mut each = Vec::with_capacity(ranked.len());
    for &i in &ranked {
        let own = dot(&p[i], &s[i]);
        // Ties count half: a model that predicts one view everywhere ranks at chance.
        let mut better = 0.0;
        for j in (0..m).filter(|&j| j != i) {
            let d = dot(&p[j], &s[i]);
            better += if d > own {
                1.0
            } else if d == own {
                0.5
            } else {
                0.0
            };
        }
        each.push((pick[i], better / (m - 1) as f64));
    }
    each
}

/// The lowest errors over the PB values `ps` (name, p): which one, and its errors. A model
/// without PB is judged at its one p (empty).
pub fn best_errors(
    model: &Spnpb,
    samples: &[Sample],
    ps: &[(String, Vec<f32>)],
) -> Result<(String, Errors), SpnpbError> {
    if model.n_p() == 0 || ps.is_empty() {
        return Ok(("none".into(), errors_at(model, samples, &[])?));
    }
    let mut best: Option<(String, Errors)> = None;
    for (name, p) in ps {
        let e = errors_at(model, samples, p)?;
        if best.as_ref().is_none_or(|b| e.sse < b.1.sse) {
            best = Some((name.clone(), e));
        }
    }
    Ok(best.expect("at least one p"))
}

/// The model's trained p_k as (trial, p).
pub fn trained_ps(model: &Spnpb) -> Vec<(String, Vec<f32>)> {
    let t = model.pb_table();
    t.names.iter().cloned().zip(t.values.iter().cloned()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranking_is_zero_for_a_model_that_knows_and_high_for_one_that_does_not() {
        // Views that differ by direction: four concepts.
        let views: Vec<Vec<f32>> = (0..4).map(|k| (0..4).map(|d| if d == k { 1.0 } else { 0.1 }).collect()).collect();
        let seen: Vec<&[f32]> = views.iter().map(Vec::as_slice).collect();
        assert_eq!(ranking(&views, &seen), (0.0, 3), "the three most distinctive (at least 3) ranked");
        // Predictions of another room: every view predicted at the next sample's joints. The
        // right view is predicted elsewhere, so the model ranks worse than chance.
        let shifted: Vec<Vec<f32>> = (0..4).map(|k| views[(k + 1) % 4].clone()).collect();
        let (sum, n) = ranking(&shifted, &seen);
        assert_eq!(n, 3);
        assert!(sum / n as f64 > 0.5, "a confidently wrong model ranks below chance: {}", sum / n as f64);
        // A constant prediction ranks at chance: ties count half.
        let constant = vec![vec![0.5f32; 4]; 4];
        assert_eq!(ranking(&constant, &seen), (1.5, 3));
        assert_eq!(ranking(&views[..2], &seen[..2]), (0.0, 0), "too few to rank");
    }

    #[test]
    fn the_paired_gain_and_its_standard_error() {
        let a = Errors { ranks: vec![0.4, 0.3, 0.5, 0.2], ..Default::default() };
        let c = Errors { ranks: vec![0.3, 0.2, 0.4, 0.1], ..Default::default() };
        let (g, se) = paired_gain(&a, &c).unwrap();
        assert!((g - 0.1).abs() < 1e-12 && se < 1e-12, "the same gain everywhere: {g} ± {se}");
        let c = Errors { ranks: vec![0.1, 0.3, 0.5, 0.1], ..Default::default() };
        let (g, se) = paired_gain(&a, &c).unwrap();
        // Differences 0.3, 0, 0, 0.1: mean 0.1, SD 0.1414, SE 0.0707.
        assert!((g - 0.1).abs() < 1e-12 && (se - 0.070_710_678).abs() < 1e-6, "{g} ± {se}");
        assert_eq!(paired_gain(&a, &Errors { ranks: vec![0.1], ..Default::default() }), None, "not one set");
        // The same differences, but two samples at each of two poses: deviations from the
        // mean 0.2, −0.1 | −0.1, 0 sum to 0.1 and −0.1 per pose: Var = (0.01 + 0.01) / 16 · 2
        // = 0.0025, SE 0.05 (against 0.0707 as four independent samples).
        let pose = |k: u32| [k, 0, 0, 0];
        let a2 = Errors { poses: vec![pose(1), pose(1), pose(2), pose(2)], ..a.clone() };
        let (g, se) = paired_gain(&a2, &c).unwrap();
        assert!((g - 0.1).abs() < 1e-12 && (se - 0.05).abs() < 1e-9, "{g} ± {se}");
        let one_pose = Errors { poses: vec![pose(1); 4], ..a.clone() };
        assert_eq!(paired_gain(&one_pose, &c), None, "one pose is no spread");
        assert_eq!(paired_gain(&Errors::default(), &Errors::default()), None);
    }

    #[test]
    fn errors_add_up_and_explained_is_one_minus_the_ratio() {
        let mut a = Errors { sse: 1.0, sst: 4.0, n: 2, ..Default::default() };
        assert_eq!(a.mse(), 0.5);
        assert_eq!(a.explained(), 0.75);
        a.add(Errors { sse: 3.0, sst: 4.0, n: 2, rank_sum: 1.0, ranked: 4, ranks: vec![0.25; 4], poses: vec![] });
        assert_eq!(a.rank_error(), 0.25);
        assert_eq!(a.mse(), 1.0);
        assert_eq!(a.explained(), 0.5);
        assert!(Errors::default().mse().is_nan() && Errors::default().explained().is_nan());
    }
}
