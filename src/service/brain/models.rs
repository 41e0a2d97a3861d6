//! Model versions: what each checkpoint was trained on, its figures, and when and why it
//! became active.
//!
//! - A **card** per trained model, `<model.dir>/<name>.model.json`, written (atomically)
//!   when its training ends: the trials, the final loss, the time it took.
//! - The **activations**, `<model.dir>/activations.json` (atomically, the last
//!   [`KEEP_ACTIVATIONS`]): every model made active, when, and why (the first start's
//!   bootstrap, the configured or newest model at a start, asked through the API, a
//!   rollback). `POST /models/rollback` activates the model that was active before the
//!   present one.
//!
//! Every activation goes through [`activate`]: the brain, the `model_activated` event and
//! the record.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::service::brain::TrainOutcome;
use crate::service::events::Event;
use crate::service::{Core, ServiceError};

/// Activations kept.
pub const KEEP_ACTIVATIONS: usize = 100;

/// What a model was trained on and how it went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ModelCard {
    pub name: String,
    /// When its training ended, Unix seconds.
    pub trained_at: f64,
    pub trials: Vec<String>,
    pub final_loss: f64,
    pub duration_s: f64,
    /// A retraining candidate's gate: figures, decision and why (`service::brain::retrain`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retrain: Option<crate::service::brain::retrain::RetrainRecord>,
}

/// A model made active.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Activation {
    pub model: String,
    /// Unix seconds.
    pub at: f64,
    pub reason: String,
}

/// One model in `GET /models`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct ModelVersion {
    pub name: String,
    pub active: bool,
    /// Whether its checkpoint exists (it can be activated).
    pub available: bool,
    /// Its card (absent for checkpoints trained elsewhere, e.g. by `gaze train`).
    pub card: Option<ModelCard>,
    /// When it was made active, newest first.
    pub activations: Vec<Activation>,
}

fn card_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.model.json"))
}

fn activations_path(dir: &Path) -> PathBuf {
    dir.join("activations.json")
}

/// Writes the card of a model that was just trained.
pub fn write_card(dir: &Path, m: &TrainOutcome) {
    save_card(
        dir,
        &ModelCard {
            name: m.name.clone(),
            trained_at: crate::service::jobs::unix_now(),
            trials: m.trials.clone(),
            final_loss: m.final_loss,
            duration_s: m.duration_s,
            retrain: None,
        },
    );
}

/// Writes (or replaces) a model's card.
pub fn save_card(dir: &Path, card: &ModelCard) {
    let m = card;
    let bytes = serde_json::to_vec_pretty(card).expect("serializes");
    if let Err(e) = crate::store::write_atomic(&card_path(dir, &m.name), &bytes) {
        tracing::warn!("model {}: its card was not written: {e}", m.name);
    }
}

/// A model's card, if it has one.
pub fn card(dir: &Path, name: &str) -> Option<ModelCard> {
    serde_json::from_slice(&std::fs::read(card_path(dir, name)).ok()?).ok()
}

/// The activations, oldest first (none when the file is missing or damaged).
pub fn activations(dir: &Path) -> Vec<Activation> {
    std::fs::read(activations_path(dir)).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default()
}

/// One writer of the activations at a time (their file is read, changed and replaced).
static RECORDING: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn record(dir: &Path, model: &str, reason: &str) {
    let _one_at_a_time = RECORDING.lock().unwrap_or_else(|e| e.into_inner());
    let mut a = activations(dir);
    a.push(Activation { model: model.into(), at: crate::service::jobs::unix_now(), reason: reason.into() });
    let drop = a.len().saturating_sub(KEEP_ACTIVATIONS);
    a.drain(..drop);
    if let Err(e) =
        crate::store::write_atomic(&activations_path(dir), &serde_json::to_vec_pretty(&a).expect("serializes"))
    {
        tracing::warn!("the activation of {model} was not recorded: {e}");
    }
}

/// Records `model` as active unless the record says so already (a model the brain had
/// active before the service asked for one).
pub fn note_active(dir: &Path, model: &str, reason: &str) {
    if activations(dir).last().is_none_or(|a| a.model != model) {
        record(dir, model, reason);
    }
}

/// One activation at a time: the brain's order and the record's agree.
static ACTIVATING: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Makes `name` the active model: the brain, the event, the record.
pub async fn activate(core: &Core, name: &str, reason: &str) -> Result<(), ServiceError> {
    let _one_at_a_time = ACTIVATING.lock().await;
    let n = name.to_string();
    core.brain.call(move |b| b.activate(&n)).await??;
    core.events.send(Event::ModelActivated { model: name.to_string() });
    record(&core.cfg.model.dir, name, reason);
    tracing::info!("activated model {name} ({reason})");
    Ok(())
}

/// The model active before the present one that still exists, if any.
pub fn previous(dir: &Path, active: Option<&str>, known: &[String]) -> Option<String> {
    let a = activations(dir);
    // The newest activation of the present model, then the newest other before it.
    let upto = match active {
        Some(cur) => a.iter().rposition(|x| x.model == cur).unwrap_or(a.len()),
        None => a.len(),
    };
    a[..upto]
        .iter()
        .rev()
        .find(|x| Some(x.model.as_str()) != active && known.contains(&x.model))
        .map(|x| x.model.clone())
}

/// Every model, with its card and activations; then the retraining candidates that are
/// no model any more (rejected by the gate, or retired by `retrain.keep_versions`), whose
/// cards stay as the record of what was tried (`available` false).
pub fn versions(dir: &Path, active: Option<&str>, known: &[String]) -> Vec<ModelVersion> {
    let a = activations(dir);
    let mut out: Vec<ModelVersion> = known
        .iter()
        .map(|n| ModelVersion {
            name: n.clone(),
            active: Some(n.as_str()) == active,
            available: true,
            card: card(dir, n),
            activations: a.iter().rev().filter(|x| &x.model == n).cloned().collect(),
        })
        .collect();
    let mut gone: Vec<ModelCard> =
        cards(dir).into_iter().filter(|c| c.retrain.is_some() && !known.contains(&c.name)).collect();
    gone.sort_by(|x, y| x.trained_at.total_cmp(&y.trained_at));
    out.extend(gone.into_iter().map(|c| ModelVersion {
        name: c.name.clone(),
        active: false,
        available: false,
        activations: a.iter().rev().filter(|x| x.model == c.name).cloned().collect(),
        card: Some(c),
    }));
    out
}

/// Every card in `dir`.
pub fn cards(dir: &Path) -> Vec<ModelCard> {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let f = e.file_name().to_str()?.to_string();
            let name = f.strip_suffix(".model.json")?;
            card(dir, name)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rollback_goes_to_the_model_active_before_and_cards_are_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let known: Vec<String> = ["a", "b", "c"].map(String::from).to_vec();
        assert_eq!(previous(d, None, &known), None);
        for (m, why) in [("a", "bootstrap"), ("b", "asked"), ("a", "asked"), ("c", "asked")] {
            record(d, m, why);
        }
        assert_eq!(previous(d, Some("c"), &known).as_deref(), Some("a"));
        // After a rollback to a, the one before a's newest activation is b.
        record(d, "a", "rollback");
        assert_eq!(previous(d, Some("a"), &known).as_deref(), Some("c"));
        // A model that is gone is skipped.
        assert_eq!(previous(d, Some("a"), &["a".to_string(), "b".to_string()]).as_deref(), Some("b"));
        write_card(
            d,
            &TrainOutcome { name: "b".into(), trials: vec!["E0-B0".into()], final_loss: 1.5, duration_s: 3.0 },
        );
        let v = versions(d, Some("a"), &known);
        assert_eq!(v[1].card.as_ref().unwrap().trials, vec!["E0-B0".to_string()]);
        assert!(v[0].active && v[0].activations.len() == 3 && v[0].activations[0].reason == "rollback");
        std::fs::write(activations_path(d), b"{oops").unwrap();
        assert!(activations(d).is_empty(), "a damaged record reads as none");
    }
}
