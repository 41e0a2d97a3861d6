//! Loading a checkpoint that does not fit its config fails with a message that names the
//! tensor and what was expected.

use std::path::{Path, PathBuf};

use gaze::vlm::clip::{Clip, ClipError};
use tch::Tensor;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/clip-tiny")
}

/// A copy of the tiny model in a temporary directory, its tensors edited by `edit` and
/// its config.json by `edit_config`.
fn model_dir(
    edit: impl FnOnce(&mut Vec<(String, Tensor)>),
    edit_config: impl FnOnce(&mut serde_json::Value),
) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let mut tensors = Tensor::read_safetensors(fixture().join("model.safetensors")).unwrap();
    edit(&mut tensors);
    Tensor::write_safetensors(&tensors, dir.path().join("model.safetensors")).unwrap();
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture().join("config.json")).unwrap()).unwrap();
    edit_config(&mut config);
    std::fs::write(dir.path().join("config.json"), config.to_string()).unwrap();
    dir
}

fn load_err(dir: &tempfile::TempDir) -> ClipError {
    Clip::load(dir.path()).expect_err("a checkpoint that does not fit must not load")
}

#[test]
fn the_unedited_copy_loads() {
    let dir = model_dir(|_| {}, |_| {});
    Clip::load(dir.path()).unwrap();
}

#[test]
fn missing_tensor_is_named_with_its_expected_shape() {
    let name = "text_model.encoder.layers.1.self_attn.k_proj.weight";
    let dir = model_dir(|t| t.retain(|(n, _)| n != name), |_| {});
    let e = load_err(&dir);
    let msg = e.to_string();
    assert!(
        matches!(&e, ClipError::MissingTensor { name: n, expected, .. } if n == name && expected == &[12, 12]),
        "{msg}"
    );
    eprintln!("{msg}");
    assert!(msg.contains(name) && msg.contains("[12, 12]"), "{msg}");
}

#[test]
fn wrong_shape_names_tensor_expected_and_found() {
    let name = "visual_projection.weight";
    let dir = model_dir(
        |t| {
            for (n, x) in t.iter_mut() {
                if n == name {
                    *x = Tensor::zeros([7, 16], (tch::Kind::Float, tch::Device::Cpu));
                }
            }
        },
        |_| {},
    );
    let msg = load_err(&dir).to_string();
    eprintln!("{msg}");
    assert!(msg.contains(name) && msg.contains("[7, 16]") && msg.contains("[10, 16]"), "{msg}");
}

#[test]
fn config_for_a_bigger_model_is_refused_by_name() {
    // A config that says 3 vision layers, for a checkpoint with 2.
    let dir = model_dir(|_| {}, |c| c["vision_config"]["num_hidden_layers"] = 3.into());
    let msg = load_err(&dir).to_string();
    assert!(msg.contains("vision_model.encoder.layers.2."), "{msg}");
}

#[test]
fn config_for_a_smaller_model_is_refused_by_name() {
    // A config that says 1 text layer, for a checkpoint with 2: layer 1 is left over.
    let dir = model_dir(|_| {}, |c| c["text_config"]["num_hidden_layers"] = 1.into());
    let e = load_err(&dir);
    let msg = e.to_string();
    assert!(matches!(e, ClipError::UnexpectedTensor { .. }), "{msg}");
    assert!(msg.contains("text_model.encoder.layers.1."), "{msg}");
}

#[test]
fn wrong_hidden_size_reports_the_first_mismatching_tensor() {
    let dir = model_dir(
        |_| {},
        |c| {
            c["text_config"]["hidden_size"] = 24.into();
        },
    );
    let e = load_err(&dir);
    assert!(matches!(e, ClipError::ShapeMismatch { .. }), "{e}");
    assert!(e.to_string().contains("text_model."), "{e}");
}

#[test]
fn integer_weights_are_refused() {
    let name = "text_model.final_layer_norm.bias";
    let dir = model_dir(
        |t| {
            for (n, x) in t.iter_mut() {
                if n == name {
                    *x = Tensor::zeros([12], (tch::Kind::Int64, tch::Device::Cpu));
                }
            }
        },
        |_| {},
    );
    let msg = load_err(&dir).to_string();
    assert!(msg.contains(name) && msg.contains("I64"), "{msg}");
}

#[test]
fn garbage_files_and_configs_are_reported_with_their_path() {
    let dir = model_dir(|_| {}, |_| {});
    std::fs::write(dir.path().join("model.safetensors"), b"not a safetensors file").unwrap();
    let msg = load_err(&dir).to_string();
    assert!(msg.contains("model.safetensors") && msg.contains("safetensors"), "{msg}");

    let dir = model_dir(|_| {}, |_| {});
    std::fs::write(dir.path().join("config.json"), b"{\"vision_config\": {\"patch_size\": 0}}").unwrap();
    let msg = load_err(&dir).to_string();
    assert!(msg.contains("config.json") && msg.contains("patch_size"), "{msg}");

    let dir = model_dir(|_| {}, |_| {});
    std::fs::remove_file(dir.path().join("config.json")).unwrap();
    let msg = load_err(&dir).to_string();
    assert!(msg.contains("config.json") && msg.contains("fetch-clip.sh"), "{msg}");
}

#[test]
fn a_model_directory_tokenizer_is_used_and_checked() {
    let dir = model_dir(|_| {}, |_| {});
    std::fs::write(dir.path().join("tokenizer.json"), b"{}").unwrap();
    let msg = load_err(&dir).to_string();
    assert!(msg.contains("tokenizer.json"), "{msg}");
}
