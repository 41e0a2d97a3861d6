//! CLIP (Radford et al. 2021) in tch: the vision and text transformers of Hugging Face's
//! `CLIPModel`, loaded by tensor name from a `model.safetensors` + `config.json` such as
//! those of `openai/clip-vit-base-patch32` (fetch them with `scripts/fetch-clip.sh`);
//! ViT-B/16 and ViT-L/14 load the same way.
//!
//! Outputs are L2-normalized. On the reference fixture (`tests/model/clip_reference.rs`) the
//! embeddings match `transformers` to about 1e-6 and the token ids OpenAI's exactly.
//!
//! Text is run only up to each batch's last end-of-text token: with the causal mask, later
//! positions cannot change the pooled state, so a short instruction costs a fraction of
//! the full 77-token context.

pub mod config;
pub mod fetch;
pub mod hub;
mod load;
mod model;
pub mod preprocess;
pub mod tokenizer;
pub mod torch_zip;

use std::path::{Path, PathBuf};

use image::RgbImage;
use tch::{nn, Device, Kind, Tensor};

pub use config::{Activation, ClipConfig, TextConfig, VisionConfig};
pub use model::Precision;
pub use preprocess::Preprocess;
pub use tokenizer::ClipTokenizer;

use crate::camera::Frame;
use crate::vlm::{VisionLanguage, VlmError};

/// What can go wrong loading or running CLIP.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClipError {
    #[error("cannot read {}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error(
        "{} has no {file}; a CLIP model directory holds model.safetensors and config.json \
         (run `gaze clip fetch` to download openai/clip-vit-base-patch32 into vlm.clip_dir — in the \
         container: docker run --rm -v gaze:/var/lib/gaze gaze gaze clip fetch; in a checkout: \
         scripts/fetch-clip.sh)", dir.display()
    )]
    MissingFile { dir: PathBuf, file: &'static str },
    #[error("bad CLIP config: {0}")]
    Config(String),
    #[error("{}: not a readable safetensors file: {reason}", path.display())]
    Weights { path: PathBuf, reason: String },
    #[error(
        "{}: tensor `{name}` is missing; config.json expects it with shape {expected:?} \
         (is this a CLIP checkpoint in the Hugging Face layout, and does config.json belong to it?)",
        path.display()
    )]
    MissingTensor { path: PathBuf, name: String, expected: Vec<i64> },
    #[error(
        "{}: tensor `{name}` has shape {found:?}, but config.json expects {expected:?} \
         (does config.json belong to this checkpoint?)", path.display()
    )]
    ShapeMismatch { path: PathBuf, name: String, expected: Vec<i64>, found: Vec<i64> },
    #[error("{}: tensor `{name}` has dtype {dtype}, expected a floating-point tensor", path.display())]
    BadDtype { path: PathBuf, name: String, dtype: String },
    #[error(
        "{}: tensor `{name}` {shape:?} is not part of the model config.json describes \
         (more layers than num_hidden_layers?)", path.display()
    )]
    UnexpectedTensor { path: PathBuf, name: String, shape: Vec<i64> },
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error("token id {id} is outside the model's vocabulary of {vocab} (tokenizer and model do not match)")]
    TokenOutOfRange { id: i64, vocab: i64 },
    #[error("cannot embed an empty image ({width}x{height})")]
    EmptyImage { width: u32, height: u32 },
    #[error("pixel tensor has shape {found:?}; this model takes [batch, {channels}, {size}, {size}]")]
    PixelShape { found: Vec<i64>, channels: i64, size: i64 },
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

/// How to run a loaded model.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ClipOptions {
    /// Precision of the transformers' matrix products. The default, `Auto`, is bf16 on CPUs
    /// with native bf16 (measured here: cosine distance to f32 below 1e-4 on ViT-B/32
    /// shapes, about twice as fast); ask for `F32` to match `transformers` to 1e-6.
    pub precision: Precision,
    /// Run every text over the whole context (77 tokens) instead of stopping at the last
    /// end-of-text token of the batch. Same results, slower; the benchmark's baseline.
    pub full_context: bool,
}

/// A loaded CLIP model with its tokenizer and preprocessing.
///
/// Holds tch tensors, which are `Send` but not `Sync`: one thread (or actor) owns it.
pub struct Clip {
    model: model::ClipModel,
    config: ClipConfig,
    tokenizer: ClipTokenizer,
    preprocess: Preprocess,
    options: ClipOptions,
    name: String,
}

impl std::fmt::Debug for Clip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Clip")
            .field("name", &self.name)
            .field("config", &self.config)
            .field("options", &self.options)
            .finish()
    }
}

impl Clip {
    /// Loads the model in `dir` (`model.safetensors` + `config.json`, and if present
    /// `tokenizer.json` and `preprocessor_config.json`; otherwise the committed OpenAI
    /// tokenizer and CLIP's standard preprocessing) with default options.
    pub fn load(dir: &Path) -> Result<Clip, ClipError> {
        Self::load_with(dir, ClipOptions::default())
    }

    /// [`Clip::load`] with options.
    pub fn load_with(dir: &Path, options: ClipOptions) -> Result<Clip, ClipError> {
        let need = |file: &'static str| {
            let p = dir.join(file);
            if p.is_file() {
                Ok(p)
            } else {
                Err(ClipError::MissingFile { dir: dir.to_path_buf(), file })
            }
        };
        let weights = need("model.safetensors")?;
        let config = ClipConfig::from_file(&need("config.json")?)?;
        let context = config.text_config.max_position_embeddings as usize;
        let tokenizer = match dir.join("tokenizer.json") {
            p if p.is_file() => ClipTokenizer::from_file(&p, context)?,
            _ => Self::committed_tokenizer(context)?,
        };
        let mut preprocess = Preprocess::clip(config.vision_config.image_size as u32);
        let preprocessor = dir.join("preprocessor_config.json");
        if preprocessor.is_file() {
            preprocess = preprocess.with_hf_config(&preprocessor)?;
        }
        let name = format!("clip:{}", dir.file_name().map(|n| n.to_string_lossy()).unwrap_or_default());
        Self::from_weights(config, &weights, tokenizer, preprocess, options, name)
    }

    /// Builds a model from a config and a `model.safetensors` file.
    pub fn from_weights(
        config: ClipConfig,
        weights: &Path,
        tokenizer: ClipTokenizer,
        preprocess: Preprocess,
        options: ClipOptions,
        name: String,
    ) -> Result<Clip, ClipError> {
        let vs = nn::VarStore::new(Device::Cpu);
        let model = model::ClipModel::new(&vs.root(), &config);
        load::fill(&vs, weights)?;
        Self::assemble(vs, model, config, tokenizer, preprocess, options, name)
    }

    /// A model with random weights (initialised as `transformers` does) of the given
    /// shapes: for benchmarks and tests, where no checkpoint can be downloaded.
    pub fn random(config: ClipConfig, seed: i64, options: ClipOptions) -> Result<Clip, ClipError> {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(Device::Cpu);
        let model = model::ClipModel::new(&vs.root(), &config);
        let tokenizer = Self::committed_tokenizer(config.text_config.max_position_embeddings as usize)?;
        let preprocess = Preprocess::clip(config.vision_config.image_size as u32);
        Self::assemble(vs, model, config, tokenizer, preprocess, options, "clip:random".into())
    }

    fn committed_tokenizer(context: usize) -> Result<ClipTokenizer, ClipError> {
        let t = ClipTokenizer::committed()?;
        if context == t.context() {
            Ok(t)
        } else {
            Err(ClipError::Tokenizer(format!(
                "config.json has a context of {context} tokens; the committed tokenizer is for 77 \
                 (put the model's tokenizer.json next to it)"
            )))
        }
    }

    fn assemble(
        vs: nn::VarStore,
        mut model: model::ClipModel,
        config: ClipConfig,
        tokenizer: ClipTokenizer,
        preprocess: Preprocess,
        options: ClipOptions,
        name: String,
    ) -> Result<Clip, ClipError> {
        if tokenizer.vocab_size() as i64 > config.text_config.vocab_size {
            return Err(ClipError::Tokenizer(format!(
                "the tokenizer has {} tokens but the model only {}",
                tokenizer.vocab_size(),
                config.text_config.vocab_size
            )));
        }
        tch::no_grad(|| model.prepare(options.precision));
        // The model now holds (shallow copies of) every tensor it uses; the store's
        // unfused q/k/v projections go with it.
        drop(vs);
        let options = ClipOptions { precision: options.precision.resolve(), ..options };
        Ok(Clip { model, config, tokenizer, preprocess, options, name })
    }

    /// The model's shapes.
    pub fn config(&self) -> &ClipConfig {
        &self.config
    }

    /// The tokenizer in use.
    pub fn tokenizer(&self) -> &ClipTokenizer {
        &self.tokenizer
    }

    /// The image preprocessing in use.
    pub fn preprocess(&self) -> &Preprocess {
        &self.preprocess
    }

    /// The options the model runs with (`precision` resolved: never `Auto`).
    pub fn options(&self) -> &ClipOptions {
        &self.options
    }

    /// Dimension of the embeddings.
    pub fn dim(&self) -> usize {
        self.config.projection_dim as usize
    }

    /// L2-normalized embeddings of images (any size: resized, cropped and normalized as
    /// CLIP's preprocessing does).
    pub fn encode_images(&self, images: &[&RgbImage]) -> Result<Vec<Vec<f32>>, ClipError> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        self.encode_pixels(&self.preprocess.batch(images)?)
    }

    /// L2-normalized embeddings of preprocessed pixels `[B, C, H, W]` (f32, normalized).
    pub fn encode_pixels(&self, pixels: &Tensor) -> Result<Vec<Vec<f32>>, ClipError> {
        let v = &self.config.vision_config;
        let size = pixels.size();
        if size.len() != 4 || size[1] != v.num_channels || size[2] != v.image_size || size[3] != v.image_size {
            return Err(ClipError::PixelShape { found: size, channels: v.num_channels, size: v.image_size });
        }
        let pixels = pixels.to_kind(Kind::Float);
        let f = tch::no_grad(|| self.model.image_features(&pixels));
        rows(&normalize(&f))
    }

    /// L2-normalized embeddings of texts.
    pub fn encode_texts(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, ClipError> {
        let ids = texts.iter().map(|t| self.tokenizer.encode(t)).collect::<Result<Vec<_>, _>>()?;
        self.encode_token_ids(&ids)
    }

    /// L2-normalized embeddings of token-id sequences (each at most the context length;
    /// pooled at its first end-of-text token, or its largest id for configs with the
    /// legacy `eos_token_id` 2, as `transformers` does).
    pub fn encode_token_ids(&self, ids: &[Vec<i64>]) -> Result<Vec<Vec<f32>>, ClipError> {
        if ids.is_empty() {
            return Ok(Vec::new());
        }
        let t = &self.config.text_config;
        let context = t.max_position_embeddings as usize;
        let mut pooled_at = Vec::with_capacity(ids.len());
        for seq in ids {
            if seq.is_empty() || seq.len() > context {
                return Err(ClipError::Tokenizer(format!(
                    "a token sequence has {} ids; it must have 1 to {context}",
                    seq.len()
                )));
            }
            if let Some(&id) = seq.iter().find(|&&id| id < 0 || id >= t.vocab_size) {
                return Err(ClipError::TokenOutOfRange { id, vocab: t.vocab_size });
            }
            pooled_at.push(pool_position(seq, t.eos_token_id) as i64);
        }
        let len = if self.options.full_context {
            context
        } else {
            pooled_at.iter().map(|&p| p as usize + 1).max().unwrap_or(1)
        };
        // Positions after a row's pooled token cannot reach it through the causal mask,
        // so what fills them does not matter: zeros, as OpenAI's padding.
        let mut flat = vec![0i64; ids.len() * len];
        for (row, seq) in ids.iter().enumerate() {
            let n = seq.len().min(len);
            flat[row * len..row * len + n].copy_from_slice(&seq[..n]);
        }
        let ids = Tensor::from_slice(&flat).view([ids.len() as i64, len as i64]);
        let pooled_at = Tensor::from_slice(&pooled_at);
        let f = tch::no_grad(|| self.model.text_features(&ids, &pooled_at));
        rows(&normalize(&f))
    }
}

/// Where `transformers` pools a sequence: the first `eos`, or with the legacy `eos` 2 the
/// (first) largest id; a sequence without `eos` pools at 0, as its `argmax` does.
fn pool_position(seq: &[i64], eos: i64) -> usize {
    if eos == 2 {
        let max = seq.iter().copied().max().unwrap_or(0);
        seq.iter().position(|&i| i == max).unwrap_or(0)
    } else {
        seq.iter().position(|&i| i == eos).unwrap_or(0)
    }
}

fn normalize(f: &Tensor) -> Tensor {
    let f = f.to_kind(Kind::Float);
    &f / f.norm_scalaropt_dim(2, [-1], true)
}

fn rows(t: &Tensor) -> Result<Vec<Vec<f32>>, ClipError> {
    Ok(Vec::<Vec<f32>>::try_from(t.contiguous())?)
}

impl VisionLanguage for Clip {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn dim(&self) -> usize {
        Clip::dim(self)
    }

    fn embed_images(&mut self, frames: &[&Frame]) -> Result<Vec<Vec<f32>>, VlmError> {
        let images: Vec<&RgbImage> = frames.iter().map(|f| f.image.as_ref()).collect();
        self.encode_images(&images).map_err(|e| match e {
            ClipError::EmptyImage { .. } => VlmError::UnsupportedFrame(e.to_string()),
            e => VlmError::Model(e.to_string()),
        })
    }

    fn embed_texts(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, VlmError> {
        self.encode_texts(texts).map_err(|e| VlmError::Model(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pooling_follows_transformers() {
        assert_eq!(pool_position(&[49406, 320, 49407, 0, 0], 49407), 2);
        assert_eq!(pool_position(&[49406, 320, 49407, 49407], 49407), 2);
        assert_eq!(pool_position(&[49406, 320, 49407, 0], 2), 2);
        assert_eq!(pool_position(&[5, 7, 9], 49407), 0);
    }

    #[test]
    fn tensor_shapes_are_the_models_variables() {
        // What a download is checked against must be what the model is built from.
        let tiny = ClipConfig::from_json(include_str!("../../../tests/fixtures/clip-tiny/config.json")).unwrap();
        let mut other = tiny.clone();
        other.vision_config.num_hidden_layers = 3;
        other.text_config.max_position_embeddings = 40;
        other.vision_config.image_size = 96;
        for config in [tiny, other, ClipConfig::vit_b32()] {
            let vs = nn::VarStore::new(Device::Cpu);
            let _model = model::ClipModel::new(&vs.root(), &config);
            let vars: std::collections::BTreeMap<String, Vec<i64>> =
                vs.variables().into_iter().map(|(k, v)| (k, v.size())).collect();
            assert_eq!(vars, config.tensor_shapes());
        }
        assert!(ClipConfig::vit_b32().shape_differences(&ClipConfig::vit_b32()).is_empty());
    }

    #[test]
    fn missing_files_say_how_to_get_them() {
        let dir = std::env::temp_dir().join("gaze-clip-no-such-model");
        let e = Clip::load(&dir).unwrap_err();
        assert!(matches!(e, ClipError::MissingFile { file: "model.safetensors", .. }), "{e}");
        assert!(e.to_string().contains("fetch-clip.sh"), "{e}");
        assert!(e.to_string().contains("gaze clip fetch"), "the command the container has: {e}");
    }
}
