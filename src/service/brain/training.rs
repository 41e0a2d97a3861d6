//! One training orchestration for `POST /train` and the first-start bootstrap: a job in
//! the table, progress in the log, the job and the WebSocket, the outcome as an event. The
//! run goes on its own thread beside the active model (`BrainHandle::train`), so looks
//! keep working with that model meanwhile.

use std::sync::Arc;

use crate::service::brain::{TrainOutcome, TrainProgress, TrainRequest};
use crate::service::events::Event;
use crate::service::jobs::JobKind;
use crate::service::{Core, ServiceError};

/// Creates the job of a training run; `what` names it in the table ("train x",
/// "train x (bootstrap)").
pub fn create_job(core: &Core, what: String) -> u64 {
    core.jobs.create(JobKind::Train, what)
}

/// Runs training job `id` to its end and records the outcome; `also` sees every epoch's
/// progress too.
pub async fn run(
    core: &Arc<Core>,
    id: u64,
    req: TrainRequest,
    mut also: impl FnMut(&TrainProgress) + Send + 'static,
) -> Result<TrainOutcome, ServiceError> {
    core.jobs.running(id, "training");
    let name = req.name.clone();
    let progress_core = core.clone();
    let model = name.clone();
    let r = core
        .brain
        .train(req, move |p| {
            // Every epoch is in the job's progress (API, page); the log gets one line in 25.
            if p.epoch == 1 || p.epoch % 25 == 0 {
                tracing::info!("training {model}: epoch {}/{}, loss {:.4}", p.epoch, p.epochs, p.loss);
            } else {
                tracing::debug!("training {model}: epoch {}/{}, loss {:.4}", p.epoch, p.epochs, p.loss);
            }
            progress_core.report_training(id, &model, p);
            also(p);
            if progress_core.jobs.cancel_requested(id) {
                std::ops::ControlFlow::Break(())
            } else {
                std::ops::ControlFlow::Continue(())
            }
        })
        .await;
    let r = match r {
        Ok(Ok(m)) => Ok(m),
        Ok(Err(e)) => Err(ServiceError::from(e)),
        Err(e) => Err(ServiceError::from(e)),
    };
    match &r {
        Ok(m) => {
            tracing::info!("model {} trained on {} trial(s) in {:.1} s", m.name, m.trials.len(), m.duration_s);
            crate::service::brain::models::write_card(&core.cfg.model.dir, m);
            core.events.send(Event::TrainingDone { job: id, model: m.name.clone(), final_loss: m.final_loss });
            core.jobs.done(id, serde_json::to_value(m).unwrap_or_default());
        }
        Err(e) => {
            core.events.send(Event::TrainingFailed { job: id, model: name, message: e.to_string() });
            core.jobs.failed(id, e.code(), e.to_string());
        }
    }
    r
}

/// Starts training job `id` in the background.
pub fn spawn(core: Arc<Core>, id: u64, req: TrainRequest) {
    tokio::spawn(async move {
        let _ = run(&core, id, req, |_| {}).await;
    });
}
