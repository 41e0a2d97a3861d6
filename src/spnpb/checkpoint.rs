//! Checkpoints: one safetensors file with the weights (`net.l{i}.weight|bias`), the PB
//! table (`pb.table` [K, N_p]), the normalization (`norm.{u,s}_{mean,std}`), and in the
//! header metadata the format, model version, N_v, training configuration (JSON) and trial
//! names (JSON). Written atomically (temporary file, fsync, rename).

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use tch::{Kind, Tensor};

use super::train::fresh_net;
use super::{Normalization, PbTable, Spnpb, SpnpbError, TrainConfig};
use crate::store::{write_atomic, N_TAU, N_U};

/// Version of the checkpoint layout and network definition; bumped whenever a checkpoint
/// of an older version would be read wrongly.
pub const MODEL_VERSION: u32 = 1;
const FORMAT: &str = "gaze-spnpb";

fn f32_bytes(t: &Tensor) -> Result<Vec<u8>, SpnpbError> {
    let v: Vec<f32> = Vec::try_from(t.detach().to_kind(Kind::Float).reshape([-1]))?;
    Ok(v.iter().flat_map(|x| x.to_le_bytes()).collect())
}

impl Spnpb {
    /// Writes the model to `path` (atomically; parent folders are created).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), SpnpbError> {
        let path = path.as_ref();
        let err = |why: String| SpnpbError::Checkpoint { path: path.display().to_string(), why };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| err(format!("cannot create {}: {e}", dir.display())))?;
        }
        let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        for (name, t) in self.vs.variables() {
            let shape = t.size().iter().map(|&d| d as usize).collect();
            tensors.push((name, shape, f32_bytes(&t)?));
        }
        if self.net_cfg.parametric_bias {
            let flat: Vec<f32> = self.pb.values.iter().flatten().copied().collect();
            tensors.push((
                "pb.table".into(),
                vec![self.pb.names.len(), self.net_cfg.n_p],
                flat.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ));
        }
        let n = &self.norm;
        for (name, v) in
            [("norm.u_mean", &n.u_mean), ("norm.u_std", &n.u_std), ("norm.s_mean", &n.s_mean), ("norm.s_std", &n.s_std)]
        {
            tensors.push((name.into(), vec![v.len()], v.iter().flat_map(|x| x.to_le_bytes()).collect()));
        }
        let views = tensors
            .iter()
            .map(|(k, shape, b)| {
                TensorView::new(Dtype::F32, shape.clone(), b).map(|v| (k.clone(), v)).map_err(|e| err(format!("{e:?}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let meta = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            ("model_version".to_string(), MODEL_VERSION.to_string()),
            ("n_v".to_string(), self.n_v.to_string()),
            ("config".to_string(), serde_json::to_string(&self.train_cfg).expect("serializes")),
            ("trials".to_string(), serde_json::to_string(&self.pb.names).expect("serializes")),
            ("written_by".to_string(), format!("gaze {}", env!("CARGO_PKG_VERSION"))),
        ]);
        let bytes = safetensors::serialize(views, &Some(meta)).map_err(|e| err(format!("{e:?}")))?;
        write_atomic(path, &bytes)?;
        Ok(())
    }

    /// Reads a model written by [`Spnpb::save`]. Fails with a message naming the mismatch
    /// when the file is not a gaze checkpoint, has another model version, or holds tensors
    /// whose shapes do not fit its configuration.
    pub fn load(path: impl AsRef<Path>) -> Result<Spnpb, SpnpbError> {
        let path = path.as_ref();
        let err = |why: String| SpnpbError::Checkpoint { path: path.display().to_string(), why };
        let buf = std::fs::read(path).map_err(|e| err(format!("cannot read: {e}")))?;
        let st = SafeTensors::deserialize(&buf).map_err(|e| err(format!("not a safetensors file ({e:?})")))?;
        let (_, md) = SafeTensors::read_metadata(&buf).map_err(|e| err(format!("{e:?}")))?;
        let meta = md.metadata().clone().unwrap_or_default();
        let get = |k: &str| {
            meta.get(k).ok_or_else(|| err(format!("header metadata has no {k:?}; not a gaze SPNPB checkpoint")))
        };
        if get("format")? != FORMAT {
            return Err(err(format!("format is {:?}, not a gaze SPNPB checkpoint ({FORMAT:?})", meta["format"])));
        }
        let version = get("model_version")?;
        if version != &MODEL_VERSION.to_string() {
            return Err(err(format!(
                "model version {version}, but this gaze reads model version {MODEL_VERSION}; retrain with `gaze train`"
            )));
        }
        let n_v: usize = get("n_v")?.parse().map_err(|_| err("n_v is not a number".into()))?;
        let mut raw: serde_json::Value = serde_json::from_str(get("config")?)
            .map_err(|e| err(format!("training configuration does not parse: {e}")))?;
        // Checkpoints from before the loss was a setting were all trained on the paper's NLL.
        if let Some(o) = raw.as_object_mut() {
            o.entry("loss").or_insert_with(|| serde_json::json!("nll"));
        }
        let cfg: TrainConfig =
            serde_json::from_value(raw).map_err(|e| err(format!("training configuration does not parse: {e}")))?;
        cfg.validate().map_err(|e| err(e.to_string()))?;
        let names: Vec<String> =
            serde_json::from_str(get("trials")?).map_err(|e| err(format!("trial list does not parse: {e}")))?;
        let n_s = n_v + N_TAU;

        let mut seen = std::collections::HashSet::new();
        let mut read = |name: &str, shape: &[usize]| -> Result<Vec<f32>, SpnpbError> {
            let v = st.tensor(name).map_err(|_| err(format!("tensor {name:?} is missing")))?;
            if v.dtype() != Dtype::F32 {
                return Err(err(format!("tensor {name:?} is {:?}, expected F32", v.dtype())));
            }
            if v.shape() != shape {
                return Err(err(format!(
                    "tensor {name:?} has shape {:?}, but the configuration ({}, N_v = {n_v}, hidden {:?}) needs {shape:?}",
                    v.shape(),
                    cfg.net.variant(),
                    cfg.net.hidden
                )));
            }
            seen.insert(name.to_string());
            Ok(v.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4"))).collect())
        };

        let (vs, net) = fresh_net(&cfg.net, n_s);
        {
            let _g = tch::no_grad_guard();
            let mut vars: Vec<_> = vs.variables().into_iter().collect();
            vars.sort_by(|a, b| a.0.cmp(&b.0));
            for (name, mut t) in vars {
                let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
                let data = read(&name, &shape)?;
                t.copy_(&Tensor::from_slice(&data).view(t.size().as_slice()));
            }
        }
        let values = if cfg.net.parametric_bias {
            let flat = read("pb.table", &[names.len(), cfg.net.n_p])?;
            flat.chunks(cfg.net.n_p).map(<[f32]>::to_vec).collect()
        } else {
            vec![Vec::new(); names.len()]
        };
        let norm = Normalization {
            u_mean: read("norm.u_mean", &[N_U])?,
            u_std: read("norm.u_std", &[N_U])?,
            s_mean: read("norm.s_mean", &[n_s])?,
            s_std: read("norm.s_std", &[n_s])?,
        };
        if let Some(extra) = st.names().into_iter().find(|n| !seen.contains(n.as_str())) {
            return Err(err(format!("unexpected tensor {extra:?} for a {} model", cfg.net.variant())));
        }
        let pb = PbTable { names, values };
        Ok(Spnpb::assemble(n_v, cfg.net.clone(), cfg, vs, net, pb, norm))
    }
}
