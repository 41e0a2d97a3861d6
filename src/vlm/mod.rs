//! Vision-language models: CLIP, and the simulator's oracle. Both map camera frames and
//! instructions into one embedding space, L2-normalized.

pub mod clip;
pub mod oracle;

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::camera::Frame;
use oracle::OracleConfig;

/// Which vision-language model embeds frames and instructions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum VlmKind {
    /// The simulator's oracle (reads the renderer's object map; simulator only).
    #[default]
    Oracle,
    /// CLIP ViT-B/32 through tch.
    Clip,
}

/// `[vlm]`: the vision-language model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VlmConfig {
    pub kind: VlmKind,
    /// Instructions whose text embedding is kept.
    pub text_cache: usize,
    pub oracle: OracleConfig,
    /// Folder with CLIP's `model.safetensors` and `config.json` (`scripts/fetch-clip.sh`).
    pub clip_dir: std::path::PathBuf,
}

impl Default for VlmConfig {
    fn default() -> Self {
        VlmConfig {
            kind: VlmKind::Oracle,
            text_cache: 1024,
            oracle: OracleConfig::default(),
            clip_dir: "models/clip-vit-base-patch32".into(),
        }
    }
}

/// Errors a vision-language model reports.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum VlmError {
    #[error("{0}")]
    UnknownConcept(String),
    #[error("this model cannot embed this frame: {0}")]
    UnsupportedFrame(String),
    #[error("model failed: {0}")]
    Model(String),
}

/// Embeds images and texts into one space. Outputs are L2-normalized, `dim()` long.
pub trait VisionLanguage: Send {
    fn name(&self) -> String;
    fn dim(&self) -> usize;
    fn embed_images(&mut self, frames: &[&Frame]) -> Result<Vec<Vec<f32>>, VlmError>;
    fn embed_texts(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, VlmError>;
}

/// Scales `v` to unit length (left as it is when it is all zeros).
pub fn l2_normalize(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
}

/// Caches text embeddings of any model: instructions repeat.
pub struct CachedTexts<M> {
    inner: M,
    cache: HashMap<String, Vec<f32>>,
    capacity: usize,
}

impl<M: VisionLanguage> CachedTexts<M> {
    pub fn new(inner: M, capacity: usize) -> Self {
        CachedTexts { inner, cache: HashMap::new(), capacity: capacity.max(1) }
    }
    pub fn inner(&self) -> &M {
        &self.inner
    }
    pub fn cached(&self) -> usize {
        self.cache.len()
    }
}

impl<M: VisionLanguage> VisionLanguage for CachedTexts<M> {
    fn name(&self) -> String {
        self.inner.name()
    }
    fn dim(&self) -> usize {
        self.inner.dim()
    }
    fn embed_images(&mut self, frames: &[&Frame]) -> Result<Vec<Vec<f32>>, VlmError> {
        self.inner.embed_images(frames)
    }
    fn embed_texts(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, VlmError> {
        let mut missing: Vec<&str> = texts.iter().copied().filter(|t| !self.cache.contains_key(*t)).collect();
        missing.sort_unstable();
        missing.dedup();
        let fresh: HashMap<&str, Vec<f32>> = if missing.is_empty() {
            HashMap::new()
        } else {
            missing.iter().copied().zip(self.inner.embed_texts(&missing)?).collect()
        };
        let out = texts.iter().map(|t| fresh.get(t).unwrap_or_else(|| &self.cache[*t]).clone()).collect();
        if self.cache.len() + fresh.len() > self.capacity {
            self.cache.clear();
        }
        for (t, e) in fresh {
            self.cache.insert(t.to_string(), e);
        }
        Ok(out)
    }
}
