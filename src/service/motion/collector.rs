//! The collector: at `service.collect_hz` (the paper's 10 Hz) it samples the arm while it
//! holds a target, settled, as the training collection does (`crate::collect`): u is the
//! commanded target, θ the measured angles, τ the nominal geometric model's at θ, v the
//! VLM's embedding of a frame whose capture began after the arm settled. A sample taken
//! in transit would pair u with a view from somewhere on the way (measured on the first
//! daemon: a median of 62° between u and θ), so none is. At most
//! `service.samples_per_pose` samples are taken per target: an arm resting at one view
//! adds no more. Samples go to the brain's PB updater, and to the trial being recorded or
//! else to the live data (`live`).

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use tokio::time::{Instant, MissedTickBehavior};

use crate::service::brain::CollectedSample;
use crate::service::Core;

/// A frame older than this is not paired with the present joints.
const MAX_FRAME_AGE: Duration = Duration::from_millis(500);

/// Runs until shutdown.
pub async fn run(core: Arc<Core>) {
    let mut shutdown = core.shutdown.clone();
    let mode = core.motion.mode();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / core.cfg.service.collect_hz));
    tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let settle = Duration::from_millis(core.cfg.service.settle_ms);
    let per_pose = core.cfg.service.samples_per_pose;
    // (motion id, samples taken at it)
    let mut taken = (u64::MAX, 0usize);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = crate::service::stopped(&mut shutdown) => return,
        }
        let arm = core.arm.snapshot();
        if !arm.online() || arm.moving {
            continue;
        }
        let (Some(u), Some(measured), Some(still)) = (arm.commanded, arm.measured, arm.still_since) else { continue };
        let settled = still + settle;
        if Instant::now() < settled {
            continue;
        }
        if taken.0 != arm.motion_id {
            taken = (arm.motion_id, 0);
        }
        if taken.1 >= per_pose {
            continue;
        }
        let Some(shot) = core
            .camera
            .latest()
            .filter(|c| !c.private && c.requested >= settled && c.requested.elapsed() <= MAX_FRAME_AGE)
        else {
            continue;
        };
        let v = match core.vlm.embed_frame(shot.frame.clone()).await {
            Ok(v) => v,
            Err(e) => {
                tracing::debug!("collector: {e}");
                core.metrics.samples_dropped.fetch_add(1, Ordering::Relaxed);
                continue;
            }
        };
        // The arm may have left while the frame was embedded.
        let now = core.arm.snapshot();
        if now.motion_id != arm.motion_id || now.moving {
            continue;
        }
        taken.1 += 1;
        let q = measured.map(f64::to_radians);
        let sample = CollectedSample {
            t: core.uptime(shot.requested),
            u,
            theta: [measured[0], measured[1], measured[2], measured[3]],
            tau: core.arm_model.gravity_torques(&q),
            v,
        };
        let record = mode.borrow().trial.is_some();
        if !record {
            // A recorded trial keeps its own samples.
            core.live.offer(&sample, core.room.borrow().trial.clone());
        }
        let r = core
            .brain
            .call(move |b| {
                let recorded = if record { b.record_sample(&sample) } else { Ok(()) };
                (recorded, b.push_sample(&sample))
            })
            .await;
        match r {
            Ok((recorded, step)) => {
                core.metrics.samples.fetch_add(1, Ordering::Relaxed);
                if let Err(e) = recorded {
                    tracing::warn!("recording a trial sample: {e}");
                }
                match step {
                    Ok(step) => crate::service::motion::report_pb_step(&core, &step),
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
