//! Rendering speed of the simulated camera (target: ≤ 2 ms per 224×224 frame, RGB + id
//! map, on one core), for the basic scene and the cluttered advanced one.

use std::sync::Arc;

use criterion::{criterion_group, criterion_main, Criterion};
use gaze::sim::clock::ManualClock;
use gaze::sim::physics::JointState;
use gaze::sim::{SimConfig, SimWorld};

fn bench(c: &mut Criterion) {
    for (scene, env) in [("basic", "E0"), ("advanced", "E0")] {
        let cfg = SimConfig { scene: scene.into(), env: env.into(), ..SimConfig::default() };
        let mut w = SimWorld::new(&cfg, Arc::new(ManualClock::new())).expect("scene");
        // Looking at the desk with several objects in view.
        w.joints = JointState::at_rest([0.0, -20.0, -10.0, -10.0, 0.0, 0.0], &w.model, &w.physics);
        c.bench_function(&format!("render 224x224 {scene}"), |b| b.iter(|| w.render()));
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
