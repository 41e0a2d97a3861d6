//! The simulator: scenes, the arm physics, the renderer.
