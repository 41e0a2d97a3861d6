//! The tasks that own a device: the arm actor (`arm`), the camera task (`camera`) and
//! the vision-language thread (`vlm`), each reached through a handle and a bounded
//! channel, so nothing blocks the async runtime.

pub mod arm;
pub mod camera;
pub mod vlm;
