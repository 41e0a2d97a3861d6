//! `gaze clip fetch|convert`: the command line of `vlm::clip::fetch` and
//! `vlm::clip::torch_zip`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::vlm::clip::fetch::{fetch, FetchOptions, VIT_B32_REPO};
use crate::vlm::clip::hub::{self, HubOptions};
use crate::vlm::clip::torch_zip::{TorchCheckpoint, TorchZipError};

/// `gaze clip …`
#[derive(Debug, clap::Subcommand)]
pub enum ClipCommand {
    /// Downloads CLIP weights from the Hugging Face hub (or a mirror) into the model folder,
    /// checked and installed whole (what scripts/fetch-clip.sh runs).
    Fetch(FetchArgs),
    /// Converts a PyTorch zip checkpoint (pytorch_model.bin) to safetensors, without Python.
    Convert(ConvertArgs),
}

#[derive(Debug, clap::Args)]
pub struct FetchArgs {
    /// The hub repository.
    #[arg(long, env = "GAZE_CLIP_REPO", default_value = VIT_B32_REPO)]
    pub repo: String,
    /// Branch, tag or commit id (default: the lock file's commit, else main).
    #[arg(long, env = "GAZE_CLIP_REVISION")]
    pub revision: Option<String>,
    /// The hub's base URL: a mirror, or a local copy.
    #[arg(long, env = "GAZE_CLIP_ENDPOINT", default_value = hub::DEFAULT_ENDPOINT)]
    pub endpoint: String,
    /// Where to install (default: vlm.clip_dir of the configuration).
    #[arg(long)]
    pub dest: Option<PathBuf>,
    /// Lock file: pins the commit and every file's sha256 (written by the first fetch).
    #[arg(long)]
    pub lock: Option<PathBuf>,
    /// Fetch again even when an intact install of the revision is there.
    #[arg(long)]
    pub force: bool,
    /// Seconds without data before the server counts as not answering.
    #[arg(long, default_value_t = 60)]
    pub timeout: u64,
    /// Further tries after a dropped connection, a stall or a 5xx.
    #[arg(long, default_value_t = 3)]
    pub retries: u32,
}

#[derive(Debug, clap::Args)]
pub struct ConvertArgs {
    /// The PyTorch checkpoint.
    pub input: PathBuf,
    /// The safetensors file to write.
    pub output: PathBuf,
}

/// Runs `gaze clip …`; `clip_dir` is where to install by default (`vlm.clip_dir`).
pub fn clip_cli(clip_dir: &Path, cmd: ClipCommand) -> anyhow::Result<()> {
    match cmd {
        ClipCommand::Fetch(a) => {
            let dest = a.dest.unwrap_or_else(|| clip_dir.to_path_buf());
            let opts = FetchOptions {
                hub: HubOptions {
                    endpoint: a.endpoint,
                    idle_timeout: Duration::from_secs(a.timeout.max(1)),
                    retries: a.retries,
                    ..HubOptions::default()
                },
                revision: a.revision.filter(|r| !r.is_empty()),
                lock: a.lock,
                force: a.force,
                progress: true,
                ..FetchOptions::new(&a.repo, &dest)
            };
            let r = fetch(&opts, &|m| eprintln!("{m}"))
                .map_err(|e| anyhow::anyhow!("{e}\n(nothing was installed: {} is as it was)", opts.dest.display()))?;
            for (f, sha) in &r.manifest.installed {
                println!("{sha}  {}", r.dest.join(f).display());
            }
            Ok(())
        }
        ClipCommand::Convert(a) => {
            let ckpt = TorchCheckpoint::open(&a.input)?;
            let tmp = a.output.with_extension(format!("tmp-{}", std::process::id()));
            let r = ckpt.write_safetensors(&tmp).and_then(|_| {
                std::fs::rename(&tmp, &a.output).map_err(|source| TorchZipError::Io { path: a.output.clone(), source })
            });
            if r.is_err() {
                let _ = std::fs::remove_file(&tmp);
            }
            r?;
            println!("wrote {} ({} tensors)", a.output.display(), ckpt.tensors().len());
            Ok(())
        }
    }
}
