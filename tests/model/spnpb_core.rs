//! SPNPB: loss, training with PB, the online PB updater, checkpoints, the view controller.

use gaze::arm::JointLimits;
use gaze::spnpb::synthetic::SyntheticWorld;
use gaze::spnpb::{
    gaussian_nll, train, train_on, Backend, ControlConfig, ControlMethod, EpochReport, PbConfig, PbUpdater,
    ScreenPrecision, Spnpb, StopOn, TrainConfig, ViewController,
};
use rand::SeedableRng;
use std::sync::OnceLock;
use tch::Tensor;

const N_V: usize = 8;

fn world() -> SyntheticWorld {
    // One torch thread: cargo runs tests in parallel, and OpenMP threads spinning against
    // each other on a 2-core machine slow small matrices down by 20x or more.
    tch::set_num_threads(1);
    SyntheticWorld::new(N_V)
}

fn quick_cfg() -> TrainConfig {
    // Patience 40: with 20, early stopping sometimes kept an under-trained model (held-out
    // NLL −0.39 to −0.59 against −0.69 to −0.76) whose landscape led the update from p = 0
    // to the box's edge: measured over training seeds 0–7 × both trials, 1 recovery in 16
    // missed with patience 20, none with 40 (measured when early stopping watched the NLL;
    // it now watches the error of the mean, and the tests below still hold).
    TrainConfig { max_epochs: 150, batch_size: 100, patience: 40, ..TrainConfig::default() }
}

/// The two conditions. The synthetic world shifts each embedding dimension's phase by
/// c·b (|b| ≤ 2), so at c = ±1 the two trials differ by up to 4 rad and the sines wrap:
/// no p between the two p_k means anything, and an update from p = 0 wanders off (it
/// then ended 1.6 from the right p_k, "nearest" to it only by luck). ±0.3 keeps the
/// conditions distinct (the test below asserts it) and their difference smooth, as a
/// change of light or room is for the PB.
const TWO: [(&str, f32); 2] = [("c-neg", -0.3), ("c-pos", 0.3)];

/// One PB+ST model on two conditions per backend, trained once per test binary on that
/// backend (bf16 batches on `portable` and `amx`, fp32 on `reference`); each test loads
/// its own copy from the checkpoint (tch models are not `Sync`).
fn two_trial_model(backend: Backend) -> Spnpb {
    tch::set_num_threads(1);
    static CKPT: [OnceLock<(tempfile::TempDir, std::path::PathBuf)>; 3] =
        [OnceLock::new(), OnceLock::new(), OnceLock::new()];
    let slot = match backend {
        Backend::Reference => 0,
        Backend::Portable => 1,
        Backend::Amx => 2,
    };
    let (_, path) = CKPT[slot].get_or_init(|| {
        // The paper's pipeline (early stopping on the held-out NLL), as `gaze eval` trains:
        // the tests below run the paper's update from p = 0. With the daemon's stopping
        // rule (the error of the mean) the update from p = 0 missed at training seed 0 in
        // fp32 (ended 0.71 of the p_k distance away); with the NLL's it ended within 0.10
        // at seeds 0–5 in fp32 (2-core AVX2 machine, session 27).
        let data = world().dataset(&TWO, 400, 1);
        let m = train_on(&data, &quick_cfg().paper(), backend, |_| {}).unwrap().model;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("two.safetensors");
        m.save(&path).unwrap();
        (dir, path)
    });
    Spnpb::load(path).unwrap()
}

/// The backends every precision-dependent test runs: the fp32 reference and the bf16
/// passes on every machine (emulated, slowly, where the CPU has no native bf16), AMX where
/// the CPU has it; the AMX runs' absence is said on the test output.
fn backends(test: &str) -> Vec<Backend> {
    let b = Backend::runnable();
    if !b.contains(&Backend::Amx) {
        use std::io::Write;
        let _ = writeln!(std::io::stderr(), "test {test} (amx) ... SKIPPED: no AMX on this CPU");
    }
    b
}

#[test]
fn nll_matches_the_closed_form() {
    tch::set_num_threads(1);
    // mean 1, target 0, variance 2: ½·ln(2π·2) + 1²/(2·2) = ½·ln(4π) + ¼.
    // mean 0.5, target 2, variance e⁻¹: ½·ln(2π/e) + 1.5²·e/2.
    let mean = Tensor::from_slice(&[1.0f64, 0.5]);
    let target = Tensor::from_slice(&[0.0f64, 2.0]);
    let log_var = Tensor::from_slice(&[2f64.ln(), -1.0]);
    let got: Vec<f64> = Vec::try_from(gaussian_nll(&mean, &log_var, &target)).unwrap();
    let want = [
        1.265_512_123_484_645_4 + 0.25,
        0.5 * (2.0 * std::f64::consts::PI / std::f64::consts::E).ln() + 1.125 * std::f64::consts::E,
    ];
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() < 1e-12, "{g} vs {w}");
    }
    // And against the density itself: −ln(1/√(2πσ) · exp(−r²/(2σ))).
    let (r, var) = (1.5f64, (-1.0f64).exp());
    let p = (1.0 / (2.0 * std::f64::consts::PI * var).sqrt()) * (-r * r / (2.0 * var)).exp();
    assert!((got[1] + p.ln()).abs() < 1e-12);
}

#[test]
fn training_learns_two_distinct_pbs_and_the_updater_recovers_the_right_one() {
    for backend in backends("training_learns_two_distinct_pbs_and_the_updater_recovers_the_right_one") {
        learns_and_recovers(backend);
    }
}

/// Trained on `backend` and updated on it, as the daemon runs on a CPU that picks it.
fn learns_and_recovers(backend: Backend) {
    let m = &two_trial_model(backend);
    let t = m.pb_table();
    let (a, b) = (&t.values[0], &t.values[1]);
    let dist = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f32>().sqrt();
    assert!(dist > 0.2, "{backend:?}: p_k too close: {a:?} vs {b:?}");
    // Training centres the table: the paper's start, p = 0, is the p_k's centroid.
    assert!(a.iter().zip(b).all(|(x, y)| (x + y).abs() < 1e-5), "{backend:?}: not centred: {a:?}, {b:?}");

    let w = world();
    for (k, (name, c)) in TWO.into_iter().enumerate() {
        let mut up = PbUpdater::with_backend(m, PbConfig::default().paper(), backend).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(100 + k as u64);
        let mut updates = 0;
        for i in 0..150 {
            up.push(m, &w.sample(c, i as f64 * 0.1, &mut rng)).unwrap();
            if up.update(m).unwrap().is_some() {
                updates += 1;
            }
        }
        assert_eq!(updates, 50, "updates start once the buffer holds more than 100");
        let p = up.p();
        let (nearest, d) = t.nearest(&p).unwrap();
        assert_eq!(nearest, name, "{backend:?}: p = {p:?} is nearest to {nearest} (d = {d}); table {t:?}");
        assert!(d < 0.25 * dist, "{backend:?}: p = {p:?} is {d} from {name}'s p_k, the two p_k are {dist} apart");
        assert_eq!(up.trajectory().len(), 50);
    }
}

#[test]
fn early_stopping_keeps_the_epoch_its_criterion_prefers() {
    let data = world().dataset(&TWO, 200, 3);
    for stop_on in [StopOn::MeanError, StopOn::Loss] {
        let cfg = TrainConfig { max_epochs: 60, batch_size: 100, patience: 8, stop_on, ..TrainConfig::default() };
        let t = train(&data, &cfg, |_| {}).unwrap();
        let watched = |r: &EpochReport| match stop_on {
            StopOn::MeanError => r.val_mean_error.unwrap(),
            StopOn::Loss => r.val_loss.unwrap(),
        };
        let kept = watched(&t.history[t.best_epoch - 1]);
        let least = t.history.iter().map(watched).fold(f64::INFINITY, f64::min);
        assert!(kept <= least + cfg.min_delta, "{stop_on:?}: kept epoch {} at {kept}, least {least}", t.best_epoch);
        assert_eq!(t.history.last().unwrap().best_val_loss, t.history[t.best_epoch - 1].val_loss);
        // ŝ's held-out error is the NLL's own figure without ST; with ST it is separate.
        assert!(t.history.iter().all(|r| r.val_mean_error.is_some_and(f64::is_finite)));
    }
}

#[test]
fn pb_updater_leaves_the_weights_bit_identical() {
    for backend in backends("pb_updater_leaves_the_weights_bit_identical") {
        leaves_the_weights_bit_identical(backend);
    }
}

fn leaves_the_weights_bit_identical(backend: Backend) {
    let m = &two_trial_model(backend);
    let before: Vec<(String, Vec<f32>)> = {
        let mut v: Vec<_> = m.var_store().variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v.into_iter().map(|(k, t)| (k, Vec::<f32>::try_from(t.detach().reshape([-1])).unwrap())).collect()
    };
    let mut up = PbUpdater::with_backend(m, PbConfig::default().paper(), backend).unwrap();
    let w = world();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for i in 0..130 {
        up.push(m, &w.sample(0.3, i as f64, &mut rng)).unwrap();
        let _ = up.update(m).unwrap();
    }
    assert_ne!(up.p(), vec![0.0, 0.0], "p did not move, the test would prove nothing");
    for (k, t) in before {
        let now = Vec::<f32>::try_from(m.var_store().variables()[&k].detach().reshape([-1])).unwrap();
        assert!(now.iter().zip(&t).all(|(a, b)| a.to_bits() == b.to_bits()), "{backend:?}: {k} changed");
        let g = m.var_store().variables()[&k].grad();
        assert!(!g.defined() || g.abs().sum(tch::Kind::Float).double_value(&[]) == 0.0, "{k} received a gradient");
    }
}

#[test]
fn pb_updater_reset_and_errors() {
    let m = &two_trial_model(Backend::Reference);
    let mut up = PbUpdater::new(m, PbConfig::default()).unwrap();
    up.reset_to_trial(m, "c-pos").unwrap();
    assert_eq!(up.p(), m.pb_table().get("c-pos").unwrap());
    up.reset_zero();
    assert_eq!(up.p(), vec![0.0, 0.0]);
    assert!(up.reset_to_trial(m, "nope").unwrap_err().to_string().contains("no trial named \"nope\""));
    assert!(up.update(m).unwrap().is_none(), "no update with an empty buffer");
    let bad = PbConfig { n_thre: 300, ..PbConfig::default() };
    assert!(PbUpdater::new(m, bad).is_err());
}

#[test]
fn checkpoint_round_trip_and_clear_errors() {
    let m = &two_trial_model(Backend::Reference);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("models/m.safetensors");
    m.save(&path).unwrap();
    let l = Spnpb::load(&path).unwrap();
    assert_eq!(l.pb_table(), m.pb_table());
    assert_eq!(l.normalization(), m.normalization());
    assert_eq!(l.train_config(), m.train_config());
    let u = [[10.0f32, -5.0, -3.0, -20.0]];
    let p = m.pb_table().values[0].clone();
    assert_eq!(l.predict(&u, &p).unwrap(), m.predict(&u, &p).unwrap());

    // A file whose tensors do not fit its configuration.
    let bytes = std::fs::read(&path).unwrap();
    let text =
        String::from_utf8_lossy(&bytes[8..8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize]).to_string();
    let tampered = text.replace("\\\"hidden\\\":[100,300,500]", "\\\"hidden\\\":[100,300,400]");
    assert_ne!(tampered, text, "test needs the config in the header");
    let err = Spnpb::load(write_with_header(dir.path(), "shape", &bytes, &tampered)).unwrap_err().to_string();
    assert!(err.contains("has shape") && err.contains("needs"), "{err}");

    let wrong_version = text.replace("\"model_version\":\"1\"", "\"model_version\":\"7\"");
    assert_ne!(wrong_version, text);
    let err = Spnpb::load(write_with_header(dir.path(), "ver", &bytes, &wrong_version)).unwrap_err().to_string();
    assert!(err.contains("model version 7") && err.contains("retrain"), "{err}");

    // A checkpoint from before the loss was a setting (no "loss" in its configuration) was
    // trained on the paper's NLL and says so when loaded.
    let loss = serde_json::to_string(&m.train_config().loss).unwrap();
    let older = text.replace(&format!(",\\\"loss\\\":\\\"{}\\\"", loss.trim_matches('"')), "");
    assert_ne!(older, text, "test needs the loss in the header");
    let l = Spnpb::load(write_with_header(dir.path(), "older", &bytes, &older)).unwrap();
    assert_eq!(l.train_config().loss, gaze::spnpb::StochasticLoss::Nll);

    std::fs::write(dir.path().join("junk"), b"not a model").unwrap();
    assert!(Spnpb::load(dir.path().join("junk")).is_err());
}

/// The checkpoint with its JSON header replaced (padded to the same length so the data
/// offsets stay valid).
fn write_with_header(dir: &std::path::Path, name: &str, bytes: &[u8], header: &str) -> std::path::PathBuf {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut h = header.as_bytes().to_vec();
    assert!(h.len() <= n);
    h.resize(n, b' ');
    let mut out = bytes[..8].to_vec();
    out.extend(h);
    out.extend(&bytes[8 + n..]);
    let p = dir.join(name);
    std::fs::write(&p, out).unwrap();
    p
}

#[test]
fn four_variants_train_from_the_same_data_and_seed() {
    let data = world().dataset(&[("a", -1.0), ("b", 1.0)], 100, 3);
    let cfg = TrainConfig { max_epochs: 3, batch_size: 50, ..TrainConfig::default() };
    for backend in backends("four_variants_train_from_the_same_data_and_seed") {
        let mut names = Vec::new();
        for (pb, st) in [(true, true), (false, true), (true, false), (false, false)] {
            let mut c = cfg.clone();
            c.net.parametric_bias = pb;
            c.net.stochastic = st;
            let m1 = train_on(&data, &c, backend, |_| {}).unwrap().model;
            let m2 = train_on(&data, &c, backend, |_| {}).unwrap().model;
            let u = [[0.0f32, 0.0, -10.0, -10.0]];
            let p = vec![0.0; m1.n_p()];
            let (a, b) = (m1.predict(&u, &p).unwrap(), m2.predict(&u, &p).unwrap());
            assert_eq!(a, b, "{backend:?}: {} is not reproducible with the same seed", c.net.variant());
            assert_eq!(a[0].v_var.is_some(), st);
            assert_eq!(m1.n_p(), if pb { 2 } else { 0 });
            names.push(c.net.variant());
            if !pb {
                assert!(PbUpdater::new(&m1, PbConfig::default()).is_err());
            }
        }
        assert_eq!(names, ["PB+ST", "ST", "PB", "None"]);
    }
}

#[test]
fn controller_stays_in_range_and_fast_matches_plain() {
    for backend in backends("controller_stays_in_range_and_fast_matches_plain") {
        stays_in_range_and_fast_matches_plain(backend);
    }
}

fn stays_in_range_and_fast_matches_plain(backend: Backend) {
    let m = &two_trial_model(Backend::Reference);
    let limits = JointLimits::default();
    let small = ControlConfig { n_init: 3000, ..ControlConfig::default() };
    let vc = |cfg: ControlConfig| ViewController::with_backend(cfg, limits.clone(), backend).unwrap();
    let mut plain = vc(ControlConfig { method: ControlMethod::Plain, ..small.clone() });
    let mut fast = vc(small.clone());
    let mut fast32 = vc(ControlConfig { screen: ScreenPrecision::F32, ..small.clone() });
    let mut fast16 = vc(ControlConfig { screen: ScreenPrecision::Bf16, ..small.clone() });
    assert_eq!(small.screen, ScreenPrecision::Int8, "the default screen reads bytes");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    use rand::Rng;
    for trial in 0..12 {
        let q: Vec<f32> = (0..N_V).map(|_| rng.gen_range(-1.0..1.0)).collect();
        // Include p far outside the trained ones: the search then hugs the bounds.
        let scale = if trial % 3 == 0 { 50.0 } else { 1.0 };
        let p: Vec<f32> = (0..2).map(|_| rng.gen_range(-1.0..1.0) * scale).collect();
        let a = plain.look(m, &q, &p).unwrap();
        let b = fast.look(m, &q, &p).unwrap();
        let c = fast32.look(m, &q, &p).unwrap();
        let d = fast16.look(m, &q, &p).unwrap();
        for r in [&a, &b, &c, &d] {
            limits.check(&r.u).unwrap();
            assert!(r.score_std.unwrap() > 0.0);
        }
        assert!(b.loss <= a.loss + 1e-5, "{backend:?}: fast {} worse than plain {} (q {q:?}, p {p:?})", b.loss, a.loss);
        assert!(c.loss <= a.loss + 1e-5, "{backend:?}: fast f32 {} worse than plain {}", c.loss, a.loss);
        assert!(d.loss <= a.loss + 1e-5, "{backend:?}: fast bf16 {} worse than plain {}", d.loss, a.loss);
        // The result really is the minimum of the loss among the random candidates' region.
        assert!(a.loss < 0.0 || scale > 1.0, "score should be positive for some view: {a:?}");
    }
    // Same p again: the cache is reused.
    let q: Vec<f32> = (0..N_V).map(|i| i as f32).collect();
    let p = [0.1f32, -0.2];
    assert!(!fast.look(m, &q, &p).unwrap().cache_hit);
    assert!(fast.look(m, &q, &p).unwrap().cache_hit);
    assert!(!fast.look(m, &q, &[0.1, -0.3]).unwrap().cache_hit);

    let err = fast.look(m, &q[..3], &p).unwrap_err().to_string();
    assert!(err.contains("embedding dimension is 8"), "{err}");
    assert!(fast.look(m, &q, &[0.0]).is_err());
}

#[test]
fn controller_respects_narrow_custom_ranges() {
    let m = &two_trial_model(Backend::Reference);
    let mut limits = JointLimits::default();
    limits.working[0] = gaze::arm::Range::new(10.0, 12.0);
    limits.working[1] = gaze::arm::Range::new(-1.0, 1.0);
    let runs = backends("controller_respects_narrow_custom_ranges")
        .into_iter()
        .flat_map(|b| [ControlMethod::Plain, ControlMethod::Fast].map(|method| (b, method)));
    for (backend, method) in runs {
        let cfg = ControlConfig { n_init: 500, method, gamma_max: 0.1, ..ControlConfig::default() };
        let mut vc = ViewController::with_backend(cfg, limits.clone(), backend).unwrap();
        for s in 0..5 {
            let q: Vec<f32> = (0..N_V).map(|i| ((i + s) as f32).sin()).collect();
            let r = vc.look(m, &q, &[3.0 * s as f32, -2.0]).unwrap();
            limits.check(&r.u).unwrap();
        }
    }
}

/// The daemon's guards of the online update (`PbConfig::default`, against the paper's
/// plain ring buffer): a resting arm's one view cannot fill the buffer, no update runs on
/// too few poses, and a step that does not lower the buffer's loss is not kept.
#[test]
fn a_resting_pose_does_not_fill_the_buffer_or_move_p() {
    for backend in backends("a_resting_pose_does_not_fill_the_buffer_or_move_p") {
        resting_pose(backend);
    }
}

fn resting_pose(backend: Backend) {
    let m = &two_trial_model(backend);
    let new = |cfg: PbConfig| PbUpdater::with_backend(m, cfg, backend).unwrap();
    let w = world();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let start = m.pb_table().get("c-pos").unwrap().to_vec();
    let rest = [40.0, 10.0, -5.0, -5.0];
    let mut guarded = new(PbConfig::default());
    let mut paper = new(PbConfig::default().paper());
    guarded.set_p(m, &start).unwrap();
    paper.set_p(m, &start).unwrap();
    // 40 poses of the right condition, then the arm rests at one view for a long time.
    for i in 0..40 {
        let s = w.sample(0.3, i as f64, &mut rng);
        for _ in 0..3 {
            guarded.push(m, &s).unwrap();
            paper.push(m, &s).unwrap();
        }
    }
    for i in 0..400 {
        let s = w.sample_at(rest, 0.3, 40.0 + i as f64 * 0.1, &mut rng);
        guarded.push(m, &s).unwrap();
        paper.push(m, &s).unwrap();
        let _ = guarded.update(m).unwrap();
        let _ = paper.update(m).unwrap();
    }
    assert_eq!(guarded.len(), 120 + 3, "40 poses × 3, then the resting pose at most 3 times");
    assert_eq!(guarded.distinct_poses(), 41);
    assert_eq!(paper.len(), 200);
    assert_eq!(paper.distinct_poses(), 1, "the paper's ring buffer holds only the resting view");

    // Too few distinct poses: no update at all, whatever the sample count.
    let mut few = new(PbConfig { n_thre: 10, ..PbConfig::default() });
    for i in 0..60 {
        let u = [(i % 10) as f32 * 20.0 - 90.0, 0.0, -5.0, -5.0];
        few.push(m, &w.sample_at(u, 0.3, i as f64, &mut rng)).unwrap();
    }
    assert_eq!(few.distinct_poses(), 10);
    assert!(few.update(m).unwrap().is_none(), "10 poses < min_poses 30: no update");
}

#[test]
fn an_update_that_does_not_lower_the_loss_is_not_kept() {
    for backend in backends("an_update_that_does_not_lower_the_loss_is_not_kept") {
        not_kept(backend);
    }
}

fn not_kept(backend: Backend) {
    let m = &two_trial_model(backend);
    let w = world();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    // Huge steps overshoot: the loss after them is higher, so p stays.
    let cfg = PbConfig {
        learning_rate: 50.0,
        max_grad_norm: f64::INFINITY,
        bound_margin: f64::INFINITY,
        ..PbConfig::default()
    };
    let mut up = PbUpdater::with_backend(m, cfg, backend).unwrap();
    let pk = m.pb_table().get("c-neg").unwrap().to_vec();
    up.set_p(m, &pk).unwrap();
    for i in 0..150 {
        up.push(m, &w.sample(-0.3, i as f64, &mut rng)).unwrap();
    }
    let before = up.p();
    let r = up.update(m).unwrap().expect("the buffer is ready");
    assert!(!r.accepted, "{backend:?}: {r:?}");
    assert_eq!(up.p(), before, "a rejected step leaves p where it was");
    assert!(r.loss_after <= r.loss_first + 1e-9);
    // A sane step from a wrong p is kept and lowers the loss.
    let mut up = PbUpdater::with_backend(m, PbConfig::default(), backend).unwrap();
    up.set_p(m, m.pb_table().get("c-pos").unwrap()).unwrap();
    for i in 0..150 {
        up.push(m, &w.sample(-0.3, i as f64, &mut rng)).unwrap();
    }
    let r = up.update(m).unwrap().expect("the buffer is ready");
    assert!(r.accepted && r.loss_after < r.loss_first, "{backend:?}: {r:?}");
}

/// The evidence rule: samples of the other condition make p jump to that condition's p_k
/// and drop the older samples; samples of the present condition leave p where it is.
#[test]
fn evidence_moves_p_to_the_trained_state_that_explains_the_newest_samples() {
    for backend in backends("evidence_moves_p_to_the_trained_state_that_explains_the_newest_samples") {
        evidence(backend);
    }
}

fn evidence(backend: Backend) {
    let m = &two_trial_model(backend);
    let w = world();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
    let t = m.pb_table();
    let (neg, pos) = (t.get("c-neg").unwrap().to_vec(), t.get("c-pos").unwrap().to_vec());
    let mut up = PbUpdater::with_backend(m, PbConfig::default(), backend).unwrap();
    up.set_p(m, &neg).unwrap();
    let mut jumps = vec![];
    for i in 0..60 {
        let r = up.observe(m, &w.sample(-0.3, i as f64, &mut rng)).unwrap();
        jumps.extend(r.evidence);
    }
    assert!(jumps.is_empty(), "{backend:?}: no jump away from the right p_k: {jumps:?}");
    // The room changes to the other condition.
    let mut first = None;
    for i in 0..60 {
        let r = up.observe(m, &w.sample(0.3, 60.0 + i as f64, &mut rng)).unwrap();
        if let Some(e) = r.evidence {
            first.get_or_insert((i, e));
        }
    }
    let (after, e) = first.expect("the other condition's samples make p jump");
    assert_eq!(e.trial, "c-pos");
    assert_eq!(e.p, pos);
    assert!(after < 24 + 6, "jumped after {after} samples of the new condition");
    assert!(e.loss_after < e.loss_before);
    // From p = 0 (no p stored), a short exploration's samples pick the right p_k.
    let mut up = PbUpdater::with_backend(m, PbConfig::default(), backend).unwrap();
    for i in 0..24 {
        up.push(m, &w.sample(0.3, i as f64, &mut rng)).unwrap();
    }
    let e = up.adopt_best_trained(m).unwrap().unwrap();
    assert_eq!((e.trial.as_str(), up.p()), ("c-pos", pos));
}
