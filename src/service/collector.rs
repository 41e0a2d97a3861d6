//! The collector: at `service.collect_hz` (the paper's 10 Hz) while the arm moves or
//! explores, it pairs the commanded u with the measured θ, τ from the nominal geometric
//! model at θ, and v from the VLM on the latest frame, and hands the sample to the brain's
//! PB updater (and to the trial being recorded).

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::time::MissedTickBehavior;

use super::brain::Sample;
use super::events::Event;
use super::Core;
use crate::kinematics::ArmModel;

/// A frame older than this is not paired with the present joints.
const MAX_FRAME_AGE: Duration = Duration::from_millis(500);

/// Runs until shutdown.
pub async fn run(core: Arc<Core>, model: ArmModel) {
    let mut shutdown = core.shutdown.clone();
    let mode = core.motion.mode();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / core.cfg.service.collect_hz));
    tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = crate::service::stopped(&mut shutdown) => return,
        }
        let m = mode.borrow().clone();
        let arm = core.arm.snapshot();
        if !(arm.moving || m.exploring) {
            continue;
        }
        let (Some(u), Some(measured)) = (arm.commanded, arm.measured) else { continue };
        let Some(shot) = core.camera.latest().filter(|c| c.requested.elapsed() <= MAX_FRAME_AGE) else {
            core.metrics.samples_dropped.fetch_add(1, Ordering::Relaxed);
            continue;
        };
        if core.brain.is_training() {
            core.metrics.samples_dropped.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        let v = match core.vlm.embed_frame(shot.frame.clone()).await {
            Ok(v) => v,
            Err(e) => {
                tracing::debug!("collector: {e}");
                core.metrics.samples_dropped.fetch_add(1, Ordering::Relaxed);
                continue;
            }
        };
        let q = measured.map(f64::to_radians);
        let sample = Sample {
            t: core.uptime(Instant::now()),
            u,
            theta: [measured[0], measured[1], measured[2], measured[3]],
            tau: model.gravity_torques(&q),
            v,
        };
        let record = m.trial.is_some();
        let r = core
            .brain
            .call(move |b| {
                let recorded = if record { b.record_sample(&sample) } else { Ok(()) };
                (recorded, b.push_sample(&sample))
            })
            .await;
        match r {
            Ok((recorded, update)) => {
                core.metrics.samples.fetch_add(1, Ordering::Relaxed);
                if let Err(e) = recorded {
                    tracing::warn!("recording a trial sample: {e}");
                }
                match update {
                    Ok(Some(up)) => {
                        core.metrics.pb_update(up.duration_ms / 1e3);
                        core.events.send(Event::PbUpdated {
                            p: up.p,
                            loss: up.loss,
                            samples: up.samples,
                            duration_ms: up.duration_ms,
                        });
                    }
                    Ok(None) => {}
                    Err(e) => tracing::debug!("PB update: {e}"),
                }
            }
            Err(e) => {
                tracing::debug!("collector: {e}");
                core.metrics.samples_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}
