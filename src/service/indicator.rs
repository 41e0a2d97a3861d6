//! The status LED's background state: what the arm's LED shows while the arm stands still
//! and can be read. Learning while a model trains or a trial is recorded, the error colour
//! while the camera is offline, idle otherwise; the arm actor shows the moving colour over
//! idle and the error colour while the joints cannot be read (`service::arm`).

use std::sync::Arc;
use std::time::Duration;

use super::Core;
use crate::arm::LedState;
use crate::camera::CameraStatus;

/// How often the state is looked at.
const PERIOD: Duration = Duration::from_millis(200);

/// The background LED state for what the service is doing now.
pub fn indicator_state(core: &Core) -> LedState {
    let camera_down = core.camera.status().0 != CameraStatus::Online;
    let learning = core.brain.is_training() || core.motion.mode().borrow().trial.is_some();
    if camera_down {
        LedState::Error
    } else if learning {
        LedState::Learning
    } else {
        LedState::Idle
    }
}

/// Runs until shutdown.
pub async fn run(core: Arc<Core>) {
    let mut shutdown = core.shutdown.clone();
    loop {
        core.arm.set_indicator(indicator_state(&core));
        tokio::select! {
            _ = tokio::time::sleep(PERIOD) => {}
            _ = super::stopped(&mut shutdown) => return,
        }
    }
}
