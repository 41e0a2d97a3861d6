//! What the service signals without being asked: the status LED's background state, and
//! an event for each damaged file the brain moved to quarantine.
//!
//! The LED shows privacy mode over everything else, learning while a model trains or a trial is recorded, the error colour
//! while the camera is offline, idle otherwise; the arm actor (`service::actors::arm`) shows the
//! moving colour over idle and the error colour while the joints cannot be read.

use std::sync::Arc;
use std::time::Duration;

use super::events::Event;
use super::Core;
use crate::arm::LedState;
use crate::camera::CameraStatus;

/// How often the state is looked at.
const PERIOD: Duration = Duration::from_millis(200);

/// The background LED state for what the service is doing now.
pub fn indicator_state(core: &Core) -> LedState {
    let camera_down = core.camera.status().0 != CameraStatus::Online;
    let learning = core.brain.is_training() || core.motion.mode().borrow().trial.is_some();
    if core.privacy.is_on() {
        LedState::Privacy
    } else if camera_down {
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
    let mut reported = 0;
    loop {
        core.arm.set_indicator(indicator_state(&core));
        let quarantined = core.brain.view().quarantined;
        for entry in quarantined.iter().skip(reported) {
            tracing::debug!("quarantined: {entry}");
            core.events.send(Event::Quarantined { entry: entry.clone() });
        }
        reported = reported.max(quarantined.len());
        tokio::select! {
            _ = tokio::time::sleep(PERIOD) => {}
            _ = super::stopped(&mut shutdown) => return,
        }
    }
}
