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

use crate::service::brain::TrainedPb;
use crate::service::events::Event;
use crate::service::Core;

/// `[room]`: when the room counts as changed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoomConfig {
    /// PB updates in a row nearest the same trained state before p counts as settled there.
    pub settle_updates: usize,
    /// Mean NLL above which the room looks like no trained state. Unset (the default):
    /// the active model's own threshold, calibrated on its training data's held-out parts
    /// at activation (`brain::Novelty`); set it to override that for your room.
    pub unfamiliar_nll: Option<f64>,
    /// How long the room must look like no trained state before it counts as new
    /// (`room.novel`), seconds. Default 60: a few updates after a lamp is switched on
    /// should not count.
    pub novel_after_s: f64,
}

impl Default for RoomConfig {
    fn default() -> Self {
        RoomConfig { settle_updates: 3, unfamiliar_nll: None, novel_after_s: 60.0 }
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
        if !(self.novel_after_s.is_finite() && (0.0..=86_400.0).contains(&self.novel_after_s)) {
            return Err(format!("room.novel_after_s {} must be within 0–86400 seconds", self.novel_after_s));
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
    /// False once the room has looked like no trained state for `room.novel_after_s`.
    pub familiar: bool,
    /// The trained state whose p_k explains the buffer best, and its mean NLL there.
    pub best_trained: Option<String>,
    pub best_trained_nll: Option<f64>,
    /// The threshold in use: `room.unfamiliar_nll`, else the model's calibrated one.
    pub threshold: Option<f64>,
}

/// The room sensor's logic, fed with PB events.
#[derive(Debug)]
pub struct RoomWatcher {
    cfg: RoomConfig,
    state: RoomState,
    streak: Option<(String, usize)>,
    /// Since when (seconds, the caller's clock) the fit has been above the threshold.
    above_since: Option<f64>,
}

/// How the room fits the active model after an update.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Fit {
    /// Mean NLL of the buffer at the online p.
    pub familiarity: Option<f64>,
    pub best_trained: Option<String>,
    pub best_trained_nll: Option<f64>,
    /// The model's calibrated threshold.
    pub calibrated: Option<f64>,
}

fn nearest(p: &[f32], trained: &[TrainedPb]) -> Option<String> {
    let d = |t: &TrainedPb| t.p.iter().zip(p).map(|(a, b)| f64::from(a - b).powi(2)).sum::<f64>();
    trained.iter().filter(|t| t.p.len() == p.len()).min_by(|a, b| d(a).total_cmp(&d(b))).map(|t| t.trial.clone())
}

impl RoomWatcher {
    pub fn new(cfg: RoomConfig) -> RoomWatcher {
        RoomWatcher {
            cfg,
            state: RoomState { familiar: true, ..RoomState::default() },
            streak: None,
            above_since: None,
        }
    }

    pub fn state(&self) -> &RoomState {
        &self.state
    }

    /// A new model (or p reset): nothing is known about the room under it yet.
    pub fn forget(&mut self) {
        self.state = RoomState { familiar: true, ..RoomState::default() };
        self.streak = None;
        self.above_since = None;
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

    /// A new fit at time `now_s`. The room turns unfamiliar — `room.changed` with
    /// `familiar: false`, and `room.novel` — once even the better of the online p and the
    /// best trained p_k has explained the buffer worse than the threshold for
    /// `room.novel_after_s`; familiar again (`room.changed`) as soon as one explains it
    /// within the threshold.
    pub fn observe_fit(&mut self, fit: &Fit, now_s: f64) -> Vec<Event> {
        let Some(loss) = fit.familiarity.filter(|l| l.is_finite()) else { return vec![] };
        self.state.familiarity = Some(loss);
        self.state.best_trained = fit.best_trained.clone();
        self.state.best_trained_nll = fit.best_trained_nll;
        self.state.threshold = self.cfg.unfamiliar_nll.or(fit.calibrated);
        let Some(limit) = self.state.threshold else { return vec![] };
        let best = fit.best_trained_nll.filter(|b| b.is_finite()).map_or(loss, |b| b.min(loss));
        if best <= limit {
            self.above_since = None;
            if self.state.familiar {
                return vec![];
            }
            self.state.familiar = true;
            return vec![Event::RoomChanged {
                previous: self.state.trial.clone(),
                trial: self.state.trial.clone(),
                familiar: true,
                familiarity: Some(loss),
                reason: format!("the room looks familiar again: mean NLL {best:.3} ≤ {limit:.3}"),
            }];
        }
        let since = *self.above_since.get_or_insert(now_s);
        if !self.state.familiar || now_s - since < self.cfg.novel_after_s {
            return vec![];
        }
        self.state.familiar = false;
        let reason =
            format!("the room looks like no trained state: mean NLL {best:.3} > {limit:.3} for {:.0} s", now_s - since);
        vec![
            Event::RoomChanged {
                previous: self.state.trial.clone(),
                trial: self.state.trial.clone(),
                familiar: false,
                familiarity: Some(loss),
                reason: reason.clone(),
            },
            Event::RoomNovel {
                familiarity: loss,
                best_trained: fit.best_trained.clone(),
                best_trained_nll: fit.best_trained_nll,
                threshold: limit,
                for_s: now_s - since,
            },
        ]
    }
}

/// Runs the room sensor until shutdown: reads the PB events, publishes the state on
/// `state`, and sends `room.changed` events.
pub async fn run(core: Arc<Core>, mut events: broadcast::Receiver<Event>, state: watch::Sender<RoomState>) {
    let mut w = RoomWatcher::new(core.cfg.room.clone());
    let mut shutdown = core.shutdown.clone();
    // The fit is read after each accepted update and every few seconds besides: a
    // converged p's updates are rejected (no event), and a room put back must read as
    // familiar again all the same.
    let mut tick = tokio::time::interval(std::time::Duration::from_secs(3));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let fit_of = |core: &Core, loss: Option<f64>| {
        let view = core.brain.view();
        let fit = Fit {
            familiarity: view.pb.familiarity.or(loss),
            best_trained: view.pb.best_trained.clone(),
            best_trained_nll: view.pb.best_trained_nll,
            calibrated: view.pb.novelty.as_ref().map(|n| n.threshold_for(view.pb.buffer_len)),
        };
        (view, fit)
    };
    let mut last_fit = Fit::default();
    loop {
        let e = tokio::select! {
            e = events.recv() => e,
            _ = tick.tick() => {
                let (_, fit) = fit_of(&core, None);
                if fit != last_fit && fit.familiarity.is_some() {
                    for c in w.observe_fit(&fit, core.uptime(tokio::time::Instant::now())) {
                        if let Event::RoomChanged { reason, .. } = &c {
                            tracing::info!("room: {reason}");
                        }
                        core.events.send(c);
                    }
                    last_fit = fit;
                    state.send_replace(w.state().clone());
                }
                continue;
            }
            _ = crate::service::stopped(&mut shutdown) => return,
        };
        let e = match e {
            Ok(e) => e,
            // A missed PB update only delays the sensor by one update.
            Err(broadcast::error::RecvError::Lagged(_)) => continue,
            Err(broadcast::error::RecvError::Closed) => return,
        };
        let changes = match &e {
            Event::PbUpdated { p, loss, .. } => {
                let (view, fit) = fit_of(&core, Some(*loss));
                let mut c = vec![w.observe_p(p, &view.trained, false)];
                c.extend(w.observe_fit(&fit, core.uptime(tokio::time::Instant::now())).into_iter().map(Some));
                last_fit = fit;
                c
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
            if let Event::RoomChanged { reason, .. } = &c {
                tracing::info!("room: {reason}");
            }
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
    fn the_room_turns_new_after_its_fit_stays_above_the_threshold_for_a_while() {
        let mut w = RoomWatcher::new(RoomConfig { novel_after_s: 30.0, ..RoomConfig::default() });
        let fit = |online: f64, best: f64| Fit {
            familiarity: Some(online),
            best_trained: Some("E0".into()),
            best_trained_nll: Some(best),
            calibrated: Some(2.0),
        };
        assert!(w.observe_fit(&fit(1.0, 1.2), 0.0).is_empty());
        // Above at the online p but a trained p_k still explains it: familiar.
        assert!(w.observe_fit(&fit(3.0, 1.5), 1.0).is_empty());
        // Both above: not yet new for 30 s; a dip below starts the clock again.
        assert!(w.observe_fit(&fit(3.0, 2.5), 10.0).is_empty());
        assert!(w.observe_fit(&fit(3.0, 2.5), 35.0).is_empty());
        assert!(w.observe_fit(&fit(1.9, 2.5), 36.0).is_empty());
        assert!(w.observe_fit(&fit(3.0, 2.5), 37.0).is_empty());
        let e = w.observe_fit(&fit(3.0, 2.6), 67.0);
        assert!(matches!(e[..], [Event::RoomChanged { familiar: false, .. }, Event::RoomNovel { .. }]), "{e:?}");
        if let Event::RoomNovel { for_s, threshold, .. } = &e[1] {
            assert_eq!((*for_s, *threshold), (30.0, 2.0));
        }
        assert!(!w.state().familiar);
        assert!(w.observe_fit(&fit(3.0, 2.6), 200.0).is_empty(), "once per novel period");
        let back = w.observe_fit(&fit(3.0, 1.0), 201.0);
        assert!(matches!(back[..], [Event::RoomChanged { familiar: true, .. }]), "{back:?}");
        // room.unfamiliar_nll overrides the model's threshold; without either, nothing.
        let mut o =
            RoomWatcher::new(RoomConfig { unfamiliar_nll: Some(5.0), novel_after_s: 0.0, ..RoomConfig::default() });
        assert!(o.observe_fit(&fit(3.0, 2.6), 0.0).is_empty());
        assert_eq!(o.state().threshold, Some(5.0));
        let mut none = RoomWatcher::new(RoomConfig::default());
        assert!(none.observe_fit(&Fit { familiarity: Some(1e9), ..Fit::default() }, 1e6).is_empty());
        assert_eq!(none.state().familiarity, Some(1e9));
    }
}
