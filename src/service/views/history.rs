//! The commanded joints of the last [`HISTORY`] views the arm was left at (looks, poses,
//! presets, relative moves) and the last instruction, for "back" and "again". In memory:
//! after a restart there is nothing to go back to.

use std::collections::VecDeque;
use std::sync::Mutex;

use crate::arm::N_CONTROLLED;
use crate::service::ServiceError;

/// Views "back" can walk.
pub const HISTORY: usize = 20;

#[derive(Debug, Default)]
struct HistoryState {
    views: VecDeque<[f64; N_CONTROLLED]>,
    last_instruction: Option<String>,
    last_direct: Option<std::time::Instant>,
}

/// The views the arm was left at, newest last, and the last instruction.
#[derive(Debug, Default)]
pub struct ViewHistory {
    inner: Mutex<HistoryState>,
}

impl ViewHistory {
    /// The arm was left at `u`.
    pub fn visited(&self, u: [f64; N_CONTROLLED]) {
        let mut h = self.inner.lock().expect("view history");
        if h.views.back() != Some(&u) {
            h.views.push_back(u);
        }
        while h.views.len() > HISTORY {
            h.views.pop_front();
        }
    }

    /// The view before the present one, which becomes the present one.
    pub fn back(&self) -> Result<[f64; N_CONTROLLED], ServiceError> {
        let mut h = self.inner.lock().expect("view history");
        if h.views.len() < 2 {
            return Err(ServiceError::NotFound(
                "there is no earlier view to go back to (the history starts empty after a restart)".into(),
            ));
        }
        h.views.pop_back();
        Ok(*h.views.back().expect("two views"))
    }

    pub fn set_last_instruction(&self, text: &str) {
        self.inner.lock().expect("view history").last_instruction = Some(text.to_string());
    }

    pub fn last_instruction(&self) -> Option<String> {
        self.inner.lock().expect("view history").last_instruction.clone()
    }

    /// A person asked for a view or pose now (watches give way for a while).
    pub fn touch_direct(&self) {
        self.inner.lock().expect("view history").last_direct = Some(std::time::Instant::now());
    }

    /// How long ago a person last asked for a view or pose.
    pub fn since_direct(&self) -> Option<std::time::Duration> {
        self.inner.lock().expect("view history").last_direct.map(|t| t.elapsed())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn back_walks_the_history() {
        let h = ViewHistory::default();
        assert!(h.back().is_err());
        for k in 0..(HISTORY + 5) {
            h.visited([k as f64, 0.0, 0.0, 0.0]);
        }
        assert_eq!(h.back().unwrap()[0], (HISTORY + 3) as f64);
        assert_eq!(h.back().unwrap()[0], (HISTORY + 2) as f64);
        for _ in 0..(HISTORY - 3) {
            h.back().unwrap();
        }
        assert!(h.back().is_err());
    }
}
