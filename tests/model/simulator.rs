//! The simulated arm and camera: aiming, lighting, deflection, backlash, jitter, limits.

use std::sync::Arc;

use gaze::arm::{Arm, ArmError, JointLimits, LimitError};
use gaze::camera::Camera;
use gaze::kinematics::ArmModel;
use gaze::sim::arm::SimArm;
use gaze::sim::camera::SimCamera;
use gaze::sim::clock::ManualClock;
use gaze::sim::render::Renderer;
use gaze::sim::{aim::aim_at, SimConfig, SimWorld};

fn world(scene: &str, env: &str, body: &str) -> (SimWorld, Arc<ManualClock>) {
    let cfg = SimConfig { scene: scene.into(), env: env.into(), body: body.into(), ..SimConfig::default() };
    let clock = Arc::new(ManualClock::new());
    (SimWorld::new(&cfg, clock.clone()).expect("scene loads"), clock)
}

#[test]
fn pointing_the_camera_at_an_object_puts_it_in_the_image_centre() {
    for body in ["B0", "B1"] {
        let (w, _) = world("basic", "E1", body);
        let limits = JointLimits::default();
        let mut renderer = Renderer::new(Default::default());
        for name in w.scene.object_names() {
            let center = w.object_center(&name).unwrap();
            let (u, miss) = aim_at(&w.model, &limits, &center);
            assert!(miss < 15.0, "{body}: cannot aim at {name}: {miss} mm");
            let q = [u[0], u[1], u[2], u[3], 0.0, 0.0].map(f64::to_radians);
            let pose = w.model.camera(&q);
            let r = renderer.render(&w.scene, &w.env, &pose, 0);
            let (wd, ht) = (r.image.width() as usize, r.image.height() as usize);
            // The centre window (some pictures, like the headphones, have holes).
            let mut counts = std::collections::HashMap::new();
            for y in ht / 2 - 16..ht / 2 + 16 {
                for x in wd / 2 - 16..wd / 2 + 16 {
                    *counts.entry(r.ids[y * wd + x]).or_insert(0usize) += 1;
                }
            }
            let (&id, &n) = counts.iter().filter(|(id, _)| **id > 0).max_by_key(|(_, n)| **n).unwrap_or_else(|| {
                panic!("{body}: nothing at the centre when aimed at {name} ({u:?}, miss {miss:.1} mm)")
            });
            assert_eq!(w.scene.spec.objects[id as usize - 1].name, name, "{body}");
            assert!(n > 1024 / 10, "{body}: {name} covers only {n}/1024 of the centre window");
        }
    }
}

fn mean_and_noise(img: &image::RgbImage) -> (f64, f64) {
    let px: Vec<f64> = img.pixels().map(|p| p.0.iter().map(|&c| c as f64).sum::<f64>() / 3.0).collect();
    let mean = px.iter().sum::<f64>() / px.len() as f64;
    // High-frequency energy: differences between horizontal neighbours.
    let w = img.width() as usize;
    let diffs: Vec<f64> = (0..px.len() - 1).filter(|i| (i + 1) % w != 0).map(|i| px[i + 1] - px[i]).collect();
    let hf = (diffs.iter().map(|d| d * d).sum::<f64>() / diffs.len() as f64).sqrt();
    (mean, hf)
}

#[test]
fn darkness_dims_the_image_and_raises_its_noise() {
    let u = [0.0, -20.0, -10.0, -10.0, 0.0, 0.0];
    let mut stats = vec![];
    for env in ["E1", "E7"] {
        let (mut w, _) = world("advanced", env, "B0");
        w.joints = gaze::sim::physics::JointState::at_rest(u, &w.model, &w.physics);
        let r = w.render();
        stats.push(mean_and_noise(&r.image));
    }
    let ((bright, n_bright), (dark, n_dark)) = (stats[0], stats[1]);
    assert!(dark < bright * 0.5, "dark mean {dark} vs bright {bright}");
    // Relative to its brightness, the dark image is much noisier.
    assert!(n_dark / dark > 1.5 * n_bright / bright, "noise {n_dark}/{dark} vs {n_bright}/{bright}");
}

/// Angle (deg) between the camera axis at the settled actual pose and at the commanded pose.
fn settled_deflection(u: [f64; 4]) -> (f64, f64) {
    let (w, clock) = world("basic", "E0", "B0");
    let world = w.shared();
    let mut arm = SimArm::new(world.clone(), JointLimits::default());
    let target = JointLimits::default().target(&u).unwrap();
    arm.send_target(&target, 100).unwrap();
    clock.advance(5.0);
    let mut w = world.lock().unwrap();
    w.sync();
    let tau = w.model.gravity_torques(&w.joints.target.map(f64::to_radians));
    let angle = w.commanded_camera_pose().forward.angle(&w.actual_camera_pose().forward).to_degrees();
    (angle, tau[1].abs() + tau[2].abs() + tau[3].abs())
}

#[test]
fn deflection_grows_with_gravity_torque() {
    let poses =
        [[0.0, 0.0, 0.0, 0.0], [0.0, -15.0, -5.0, -5.0], [0.0, -30.0, -10.0, -10.0], [0.0, -45.0, -22.5, -22.5]];
    let results: Vec<(f64, f64)> = poses.iter().map(|u| settled_deflection(*u)).collect();
    for pair in results.windows(2) {
        assert!(pair[1].1 > pair[0].1, "torque should grow along the poses: {results:?}");
        assert!(pair[1].0 > pair[0].0, "deflection should grow with torque: {results:?}");
    }
    assert!(results[3].0 > 3.0, "a fully leaning arm should sag by degrees: {results:?}");
}

#[test]
fn backlash_depends_on_the_direction_of_approach() {
    // Joint 1 carries no gravity torque, so its link stays where the motor dragged it.
    let limits = JointLimits::default();
    let mut finals = vec![];
    for from in [10.0, -10.0] {
        let (w, clock) = world("basic", "E0", "B0");
        let world = w.shared();
        let mut arm = SimArm::new(world.clone(), limits.clone());
        arm.send_target(&limits.target(&[from, 0.0, 0.0, 0.0]).unwrap(), 100).unwrap();
        clock.advance(3.0);
        arm.send_target(&limits.target(&[0.0, 0.0, 0.0, 0.0]).unwrap(), 100).unwrap();
        clock.advance(3.0);
        let mut w = world.lock().unwrap();
        w.sync();
        finals.push(w.joints.link[0]);
        assert!(!w.joints.is_moving());
    }
    let gap = finals[0] - finals[1];
    let play = gaze::sim::physics::JointPhysics::default().backlash_deg[0];
    assert!((gap - play).abs() < 0.05, "approach from above ends {gap}° apart, play is {play}°: {finals:?}");
}

#[test]
fn jitter_moves_the_camera_slightly_while_holding() {
    let (w, clock) = world("basic", "E0", "B0");
    let world = w.shared();
    clock.advance(3.0);
    let mut samples = vec![];
    for _ in 0..200 {
        clock.advance(0.1);
        let mut w = world.lock().unwrap();
        w.sync();
        samples.push(w.joints.actual()[1]);
    }
    let mean = samples.iter().sum::<f64>() / samples.len() as f64;
    let sd = (samples.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / samples.len() as f64).sqrt();
    assert!(sd > 0.03 && sd < 0.5, "holding jitter sd {sd}°");
}

#[test]
fn measured_angles_follow_the_motor_not_the_sagging_link() {
    let (w, clock) = world("basic", "E0", "B0");
    let world = w.shared();
    let limits = JointLimits::default();
    let mut arm = SimArm::new(world.clone(), limits.clone());
    arm.send_target(&limits.target(&[20.0, -40.0, -20.0, -20.0]).unwrap(), 50).unwrap();
    clock.advance(0.1);
    assert!(arm.is_moving().unwrap());
    clock.advance(5.0);
    assert!(!arm.is_moving().unwrap());
    let m = arm.read_angles().unwrap();
    assert!((m[1] + 40.0).abs() < 0.3, "encoder reads the commanded angle: {m:?}");
    let actual = {
        let mut w = world.lock().unwrap();
        w.sync();
        w.joints.actual()
    };
    assert!(actual[1] < -41.0, "the link sags beyond the encoder reading: {actual:?}");
}

#[test]
fn targets_outside_the_range_are_refused_not_clamped() {
    let limits = JointLimits::default();
    assert!(matches!(limits.target(&[0.0, 50.0, 0.0, 0.0]), Err(LimitError::OutOfRange { joint: 2, .. })));
    assert!(matches!(limits.target(&[0.0, 0.0, 1.0, 0.0]), Err(LimitError::OutOfRange { joint: 3, .. })));
    assert!(matches!(limits.target(&[f64::NAN, 0.0, 0.0, 0.0]), Err(LimitError::NotFinite { joint: 1, .. })));
    // A backend with narrower limits refuses a target that passed wider ones.
    let (w, _) = world("basic", "E0", "B0");
    let mut narrow = limits.clone();
    narrow.working[0].max = 10.0;
    let mut arm = SimArm::new(w.shared(), narrow);
    let t = limits.target(&[100.0, 0.0, 0.0, 0.0]).unwrap();
    assert!(matches!(arm.send_target(&t, 50), Err(ArmError::Limit(_))));
}

#[test]
fn camera_renders_from_the_actual_pose_and_reports_visible_objects() {
    let (w, clock) = world("basic", "E0", "B0");
    let world = w.shared();
    let limits = JointLimits::default();
    let center = world.lock().unwrap().object_center("clock").unwrap();
    let (u, _) = aim_at(&ArmModel::default(), &limits, &center);
    let mut arm = SimArm::new(world.clone(), limits.clone());
    let mut cam = SimCamera::new(world.clone());
    arm.send_target(&limits.target(&u).unwrap(), 80).unwrap();
    clock.advance(5.0);
    let f = cam.capture().unwrap();
    let sim = f.sim.as_ref().unwrap();
    let shares = sim.shares();
    assert!(shares.iter().any(|(n, s)| n == "clock" && *s > 0.02), "{shares:?}");
    assert_eq!(f.image.dimensions(), (224, 224));
    let f2 = cam.capture().unwrap();
    assert!(f2.seq > f.seq);
}

#[test]
fn scenes_have_the_papers_states() {
    let (w, _) = world("basic", "E0", "B0");
    assert_eq!(w.scene.env_names(), ["E0", "E1", "E2", "E3", "E4", "E5", "E6", "E7", "E8"]);
    // The paper's three are recorded at a first start; E3 (for `gaze eval drift`) is not.
    assert_eq!(w.scene.bootstrap_env_names(), ["E0", "E1", "E2"]);
    // E3 has every object where no other state has one.
    let e3 = w.scene.env("E3").unwrap();
    for e in ["E0", "E1", "E2"] {
        let other = w.scene.env(e).unwrap();
        for a in &e3.objects {
            assert!(
                other.objects.iter().all(|b| (a.center - b.center).norm() > 100.0),
                "object {} in E3 vs {e}",
                a.index
            );
        }
    }
    // E4–E8 (for `gaze eval search`) move one to three objects each to where no trained
    // state has any object; the others stay where E0 has them.
    let e0 = w.scene.env("E0").unwrap();
    for e in ["E4", "E5", "E6", "E7", "E8"] {
        let s = w.scene.env(e).unwrap();
        let moved: Vec<_> =
            s.objects.iter().zip(&e0.objects).filter(|(a, b)| (a.center - b.center).norm() > 1.0).collect();
        assert!((1..=3).contains(&moved.len()), "{e}: {} moved", moved.len());
        for (a, _) in moved {
            for t in ["E0", "E1", "E2"] {
                let other = w.scene.env(t).unwrap();
                assert!(other.objects.iter().all(|b| (a.center - b.center).norm() > 100.0), "{e}: {}", a.index);
            }
        }
    }
    // Every object moves one place along from E0 to E1.
    let e0 = w.scene.env("E0").unwrap();
    let e1 = w.scene.env("E1").unwrap();
    for (a, b) in e0.objects.iter().zip(&e1.objects) {
        assert!((a.center - b.center).norm() > 100.0);
    }
    let (a, _) = world("advanced", "E0", "B0");
    assert_eq!(a.scene.env_names().len(), 10);
    let e6 = a.scene.env("E6").unwrap();
    let e7 = a.scene.env("E7").unwrap();
    assert!(e6.person && !e7.person && e7.light < 0.5);
    assert!(e6.objects.len() > e7.objects.len(), "the person and their hands are only there with a person");
    let err = a.scene.env("E42").unwrap_err().to_string();
    assert!(err.contains("E0") && err.contains("E9"), "{err}");
}
