//! One owner of the model, the PB updater and the view controller, for the thread that
//! owns the tch state.

use super::{ControlConfig, ControlResult, Observed, PbConfig, PbUpdater, Spnpb, SpnpbError, ViewController};
use crate::arm::JointLimits;
use crate::store::Sample;

/// The model with its online PB updater and view controller. Not `Sync` (tch tensors are
/// not): keep it on one thread and send it requests.
pub struct OnlineModel {
    model: Spnpb,
    pb_cfg: PbConfig,
    updater: Option<PbUpdater>,
    controller: ViewController,
}

impl OnlineModel {
    /// Builds the updater (PB models only; p starts at 0) and the controller.
    pub fn new(
        model: Spnpb,
        pb: PbConfig,
        control: ControlConfig,
        limits: JointLimits,
    ) -> Result<OnlineModel, SpnpbError> {
        let updater = if model.net_config().parametric_bias { Some(PbUpdater::new(&model, pb.clone())?) } else { None };
        Ok(OnlineModel { model, pb_cfg: pb, updater, controller: ViewController::new(control, limits)? })
    }

    pub fn model(&self) -> &Spnpb {
        &self.model
    }
    /// The PB updater (`None` for a model without parametric bias).
    pub fn updater(&self) -> Option<&PbUpdater> {
        self.updater.as_ref()
    }
    pub fn updater_mut(&mut self) -> Option<&mut PbUpdater> {
        self.updater.as_mut()
    }
    /// The model and the PB updater at once (to change the updater with the model at hand).
    pub fn parts_mut(&mut self) -> (&Spnpb, Option<&mut PbUpdater>) {
        (&self.model, self.updater.as_mut())
    }
    pub fn controller(&self) -> &ViewController {
        &self.controller
    }

    /// The current p (empty without parametric bias).
    pub fn p(&self) -> Vec<f32> {
        self.updater.as_ref().map(PbUpdater::p).unwrap_or_default()
    }

    /// Buffers a sample, applies the evidence rule and, once the buffer is ready,
    /// updates p ([`PbUpdater::observe`]).
    pub fn observe(&mut self, sample: &Sample) -> Result<Observed, SpnpbError> {
        match &mut self.updater {
            Some(u) => u.observe(&self.model, sample),
            None => Ok(Observed::default()),
        }
    }

    /// Sets p to 0.
    pub fn reset_pb(&mut self) -> Result<(), SpnpbError> {
        self.updater.as_mut().ok_or(SpnpbError::NoParametricBias("resetting p"))?.reset_zero();
        Ok(())
    }

    /// Sets p to any value (e.g. one stored with the model).
    pub fn set_pb(&mut self, p: &[f32]) -> Result<(), SpnpbError> {
        let u = self.updater.as_mut().ok_or(SpnpbError::NoParametricBias("setting p"))?;
        u.set_p(&self.model, p)
    }

    /// Sets p to the trained p_k that explains the buffered samples best
    /// ([`PbUpdater::adopt_best_trained`]).
    pub fn adopt_best_trained(&mut self) -> Result<Option<super::EvidenceReport>, SpnpbError> {
        let u = self.updater.as_mut().ok_or(SpnpbError::NoParametricBias("estimating p"))?;
        u.adopt_best_trained(&self.model)
    }

    /// Chooses a view under another PB than the present one (e.g. a trained p_k the newest
    /// samples favour), away from the views `exclude`.
    pub fn look_with_pb(&mut self, q: &[f32], p: &[f32], exclude: &[[f64; 4]]) -> Result<ControlResult, SpnpbError> {
        self.controller.look_excluding(&self.model, q, p, exclude)
    }

    /// Sets p to the learned p_k of a training trial.
    pub fn reset_pb_to_trial(&mut self, trial: &str) -> Result<(), SpnpbError> {
        let u = self.updater.as_mut().ok_or(SpnpbError::NoParametricBias("resetting p"))?;
        u.reset_to_trial(&self.model, trial)
    }

    /// Chooses a view for the instruction embedding `q` under the current p.
    pub fn look(&mut self, q: &[f32]) -> Result<ControlResult, SpnpbError> {
        self.look_excluding(q, &[])
    }

    /// Chooses a view away from the views `exclude` already tried for the same
    /// instruction ([`ViewController::look_excluding`]).
    pub fn look_excluding(&mut self, q: &[f32], exclude: &[[f64; 4]]) -> Result<ControlResult, SpnpbError> {
        let p = self.p();
        self.controller.look_excluding(&self.model, q, &p, exclude)
    }

    /// Swaps in a new model (e.g. after retraining); p restarts at 0 with an empty buffer.
    pub fn replace_model(&mut self, model: Spnpb) -> Result<(), SpnpbError> {
        self.updater =
            if model.net_config().parametric_bias { Some(PbUpdater::new(&model, self.pb_cfg.clone())?) } else { None };
        self.model = model;
        self.controller.invalidate();
        Ok(())
    }
}
