//! The simulator's oracle vision-language model.

use std::sync::Arc;

use gaze::arm::JointLimits;
use gaze::camera::Camera;
use gaze::sim::aim::aim_at;
use gaze::sim::camera::SimCamera;
use gaze::sim::clock::ManualClock;
use gaze::sim::physics::JointState;
use gaze::sim::{SimConfig, SimWorld};
use gaze::vlm::oracle::{OracleConfig, OracleVlm};
use gaze::vlm::{VisionLanguage, VlmError};

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn world(scene: &str, env: &str) -> SimWorld {
    let cfg = SimConfig { scene: scene.into(), env: env.into(), ..SimConfig::default() };
    SimWorld::new(&cfg, Arc::new(ManualClock::new())).unwrap()
}

/// The frame seen after aiming (by rigid kinematics) at `object` and settling.
fn view_of(w: SimWorld, object: &str) -> gaze::camera::Frame {
    let c = w.object_center(object).unwrap();
    let (u, _) = aim_at(&w.model, &JointLimits::default(), &c);
    let mut w = w;
    w.joints = JointState::at_rest([u[0], u[1], u[2], u[3], 0.0, 0.0], &w.model, &w.physics);
    let shared = w.shared();
    SimCamera::new(shared).capture().unwrap()
}

#[test]
fn pointing_at_each_object_makes_its_instruction_the_closest() {
    let objects = ["mug", "headphones", "bottle", "tissue box", "clock"];
    for env in ["E0", "E1", "E2"] {
        let w = world("basic", env);
        let mut vlm = OracleVlm::new(&w.scene, OracleConfig::default()).unwrap();
        let texts: Vec<String> = objects.iter().map(|o| format!("Find the {o}.")).collect();
        let q = vlm.embed_texts(&texts.iter().map(String::as_str).collect::<Vec<_>>()).unwrap();
        for (i, o) in objects.iter().enumerate() {
            let f = view_of(world("basic", env), o);
            let v = &vlm.embed_images(&[&f]).unwrap()[0];
            let scores: Vec<f32> = q.iter().map(|qi| dot(qi, v)).collect();
            let best = scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
            assert_eq!(best, i, "{env}: looking at the {o}, scores {scores:?}");
        }
    }
}

#[test]
fn embeddings_are_unit_length_and_512_wide() {
    let w = world("basic", "E0");
    let mut vlm = OracleVlm::new(&w.scene, OracleConfig::default()).unwrap();
    let f = view_of(w, "mug");
    let v = &vlm.embed_images(&[&f]).unwrap()[0];
    let q = &vlm.embed_texts(&["Where is the cup?"]).unwrap()[0];
    assert_eq!(v.len(), 512);
    assert_eq!(vlm.dim(), 512);
    assert!((dot(v, v) - 1.0).abs() < 1e-4 && (dot(q, q) - 1.0).abs() < 1e-4);
}

#[test]
fn darkness_and_a_person_shift_the_embedding() {
    // Same pose, same view direction: toward the hands/person side of the advanced desk.
    let embed = |env: &str| {
        let w = world("advanced", env);
        let mut vlm = OracleVlm::new(&w.scene, OracleConfig { noise_std: 0.0, ..OracleConfig::default() }).unwrap();
        let mut w = w;
        w.joints = JointState::at_rest([20.0, -10.0, -10.0, -10.0, 0.0, 0.0], &w.model, &w.physics);
        let f = SimCamera::new(w.shared()).capture().unwrap();
        vlm.embed_images(&[&f]).unwrap().remove(0)
    };
    let (human_bright, none_bright, none_dark, human_dark) = (embed("E0"), embed("E1"), embed("E7"), embed("E6"));
    let dist = |a: &[f32], b: &[f32]| 1.0 - dot(a, b);
    let person_shift = dist(&human_bright, &none_bright);
    let dark_shift = dist(&none_bright, &none_dark);
    assert!(person_shift > 0.005, "a person shifts the embedding: cosine distance {person_shift}");
    assert!(dark_shift > 0.005, "darkness shifts the embedding: cosine distance {dark_shift}");
    assert!(dist(&human_dark, &none_dark) > 0.005);
    // Frame-to-frame noise alone moves it far less.
    let w = world("basic", "E0");
    let mut vlm = OracleVlm::new(&w.scene, OracleConfig::default()).unwrap();
    let mut cam = SimCamera::new(w.shared());
    let (a, b) = (cam.capture().unwrap(), cam.capture().unwrap());
    let e = vlm.embed_images(&[&a, &b]).unwrap();
    assert!(dist(&e[0], &e[1]) < dark_shift / 3.0, "noise {} vs dark shift {dark_shift}", dist(&e[0], &e[1]));
}

#[test]
fn instructions_resolve_synonyms_groups_and_pairs() {
    let adv = world("advanced", "E8");
    let vlm = OracleVlm::new(&adv.scene, OracleConfig::default()).unwrap();
    assert_eq!(vlm.resolve("Watch my monitor.").unwrap(), ["monitor"]);
    assert_eq!(vlm.resolve("look at the screen").unwrap(), ["monitor"]);
    assert_eq!(vlm.resolve("Look at the keyboard and mouse.").unwrap(), ["keyboard", "mouse"]);
    assert_eq!(vlm.resolve("Where are my mugs?").unwrap(), ["mug", "coffee cup"]);
    assert_eq!(vlm.resolve("Find the bottles.").unwrap(), ["bottle", "wine bottle"]);
    assert_eq!(vlm.resolve("See the red chair.").unwrap(), ["red chair"]);
    assert_eq!(vlm.resolve("See my hands.").unwrap(), ["hands"]);
    assert_eq!(vlm.resolve("Check the bookshelf.").unwrap(), ["bookshelf"]);
    let basic = world("basic", "E0");
    let vlm = OracleVlm::new(&basic.scene, OracleConfig::default()).unwrap();
    assert_eq!(vlm.resolve("See the tissue box.").unwrap(), ["tissue box"]);
    assert_eq!(vlm.resolve("where's my CUP??").unwrap(), ["mug"]);
    match vlm.resolve("look at the giraffe") {
        Err(VlmError::UnknownConcept(m)) => assert!(m.contains("giraffe") && m.contains("headphones"), "{m}"),
        other => panic!("expected an unknown-concept error, got {other:?}"),
    }
}

/// Verbs of looking never name an object: not through the shipped vocabulary (the basic
/// clock once listed "watch"), and not when a scene lists one as a synonym.
#[test]
fn verbs_of_looking_name_no_object() {
    let basic = world("basic", "E0");
    let vlm = OracleVlm::new(&basic.scene, OracleConfig::default()).unwrap();
    assert_eq!(vlm.resolve("Watch the mug.").unwrap(), ["mug"]);
    assert_eq!(vlm.resolve("watch my headphones").unwrap(), ["headphones"]);
    assert_eq!(vlm.resolve("Look at the clock").unwrap(), ["clock"]);
    assert!(matches!(vlm.resolve("watch"), Err(VlmError::UnknownConcept(_))));
    let mut scene = (*basic.scene).clone();
    let clock = scene.spec.objects.iter_mut().find(|o| o.name == "clock").unwrap();
    clock.synonyms.extend(["watch".to_string(), "look".to_string(), "show".to_string()]);
    let vlm = OracleVlm::new(&scene, OracleConfig::default()).unwrap();
    for text in ["Watch the mug.", "Show me the mug", "look for the mug", "Check the mug, then watch it"] {
        assert_eq!(vlm.resolve(text).unwrap(), ["mug"], "{text}");
    }
    assert_eq!(vlm.resolve("watch the clock").unwrap(), ["clock"]);
}

#[test]
fn the_oracle_refuses_real_camera_frames() {
    let w = world("basic", "E0");
    let mut vlm = OracleVlm::new(&w.scene, OracleConfig::default()).unwrap();
    let f = gaze::camera::Frame { image: Arc::new(image::RgbImage::new(8, 8)), timestamp: 0.0, seq: 1, sim: None };
    assert!(matches!(vlm.embed_images(&[&f]), Err(VlmError::UnsupportedFrame(_))));
}
