//! Fills a VarStore from a `model.safetensors` by tensor name, checking that every tensor
//! the config implies is there with the right shape, and that the file has nothing the
//! config does not account for.

use std::collections::HashSet;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};
use tch::{nn::VarStore, Kind, Tensor};

use super::ClipError;

pub(super) fn fill(vs: &VarStore, path: &Path) -> Result<(), ClipError> {
    let bytes = std::fs::read(path).map_err(|e| ClipError::Io { path: path.to_path_buf(), source: e })?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| ClipError::Weights { path: path.to_path_buf(), reason: format!("{e:?}") })?;
    let variables = vs.variables();

    let known: HashSet<&str> = variables.keys().map(String::as_str).collect();
    let mut extra: Vec<(String, Vec<i64>)> = st
        .tensors()
        .into_iter()
        .filter(|(name, _)| !known.contains(name.as_str()) && !super::ClipConfig::is_unused_tensor(name))
        .map(|(name, view)| (name, view.shape().iter().map(|&d| d as i64).collect()))
        .collect();
    extra.sort();

    // Report problems in name order, so the message is the same on every run.
    let mut names: Vec<&String> = variables.keys().collect();
    names.sort();
    tch::no_grad(|| -> Result<(), ClipError> {
        for name in names {
            let var = &variables[name];
            let expected = var.size();
            let view = st.tensor(name).map_err(|_| ClipError::MissingTensor {
                path: path.to_path_buf(),
                name: name.clone(),
                expected: expected.clone(),
            })?;
            let found: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
            if found != expected {
                return Err(ClipError::ShapeMismatch { path: path.to_path_buf(), name: name.clone(), expected, found });
            }
            let kind = match view.dtype() {
                Dtype::F32 => Kind::Float,
                Dtype::F16 => Kind::Half,
                Dtype::BF16 => Kind::BFloat16,
                Dtype::F64 => Kind::Double,
                other => {
                    return Err(ClipError::BadDtype {
                        path: path.to_path_buf(),
                        name: name.clone(),
                        dtype: format!("{other:?}"),
                    })
                }
            };
            let src = Tensor::f_from_data_size(view.data(), &found, kind)?;
            let mut var = var.shallow_clone();
            var.f_copy_(&src)?;
        }
        Ok(())
    })?;
    if let Some((name, shape)) = extra.into_iter().next() {
        return Err(ClipError::UnexpectedTensor { path: path.to_path_buf(), name, shape });
    }
    Ok(())
}
