//! The parametric bias as a room-state sensor (the paper's PB read the other way round):
//! which trained state (trial) the online p settles nearest, and how familiar the room
//! looks. Familiarity is the mean NLL of the PB ring buffer under the active model at the
//! online p, the loss of the last accepted PB update; it rises when the room no longer
//! looks like any trained state.
//!
//! [`RoomWatcher`] turns the PB events into an [`Event::RoomChanged`] when p settles
//! nearest another trained state than before (for `room.settle_updates` updates in a row,
//! or at once when p jumped to a p_k by the evidence rule), or when the familiarity
//! crosses `room.unfamiliar_nll` either way.

use std::sync::Arc;

use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, watch};
use utoipa::ToSchema;

use super::brain::TrainedPb;
use super::events::Event;
use super::Core;

/// `[room]`: when the room counts as changed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoomConfig {
    /// PB updates in a row nearest the same trained state before p counts as settled there.
    pub settle_updates: usize,
    /// Familiarity (mean NLL) above which the room looks like no trained state. Unset: the
    /// familiarity is reported (MQTT sensor) but never raises `room.changed`; watch it for
    /// a while to choose a value for your room and model.
    pub unfamiliar_nll: Option<f64>,
}

impl Default for RoomConfig {
    fn default() -> Self {
        RoomConfig { settle_updates: 3, unfamiliar_nll: None }
    }
}

impl RoomConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=1000).contains(&self.settle_updates) {
            return Err(format!("room.settle_updates {} must be within 1–1000", self.settle_updates));
        }
        if self.unfamiliar_nll.is_some_and(|v| !v.is_finite()) {
            return Err("room.unfamiliar_nll must be a finite number".into());
        }
        Ok(())
    }
}

/// What the room sensor says now.
#[derive(Debug, Clone, PartialEq, Default, Serialize, ToSchema)]
pub struct RoomState {
    /// The trained state p settled nearest.
    pub trial: Option<String>,
    /// The mean NLL of the ring buffer at the online p (the last accepted update's).
    pub familiarity: Option<f64>,
    /// Whether the familiarity is within `room.unfamiliar_nll` (always true without one).
    pub familiar: bool,
}

/// The room sensor's logic, fed with PB events.
#[derive(Debug)]
pub struct RoomWatcher {
    cfg: RoomConfig,
    state: RoomState,
    streak: Option<(String, usize)>,
}

fn nearest(p: &[f32], trained: &[TrainedPb]) -> Option<String> {
    let d = |t: &TrainedPb| t.p.iter().zip(p).map(|(a, b)| f64::from(a - b).powi(2)).sum::<f64>();
    trained.iter().filter(|t| t.p.len() == p.len()).min_by(|a, b| d(a).total_cmp(&d(b))).map(|t| t.trial.clone())
}

impl RoomWatcher {
    pub fn new(cfg: RoomConfig) -> RoomWatcher {
        RoomWatcher { cfg, state: RoomState { familiar: true, ..RoomState::default() }, streak: None }
    }

    pub fn state(&self) -> &RoomState {
        &self.state
    }

    /// A new model (or p reset): nothing is known about the room under it yet.
    pub fn forget(&mut self) {
        self.state = RoomState { familiar: true, ..RoomState::default() };
        self.streak = None;
    }

    /// p moved (an accepted update; `decisive` when it jumped to a p_k by the evidence
    /// rule, which counts as settled at once). Returns the event when the settled state
    /// changed from a known one.
    pub fn observe_p(&mut self, p: &[f32], trained: &[TrainedPb], decisive: bool) -> Option<Event> {
        let near = nearest(p, trained)?;
        let count = match &self.streak {
            Some((t, n)) if *t == near => n + 1,
            _ => 1,
        };
        let count = if decisive { count.max(self.cfg.settle_updates) } else { count };
        self.streak = Some((near.clone(), count));
        if count < self.cfg.settle_updates || self.state.trial.as_deref() == Some(near.as_str()) {
            return None;
        }
        let previous = self.state.trial.replace(near.clone());
        // The first settled state after a start or a new model is where the room is, not
        // a change.
        previous.as_ref()?;
        Some(Event::RoomChanged {
            previous,
            trial: Some(near.clone()),
            familiar: self.state.familiar,
            familiarity: self.state.familiarity,
            reason: format!("p settled nearest the trained state {near}"),
        })
    }

    /// A new familiarity figure. Returns the event when it crossed the threshold.
    pub fn observe_loss(&mut self, loss: f64) -> Option<Event> {
        if !loss.is_finite() {
            return None;
        }
        self.state.familiarity = Some(loss);
        let limit = self.cfg.unfamiliar_nll?;
        let familiar = loss <= limit;
        if familiar == self.state.familiar {
            return None;
        }
        self.state.familiar = familiar;
        let reason = if familiar {
            format!("the room looks familiar again: mean NLL {loss:.3} ≤ room.unfamiliar_nll {limit}")
        } else {
            format!("the room looks like no trained state: mean NLL {loss:.3} > room.unfamiliar_nll {limit}")
        };
        Some(Event::RoomChanged {
            previous: self.state.trial.clone(),
            trial: self.state.trial.clone(),
            familiar,
            familiarity: Some(loss),
            reason,
        })
    }
}

/// Runs the room sensor until shutdown: reads the PB events, publishes the state on
/// `state`, and sends `room.changed` events.
pub async fn run(core: Arc<Core>, mut events: broadcast::Receiver<Event>, state: watch::Sender<RoomState>) {
    let mut w = RoomWatcher::new(core.cfg.room.clone());
    let mut shutdown = core.shutdown.clone();
    loop {
        let e = tokio::select! {
            e = events.recv() => e,
            _ = super::stopped(&mut shutdown) => return,
        };
        let e = match e {
            Ok(e) => e,
            // A missed PB update only delays the sensor by one update.
            Err(broadcast::error::RecvError::Lagged(_)) => continue,
            Err(broadcast::error::RecvError::Closed) => return,
        };
        let changes = match &e {
            Event::PbUpdated { p, loss, .. } => {
                let trained = core.brain.view().trained;
                vec![w.observe_p(p, &trained, false), w.observe_loss(*loss)]
            }
            Event::PbJumped { p, .. } => {
                let trained = core.brain.view().trained;
                vec![w.observe_p(p, &trained, true)]
            }
            Event::PbReset { .. } | Event::ModelActivated { .. } => {
                w.forget();
                vec![]
            }
            _ => continue,
        };
        for c in changes.into_iter().flatten() {
            tracing::info!("room: {}", if let Event::RoomChanged { reason, .. } = &c { reason.as_str() } else { "" });
            core.events.send(c);
        }
        state.send_replace(w.state().clone());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trained() -> Vec<TrainedPb> {
        ["E0", "E1"]
            .iter()
            .zip([[-1.0f32, 0.0], [1.0, 0.0]])
            .map(|(n, p)| TrainedPb { trial: n.to_string(), labels: Default::default(), p: p.to_vec() })
            .collect()
    }

    #[test]
    fn a_change_needs_p_to_settle_nearest_another_state() {
        let mut w = RoomWatcher::new(RoomConfig::default());
        let t = trained();
        // The first settled state is the baseline, not a change.
        for _ in 0..3 {
            assert_eq!(w.observe_p(&[-0.9, 0.1], &t, false), None);
        }
        assert_eq!(w.state().trial.as_deref(), Some("E0"));
        // Two updates near E1, one back near E0, then three near E1.
        assert_eq!(w.observe_p(&[0.8, 0.0], &t, false), None);
        assert_eq!(w.observe_p(&[0.8, 0.0], &t, false), None);
        assert_eq!(w.observe_p(&[-0.8, 0.0], &t, false), None);
        assert_eq!(w.observe_p(&[0.8, 0.0], &t, false), None);
        assert_eq!(w.observe_p(&[0.8, 0.0], &t, false), None);
        let Some(Event::RoomChanged { previous, trial, .. }) = w.observe_p(&[0.9, 0.0], &t, false) else {
            panic!("no change")
        };
        assert_eq!((previous.as_deref(), trial.as_deref()), (Some("E0"), Some("E1")));
        // A jump by the evidence rule counts at once.
        assert!(w.observe_p(&[-1.0, 0.0], &t, true).is_some());
    }

    #[test]
    fn familiarity_crossings_are_changes_both_ways() {
        let mut w = RoomWatcher::new(RoomConfig { settle_updates: 3, unfamiliar_nll: Some(2.0) });
        assert_eq!(w.observe_loss(1.0), None);
        let Some(Event::RoomChanged { familiar, .. }) = w.observe_loss(2.5) else { panic!("no change") };
        assert!(!familiar);
        assert_eq!(w.observe_loss(3.0), None);
        assert!(matches!(w.observe_loss(1.5), Some(Event::RoomChanged { familiar: true, .. })));
        let mut off = RoomWatcher::new(RoomConfig::default());
        assert_eq!(off.observe_loss(1e9), None);
        assert_eq!(off.state().familiarity, Some(1e9));
    }
}
