//! Import/export of a [`Dataset`] as safetensors or NumPy `.npz`, for other tools.
//!
//! Both files hold the same arrays, one row per sample, trials one after another:
//! `t` [N] f64 (s), `u` [N,4] f32 (deg), `joints` [N,6] f32 (deg), `tau` [N,4] f32 (N·m),
//! `v` [N,N_v] f32, `trial` [N] i64 (index into the trial list). The trial names, labels
//! and per-sample metadata are one JSON document: the safetensors header's metadata key
//! `gaze`, or the `.npz` array `meta_json` (uint8 bytes of UTF-8; in Python:
//! `json.loads(bytes(npz["meta_json"]))`).

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use super::{write_atomic, Dataset, Sample, StoreError, Trial, N_JOINTS, N_TAU, N_U};

const FORMAT: &str = "gaze-dataset";
const VERSION: u32 = 1;

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrialHead {
    name: String,
    labels: Vec<String>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Head {
    format: String,
    version: u32,
    n_v: usize,
    trials: Vec<TrialHead>,
    meta: Vec<Option<serde_json::Value>>,
}

struct Columns {
    t: Vec<f64>,
    u: Vec<f32>,
    joints: Vec<f32>,
    tau: Vec<f32>,
    v: Vec<f32>,
    trial: Vec<i64>,
    head: Head,
}

fn columns(d: &Dataset) -> Columns {
    let n = d.len();
    let mut c = Columns {
        t: Vec::with_capacity(n),
        u: Vec::with_capacity(n * N_U),
        joints: Vec::with_capacity(n * N_JOINTS),
        tau: Vec::with_capacity(n * N_TAU),
        v: Vec::with_capacity(n * d.n_v),
        trial: Vec::with_capacity(n),
        head: Head {
            format: FORMAT.into(),
            version: VERSION,
            n_v: d.n_v,
            trials: d.trials.iter().map(|t| TrialHead { name: t.name.clone(), labels: t.labels.clone() }).collect(),
            meta: Vec::with_capacity(n),
        },
    };
    for (k, tr) in d.trials.iter().enumerate() {
        for s in &tr.samples {
            c.t.push(s.t);
            c.u.extend_from_slice(&s.u);
            c.joints.extend_from_slice(&s.joints);
            c.tau.extend_from_slice(&s.tau);
            c.v.extend_from_slice(&s.v);
            c.trial.push(k as i64);
            c.head.meta.push(s.meta.clone());
        }
    }
    c
}

fn bytes_of<T: Copy, const W: usize>(xs: &[T], f: impl Fn(T) -> [u8; W]) -> Vec<u8> {
    xs.iter().flat_map(|&x| f(x)).collect()
}

fn rebuild(c: Columns) -> Result<Dataset, StoreError> {
    let bad = |m: String| Err(StoreError::Format(m));
    if c.head.format != FORMAT || c.head.version != VERSION {
        return bad(format!(
            "file is {:?} version {}; expected {FORMAT} version {VERSION}",
            c.head.format, c.head.version
        ));
    }
    let n = c.t.len();
    let n_v = c.head.n_v;
    if c.u.len() != n * N_U
        || c.joints.len() != n * N_JOINTS
        || c.tau.len() != n * N_TAU
        || c.v.len() != n * n_v
        || c.trial.len() != n
        || c.head.meta.len() != n
    {
        return bad(format!("array lengths do not agree with {n} samples of embedding dimension {n_v}"));
    }
    let mut trials: Vec<Trial> =
        c.head.trials.into_iter().map(|t| Trial { name: t.name, labels: t.labels, samples: Vec::new() }).collect();
    for (i, meta) in c.head.meta.into_iter().enumerate() {
        let k = c.trial[i];
        let Some(tr) = usize::try_from(k).ok().and_then(|k| trials.get_mut(k)) else {
            return bad(format!("sample {i} names trial index {k}, but there are only {} trials", trials.len()));
        };
        let a = |xs: &[f32], w: usize| xs[i * w..(i + 1) * w].to_vec();
        tr.samples.push(Sample {
            t: c.t[i],
            u: a(&c.u, N_U).try_into().expect("4"),
            joints: a(&c.joints, N_JOINTS).try_into().expect("6"),
            tau: a(&c.tau, N_TAU).try_into().expect("4"),
            v: a(&c.v, n_v),
            meta,
        });
    }
    let d = Dataset { n_v, trials };
    d.validate()?;
    Ok(d)
}

impl Dataset {
    /// Writes the dataset as one safetensors file (atomically).
    pub fn write_safetensors(&self, path: impl AsRef<Path>) -> Result<(), StoreError> {
        self.validate()?;
        let c = columns(self);
        let n = c.t.len();
        let f32b = |x: &[f32]| bytes_of(x, f32::to_le_bytes);
        let data: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
            ("t", Dtype::F64, vec![n], bytes_of(&c.t, f64::to_le_bytes)),
            ("u", Dtype::F32, vec![n, N_U], f32b(&c.u)),
            ("joints", Dtype::F32, vec![n, N_JOINTS], f32b(&c.joints)),
            ("tau", Dtype::F32, vec![n, N_TAU], f32b(&c.tau)),
            ("v", Dtype::F32, vec![n, self.n_v], f32b(&c.v)),
            ("trial", Dtype::I64, vec![n], bytes_of(&c.trial, i64::to_le_bytes)),
        ];
        let views = data
            .iter()
            .map(|(k, dt, shape, b)| {
                TensorView::new(*dt, shape.clone(), b)
                    .map(|v| (k.to_string(), v))
                    .map_err(|e| StoreError::Format(format!("{e:?}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let meta = HashMap::from([("gaze".to_string(), serde_json::to_string(&c.head).expect("serializes"))]);
        let bytes = safetensors::serialize(views, &Some(meta)).map_err(|e| StoreError::Format(format!("{e:?}")))?;
        write_atomic(path.as_ref(), &bytes)
    }

    /// Reads a dataset written by [`Dataset::write_safetensors`].
    pub fn read_safetensors(path: impl AsRef<Path>) -> Result<Dataset, StoreError> {
        let path = path.as_ref();
        let buf = std::fs::read(path).map_err(|e| StoreError::io(path, e))?;
        let fmt = |e: safetensors::SafeTensorError| StoreError::Format(format!("{}: {e:?}", path.display()));
        let st = SafeTensors::deserialize(&buf).map_err(fmt)?;
        let (_, md) = SafeTensors::read_metadata(&buf).map_err(fmt)?;
        let head_json = md.metadata().as_ref().and_then(|m| m.get("gaze")).ok_or_else(|| {
            StoreError::Format(format!("{} has no gaze metadata; it was not written by gaze", path.display()))
        })?;
        let head: Head = serde_json::from_str(head_json).map_err(|e| StoreError::Format(format!("metadata: {e}")))?;
        let get = |name: &str, dt: Dtype| -> Result<Vec<u8>, StoreError> {
            let v =
                st.tensor(name).map_err(|_| StoreError::Format(format!("{} has no array {name:?}", path.display())))?;
            if v.dtype() != dt {
                return Err(StoreError::Format(format!("array {name:?} is {:?}, expected {dt:?}", v.dtype())));
            }
            Ok(v.data().to_vec())
        };
        let f32s = |b: Vec<u8>| b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4"))).collect();
        rebuild(Columns {
            t: get("t", Dtype::F64)?.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8"))).collect(),
            u: f32s(get("u", Dtype::F32)?),
            joints: f32s(get("joints", Dtype::F32)?),
            tau: f32s(get("tau", Dtype::F32)?),
            v: f32s(get("v", Dtype::F32)?),
            trial: get("trial", Dtype::I64)?
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8")))
                .collect(),
            head,
        })
    }

    /// Writes the dataset as a NumPy `.npz` archive (atomically).
    pub fn write_npz(&self, path: impl AsRef<Path>) -> Result<(), StoreError> {
        self.validate()?;
        let path = path.as_ref();
        let c = columns(self);
        let n = c.t.len() as i64;
        let head = serde_json::to_vec(&c.head).expect("serializes");
        let arrays = [
            ("t", Tensor::from_slice(&c.t)),
            ("u", Tensor::from_slice(&c.u).view([n, N_U as i64])),
            ("joints", Tensor::from_slice(&c.joints).view([n, N_JOINTS as i64])),
            ("tau", Tensor::from_slice(&c.tau).view([n, N_TAU as i64])),
            ("v", Tensor::from_slice(&c.v).view([n, self.n_v as i64])),
            ("trial", Tensor::from_slice(&c.trial)),
            ("meta_json", Tensor::from_slice(&head)),
        ];
        // tch writes in place; write beside the target and rename for atomicity.
        let tmp = path.with_extension(format!("npz.tmp-{}", std::process::id()));
        Tensor::write_npz(&arrays, &tmp).map_err(|e| StoreError::Format(e.to_string()))?;
        let bytes = std::fs::read(&tmp).map_err(|e| StoreError::io(&tmp, e));
        let _ = std::fs::remove_file(&tmp);
        write_atomic(path, &bytes?)
    }

    /// Reads a dataset written by [`Dataset::write_npz`].
    pub fn read_npz(path: impl AsRef<Path>) -> Result<Dataset, StoreError> {
        let path = path.as_ref();
        let arrays: HashMap<String, Tensor> = Tensor::read_npz(path)
            .map_err(|e| StoreError::Format(format!("{}: {e}", path.display())))?
            .into_iter()
            .collect();
        let get = |name: &str, kind: Kind| -> Result<Tensor, StoreError> {
            let t = arrays
                .get(name)
                .ok_or_else(|| StoreError::Format(format!("{} has no array {name:?}", path.display())))?;
            if t.kind() != kind {
                return Err(StoreError::Format(format!("array {name:?} is {:?}, expected {kind:?}", t.kind())));
            }
            Ok(t.reshape([-1]))
        };
        let conv = |e: tch::TchError| StoreError::Format(e.to_string());
        let f32s = |name: &str| -> Result<Vec<f32>, StoreError> {
            Vec::<f32>::try_from(&get(name, Kind::Float)?).map_err(conv)
        };
        let head_bytes = Vec::<u8>::try_from(&get("meta_json", Kind::Uint8)?).map_err(conv)?;
        let head: Head =
            serde_json::from_slice(&head_bytes).map_err(|e| StoreError::Format(format!("meta_json: {e}")))?;
        rebuild(Columns {
            t: Vec::<f64>::try_from(&get("t", Kind::Double)?).map_err(conv)?,
            u: f32s("u")?,
            joints: f32s("joints")?,
            tau: f32s("tau")?,
            v: f32s("v")?,
            trial: Vec::<i64>::try_from(&get("trial", Kind::Int64)?).map_err(conv)?,
            head,
        })
    }
}
