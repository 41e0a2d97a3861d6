//! The vision-language model's thread: CLIP runs on tch (not `Sync`), so one thread owns
//! the model; text embeddings are cached there.

use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;

use tokio::sync::oneshot;

use crate::camera::Frame;
use crate::vlm::{CachedTexts, VisionLanguage, VlmError};

/// Lets a boxed model sit inside [`CachedTexts`].
struct Boxed(Box<dyn VisionLanguage>);

impl VisionLanguage for Boxed {
    fn name(&self) -> String {
        self.0.name()
    }
    fn dim(&self) -> usize {
        self.0.dim()
    }
    fn embed_images(&mut self, frames: &[&Frame]) -> Result<Vec<Vec<f32>>, VlmError> {
        self.0.embed_images(frames)
    }
    fn embed_texts(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, VlmError> {
        self.0.embed_texts(texts)
    }
}

type VlmJob = Box<dyn FnOnce(&mut dyn VisionLanguage) + Send>;

/// Why an embedding was not made.
#[derive(Debug, Clone, thiserror::Error)]
pub enum EmbedError {
    #[error(transparent)]
    Model(#[from] Arc<VlmError>),
    #[error("the vision-language model is busy; try again shortly")]
    Busy,
    #[error("the vision-language model has stopped")]
    Stopped,
}

/// Cheap, cloneable handle to the model's thread.
#[derive(Clone)]
pub struct VlmHandle {
    tx: mpsc::SyncSender<VlmJob>,
    name: String,
    dim: usize,
    timing: crate::service::timing::Timing,
}

/// Calls waiting for the model beyond this answer busy.
const VLM_QUEUE: usize = 32;

impl VlmHandle {
    /// Starts the model's thread with a text cache of `text_cache` entries.
    pub fn spawn(
        vlm: Box<dyn VisionLanguage>,
        text_cache: usize,
        timing: crate::service::timing::Timing,
    ) -> (VlmHandle, JoinHandle<()>) {
        let (name, dim) = (vlm.name(), vlm.dim());
        let (tx, rx) = mpsc::sync_channel::<VlmJob>(VLM_QUEUE);
        let thread = std::thread::Builder::new()
            .name("vlm".into())
            .spawn(move || {
                let mut model = CachedTexts::new(Boxed(vlm), text_cache);
                while let Ok(job) = rx.recv() {
                    job(&mut model);
                }
            })
            .expect("spawning the vision-language thread");
        (VlmHandle { tx, name, dim, timing }, thread)
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    async fn call<R: Send + 'static>(
        &self,
        f: impl FnOnce(&mut dyn VisionLanguage) -> R + Send + 'static,
    ) -> Result<R, EmbedError> {
        let (tx, rx) = oneshot::channel();
        self.tx
            .try_send(Box::new(move |m| {
                let _ = tx.send(f(m));
            }))
            .map_err(|e| match e {
                mpsc::TrySendError::Full(_) => EmbedError::Busy,
                mpsc::TrySendError::Disconnected(_) => EmbedError::Stopped,
            })?;
        self.timing.reply(rx).await.ok_or(EmbedError::Stopped)
    }

    /// The text embedding q of an instruction.
    pub async fn embed_text(&self, text: &str) -> Result<Vec<f32>, EmbedError> {
        let t = text.to_string();
        let r = self.call(move |m| m.embed_texts(&[t.as_str()])).await?;
        let mut v = r.map_err(Arc::new)?;
        v.pop().ok_or(EmbedError::Stopped)
    }

    /// The image embedding v of a frame.
    pub async fn embed_frame(&self, frame: Frame) -> Result<Vec<f32>, EmbedError> {
        let r = self.call(move |m| m.embed_images(&[&frame])).await?;
        let mut v = r.map_err(Arc::new)?;
        v.pop().ok_or(EmbedError::Stopped)
    }
}
