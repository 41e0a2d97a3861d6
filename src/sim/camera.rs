//! The simulated camera: renders the sim scene from the arm's actual, deflected pose.

use std::sync::Arc;

use super::SharedWorld;
use crate::camera::{Camera, CameraError, CameraStatus, Frame, SimView};

/// The camera face of a [`crate::sim::SimWorld`].
pub struct SimCamera {
    world: SharedWorld,
    seq: u64,
}

impl SimCamera {
    pub fn new(world: SharedWorld) -> SimCamera {
        SimCamera { world, seq: 0 }
    }
}

impl Camera for SimCamera {
    fn name(&self) -> String {
        "sim".into()
    }

    fn capture(&mut self) -> Result<Frame, CameraError> {
        let mut w = self.world.lock().expect("sim world poisoned");
        let r = w.render();
        self.seq += 1;
        let (width, height) = r.image.dimensions();
        let sim = SimView {
            width,
            height,
            ids: r.ids,
            objects: w.object_names(),
            light: w.env.light,
            person: w.env.person,
            sight_mm: w.sight_distances(),
        };
        Ok(Frame { image: Arc::new(r.image), timestamp: w.now(), seq: self.seq, sim: Some(Arc::new(sim)) })
    }

    fn status(&self) -> CameraStatus {
        CameraStatus::Online
    }
}
