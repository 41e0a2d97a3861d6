//! The simulated low-rigidity arm behind the [`Arm`] trait.

use super::SharedWorld;
use crate::arm::{Arm, ArmError, ArmStatus, JointLimits, JointTarget};

/// The arm face of a [`crate::sim::SimWorld`].
pub struct SimArm {
    world: SharedWorld,
    limits: JointLimits,
}

impl SimArm {
    pub fn new(world: SharedWorld, limits: JointLimits) -> SimArm {
        SimArm { world, limits }
    }
}

impl Arm for SimArm {
    fn name(&self) -> String {
        "sim".into()
    }

    fn set_power(&mut self, on: bool) -> Result<(), ArmError> {
        let mut w = self.world.lock().expect("sim world poisoned");
        w.sync();
        w.joints.powered = on;
        if !on {
            // Unpowered servos stop where they are.
            w.joints.target = w.joints.motor;
        }
        Ok(())
    }

    fn send_target(&mut self, target: &JointTarget, speed: u8) -> Result<(), ArmError> {
        // Checked again here: whatever the caller, the arm never leaves its limits.
        self.limits.check(&target.controlled())?;
        let mut w = self.world.lock().expect("sim world poisoned");
        if !w.joints.powered {
            return Err(ArmError::PoweredOff);
        }
        w.sync();
        w.joints.target = *target.angles();
        w.joints.speed = w.physics.top_speed_deg_s * f64::from(speed.clamp(1, 100)) / 100.0;
        Ok(())
    }

    fn read_angles(&mut self) -> Result<[f64; 6], ArmError> {
        Ok(self.world.lock().expect("sim world poisoned").measured_angles())
    }

    fn is_moving(&mut self) -> Result<bool, ArmError> {
        let mut w = self.world.lock().expect("sim world poisoned");
        w.sync();
        Ok(w.joints.is_moving())
    }

    fn stop(&mut self) -> Result<(), ArmError> {
        let mut w = self.world.lock().expect("sim world poisoned");
        w.sync();
        w.joints.target = w.joints.motor;
        Ok(())
    }

    fn status(&self) -> ArmStatus {
        ArmStatus::Online
    }
}
