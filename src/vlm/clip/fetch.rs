//! `gaze clip fetch`: downloads a CLIP checkpoint from the Hugging Face hub (or a mirror:
//! `GAZE_CLIP_ENDPOINT`) into a model folder that [`Clip::load`] reads, checked before it is
//! installed and installed whole or not at all.
//!
//! 1. `config.json` at the revision asked (`--revision` / `GAZE_CLIP_REVISION`, else the
//!    lock's commit, else `main`); the commit the hub resolved it to (`X-Repo-Commit`) is
//!    used for every later file, so that a branch moving meanwhile cannot mix two commits.
//! 2. `model.safetensors`; when the hub answers that the revision has no such file
//!    (`EntryNotFound`), `pytorch_model.bin`, converted once to `model.safetensors` by
//!    [`super::torch_zip`] (no Python needed). The loader reads only safetensors.
//! 3. `tokenizer.json` and `preprocessor_config.json` when the revision has them (the
//!    loader falls back to the committed tokenizer and CLIP's standard preprocessing).
//!
//! Each download goes to a staging folder beside the destination and is checked against
//! the size and ETag the hub declared ([`super::hub`]) and, with a lock file, against the
//! sha256 recorded there. The checkpoint's tensor names and shapes are checked against
//! ViT-B/32's (for `openai/clip-vit-base-patch32`; other repositories against their own
//! `config.json`), then the staged folder must load with [`Clip::load`]. Only then is it
//! put in place, by one rename (an exchange with the old folder where Linux can), with
//! `SHA256SUMS` and `gaze-fetch.json` (where it came from) inside. A failure at any step
//! removes the staging folder and leaves an earlier install as it was.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::hub::{self, Hub, HubError, HubOptions, RemoteFile};
use super::torch_zip::{TorchCheckpoint, TorchZipError};
use super::{Clip, ClipConfig};

/// The repository `scripts/fetch-clip.sh` fetches by default.
pub const VIT_B32_REPO: &str = "openai/clip-vit-base-patch32";
/// What an install records about its origin, inside the model folder.
pub const MANIFEST: &str = "gaze-fetch.json";
/// The installed files' sha256, in `sha256sum` format, inside the model folder.
pub const SHA256SUMS: &str = "SHA256SUMS";

const OPTIONAL: [&str; 2] = ["tokenizer.json", "preprocessor_config.json"];

/// Which tensors the checkpoint must have.
#[derive(Debug, Clone, PartialEq)]
pub enum Expect {
    /// ViT-B/32's: `config.json` must describe ViT-B/32, and the weights fit it.
    VitB32,
    /// Whatever the repository's `config.json` describes.
    AsConfigured,
}

/// What to fetch, from where, to where.
#[derive(Debug, Clone)]
pub struct FetchOptions {
    pub hub: HubOptions,
    pub repo: String,
    /// Branch, tag or commit id; `None`: the lock's commit, else `main`.
    pub revision: Option<String>,
    pub dest: PathBuf,
    /// A lock file: when it exists, its commit is fetched and every file must have the
    /// sha256 it records; when it does not, it is written after a successful fetch.
    pub lock: Option<PathBuf>,
    /// Fetch even when `dest` already holds an intact install of the same revision.
    pub force: bool,
    pub expect: Expect,
    /// Show a progress bar (on a terminal).
    pub progress: bool,
}

impl FetchOptions {
    /// `repo` into `dest` from the hub, expecting ViT-B/32 for [`VIT_B32_REPO`].
    pub fn new(repo: &str, dest: &Path) -> FetchOptions {
        FetchOptions {
            hub: HubOptions::default(),
            repo: repo.into(),
            revision: None,
            dest: dest.to_path_buf(),
            lock: None,
            force: false,
            expect: if repo == VIT_B32_REPO { Expect::VitB32 } else { Expect::AsConfigured },
            progress: false,
        }
    }
}

/// One file as it came from the hub.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceFile {
    pub sha256: String,
    pub size: u64,
    pub etag: Option<String>,
    /// Whether the ETag checked the content (else only the size was).
    pub etag_checked: bool,
}

/// Where an install came from: `gaze-fetch.json` in the model folder, and the lock file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub repo: String,
    pub endpoint: String,
    /// The revision asked for.
    pub revision: String,
    /// The commit the hub resolved it to (absent where a mirror does not say).
    pub commit: Option<String>,
    /// `model.safetensors`, or `pytorch_model.bin` when the weights were converted.
    pub weights_from: String,
    /// The files downloaded, by name.
    pub files: BTreeMap<String, SourceFile>,
    /// The files installed, by name, with their sha256 (as in `SHA256SUMS`).
    pub installed: BTreeMap<String, String>,
}

/// What a fetch did.
#[derive(Debug, Clone)]
pub struct FetchReport {
    pub dest: PathBuf,
    pub manifest: Manifest,
    /// Nothing was downloaded: `dest` already held an intact install of that revision.
    pub already_installed: bool,
    /// The lock file written by this fetch (there was none before).
    pub lock_written: Option<PathBuf>,
}

/// What can go wrong fetching. Every message names the file, URL or path at fault.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FetchError {
    #[error(transparent)]
    Hub(#[from] HubError),
    #[error("{url}: {repo} has no {file} at revision {revision}; is this a Hugging Face CLIP repository?")]
    Missing { url: String, repo: String, revision: String, file: String },
    #[error(
        "{repo} has neither model.safetensors ({safetensors_url}) nor pytorch_model.bin ({bin_url}) at revision \
         {revision}"
    )]
    NoWeights { repo: String, revision: String, safetensors_url: String, bin_url: String },
    #[error("config.json from {url} is not a CLIP config: {reason}")]
    BadConfig { url: String, reason: String },
    #[error("config.json from {url} does not describe ViT-B/32: {}", differences.join(", "))]
    NotVitB32 { url: String, differences: Vec<String> },
    #[error("{file} from {url} is not the checkpoint {against}: {}", problems.join("; "))]
    WrongTensors { file: String, url: String, against: String, problems: Vec<String> },
    #[error("{file} from {url}: {source}")]
    Unreadable { file: String, url: String, source: TorchZipError },
    #[error("the downloaded model (from {url}) does not load: {reason}")]
    DoesNotLoad { url: String, reason: String },
    #[error("lock file {}: {reason}", path.display())]
    Lock { path: PathBuf, reason: String },
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
}

fn io_at(path: &Path) -> impl Fn(std::io::Error) -> FetchError + '_ {
    move |source| FetchError::Io { path: path.to_path_buf(), source }
}

/// A folder beside the destination, removed when dropped (after an install, nothing is
/// left at its path).
struct Staging {
    path: PathBuf,
}

impl Drop for Staging {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
    }
}

fn dest_parts(dest: &Path) -> Result<(PathBuf, String), FetchError> {
    let name = dest.file_name().map(|n| n.to_string_lossy().into_owned()).filter(|n| !n.is_empty() && n != "..");
    let Some(name) = name else {
        return Err(FetchError::Io {
            path: dest.to_path_buf(),
            source: std::io::Error::other("the destination must name a folder"),
        });
    };
    let parent = dest.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    Ok((parent.to_path_buf(), name))
}

/// Removes what an interrupted fetch left beside `dest`: staging folders of processes that
/// are gone, and an old install moved aside (put back where `dest` is missing).
fn clean_leftovers(dest: &Path, log: &dyn Fn(&str)) -> Result<(), FetchError> {
    let (parent, name) = dest_parts(dest)?;
    let Ok(entries) = std::fs::read_dir(&parent) else { return Ok(()) };
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let path = e.path();
        if let Some(pid) = file.strip_prefix(&format!(".{name}.fetch-")).and_then(|r| r.split('-').next()) {
            let alive = Path::new("/proc").join(pid).exists() && pid != std::process::id().to_string();
            if !alive {
                log(&format!("removing {}, left by an interrupted fetch", path.display()));
                let _ = std::fs::remove_dir_all(&path);
            }
        } else if file.starts_with(&format!(".{name}.old-")) {
            if dest.exists() {
                let _ = std::fs::remove_dir_all(&path);
            } else {
                log(&format!("putting back {} (an install interrupted while being replaced)", dest.display()));
                std::fs::rename(&path, dest).map_err(io_at(dest))?;
            }
        }
    }
    Ok(())
}

fn staging_for(dest: &Path) -> Result<Staging, FetchError> {
    let (parent, name) = dest_parts(dest)?;
    std::fs::create_dir_all(&parent).map_err(io_at(&parent))?;
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_nanos();
    let path = parent.join(format!(".{name}.fetch-{}-{nanos}", std::process::id()));
    std::fs::create_dir(&path).map_err(io_at(&path))?;
    Ok(Staging { path })
}

/// Puts the staged folder at `dest`, replacing what was there in one step.
fn install(staged: &Path, dest: &Path) -> Result<(), FetchError> {
    let (parent, name) = dest_parts(dest)?;
    if !dest.exists() {
        std::fs::rename(staged, dest).map_err(io_at(dest))?;
    } else if exchange(staged, dest).is_ok() {
        // `staged` now holds the old install.
        let _ = std::fs::remove_dir_all(staged);
    } else {
        let old = parent.join(format!(".{name}.old-{}", std::process::id()));
        std::fs::rename(dest, &old).map_err(io_at(dest))?;
        if let Err(e) = std::fs::rename(staged, dest) {
            let _ = std::fs::rename(&old, dest);
            return Err(FetchError::Io { path: dest.to_path_buf(), source: e });
        }
        let _ = std::fs::remove_dir_all(&old);
    }
    if let Ok(d) = std::fs::File::open(&parent) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Swaps two paths atomically (Linux's `renameat2(RENAME_EXCHANGE)`).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let ca = std::ffi::CString::new(a.as_os_str().as_bytes())?;
    let cb = std::ffi::CString::new(b.as_os_str().as_bytes())?;
    // SAFETY: both pointers are valid NUL-terminated strings that outlive the call.
    let r = unsafe { libc::renameat2(libc::AT_FDCWD, ca.as_ptr(), libc::AT_FDCWD, cb.as_ptr(), libc::RENAME_EXCHANGE) };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn exchange(_: &Path, _: &Path) -> std::io::Result<()> {
    Err(std::io::Error::from(std::io::ErrorKind::Unsupported))
}

/// Name, dtype and shape of every tensor in a safetensors file, from its header.
fn safetensors_tensors(path: &Path) -> Result<Vec<(String, String, Vec<usize>)>, String> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let size = f.metadata().map_err(|e| e.to_string())?.len();
    let mut n = [0u8; 8];
    f.read_exact(&mut n).map_err(|_| "shorter than a safetensors header".to_string())?;
    let n = u64::from_le_bytes(n);
    if n > size.saturating_sub(8) || n > 100 << 20 {
        return Err(format!("not a safetensors file (its header would be {n} bytes)"));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(|e| e.to_string())?;
    let header: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(&header).map_err(|e| format!("not a safetensors file (header: {e})"))?;
    let data = size - 8 - n;
    let mut out = Vec::new();
    for (name, info) in header {
        if name == "__metadata__" {
            continue;
        }
        let dtype = info["dtype"].as_str().unwrap_or("?").to_string();
        let shape: Vec<usize> = info["shape"]
            .as_array()
            .map(|a| a.iter().filter_map(|d| d.as_u64().map(|d| d as usize)).collect())
            .unwrap_or_default();
        let end = info["data_offsets"][1].as_u64().unwrap_or(u64::MAX);
        if end > data {
            return Err(format!("tensor `{name}` lies past the end of the file (a truncated file?)"));
        }
        out.push((name, dtype, shape));
    }
    Ok(out)
}

/// Checks tensor names, shapes and dtypes against what the config implies.
fn check_tensors(
    file: &str,
    url: &str,
    against: &str,
    tensors: &[(String, String, Vec<usize>)],
    expected: &BTreeMap<String, Vec<i64>>,
) -> Result<(), FetchError> {
    let found: BTreeMap<&str, (&str, Vec<i64>)> =
        tensors.iter().map(|(n, d, s)| (n.as_str(), (d.as_str(), s.iter().map(|&x| x as i64).collect()))).collect();
    let mut problems = Vec::new();
    for (name, shape) in expected {
        match found.get(name.as_str()) {
            None => problems.push(format!("tensor `{name}` is missing (expected {shape:?})")),
            Some((_, s)) if s != shape => problems.push(format!("tensor `{name}` has shape {s:?}, expected {shape:?}")),
            Some((d, _)) if !matches!(*d, "F32" | "F16" | "BF16" | "F64") => {
                problems.push(format!("tensor `{name}` has dtype {d}, expected a floating-point one"))
            }
            _ => {}
        }
    }
    for (name, (_, s)) in &found {
        if !expected.contains_key(*name) && !ClipConfig::is_unused_tensor(name) {
            problems.push(format!("tensor `{name}` {s:?} is not part of the model"));
        }
    }
    if problems.is_empty() {
        return Ok(());
    }
    let n = problems.len();
    if n > 4 {
        problems.truncate(4);
        problems.push(format!("and {} more problem(s)", n - 4));
    }
    Err(FetchError::WrongTensors { file: file.into(), url: url.into(), against: against.into(), problems })
}

fn read_lock(path: &Path) -> Result<Option<Manifest>, FetchError> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| FetchError::Lock { path: path.into(), reason: format!("not a gaze fetch lock: {e}") }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(FetchError::Lock { path: path.into(), reason: e.to_string() }),
    }
}

fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
    std::fs::write(&tmp, bytes)?;
    std::fs::File::open(&tmp)?.sync_all()?;
    std::fs::rename(&tmp, path)
}

/// Reads an install's `SHA256SUMS`: file name → sha256.
fn read_sums(dir: &Path) -> Option<BTreeMap<String, String>> {
    let text = std::fs::read_to_string(dir.join(SHA256SUMS)).ok()?;
    Some(
        text.lines()
            .filter_map(|l| l.split_once("  ").map(|(h, f)| (f.trim().to_string(), h.trim().to_string())))
            .collect(),
    )
}

/// What a model folder holds, as `gaze doctor` reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct Inspection {
    pub dir: PathBuf,
    /// `model.safetensors` and `config.json` are there.
    pub present: bool,
    /// Where it came from, when `gaze clip fetch` installed it.
    pub manifest: Option<Manifest>,
    /// Each file's sha256 as it is now, and what `SHA256SUMS` recorded (`None`: not recorded).
    pub files: Vec<(String, String, Option<String>)>,
}

impl Inspection {
    /// Files whose sha256 differs from the one recorded at install.
    pub fn changed(&self) -> Vec<&str> {
        self.files
            .iter()
            .filter(|(_, now, was)| was.as_ref().is_some_and(|w| w != now))
            .map(|(f, ..)| f.as_str())
            .collect()
    }
}

/// Hashes a model folder's files and compares them with what its install recorded.
pub fn inspect(dir: &Path) -> Result<Inspection, FetchError> {
    let present = dir.join("model.safetensors").is_file() && dir.join("config.json").is_file();
    let manifest = std::fs::read_to_string(dir.join(MANIFEST)).ok().and_then(|t| serde_json::from_str(&t).ok());
    let sums = read_sums(dir).unwrap_or_default();
    let mut names: Vec<String> = sums.keys().cloned().collect();
    for f in ["model.safetensors", "config.json"].iter().chain(OPTIONAL.iter()) {
        if !names.iter().any(|n| n == f) && dir.join(f).is_file() {
            names.push((*f).to_string());
        }
    }
    let mut files = Vec::new();
    for name in names {
        let path = dir.join(&name);
        let now = if path.is_file() { hub::sha256_file(&path).map_err(io_at(&path))? } else { "missing".into() };
        files.push((name.clone(), now, sums.get(&name).cloned()));
    }
    Ok(Inspection { dir: dir.to_path_buf(), present, manifest, files })
}

/// Whether `dest` already holds an intact install of what is asked.
fn installed_already(opts: &FetchOptions, revision: Option<&str>) -> Option<Manifest> {
    let m: Manifest = serde_json::from_str(&std::fs::read_to_string(opts.dest.join(MANIFEST)).ok()?).ok()?;
    let same_revision = match revision {
        None => true,
        Some(r) => r == m.revision || m.commit.as_deref() == Some(r),
    };
    if m.repo != opts.repo || !same_revision {
        return None;
    }
    let ins = inspect(&opts.dest).ok()?;
    let intact = ins.present && ins.changed().is_empty() && m.installed.keys().all(|f| opts.dest.join(f).is_file());
    intact.then_some(m)
}

/// Fetches, checks and installs. `log` gets one line per step.
pub fn fetch(opts: &FetchOptions, log: &dyn Fn(&str)) -> Result<FetchReport, FetchError> {
    let lock = match &opts.lock {
        Some(p) => read_lock(p)?,
        None => None,
    };
    if let (Some(l), Some(p)) = (&lock, &opts.lock) {
        if l.repo != opts.repo {
            return Err(FetchError::Lock {
                path: p.clone(),
                reason: format!("it pins {}, not {} (remove it to fetch another repository)", l.repo, opts.repo),
            });
        }
    }
    let pinned = lock.as_ref().map(|l| l.commit.clone().unwrap_or_else(|| l.revision.clone()));
    if let (Some(asked), Some(pin), Some(p)) = (&opts.revision, &pinned, &opts.lock) {
        if asked != pin {
            return Err(FetchError::Lock {
                path: p.clone(),
                reason: format!(
                    "it pins commit {pin}, but revision {asked} was asked for (remove the lock file to move to another \
                     revision)"
                ),
            });
        }
    }
    let revision = opts.revision.clone().or(pinned).unwrap_or_else(|| "main".into());

    clean_leftovers(&opts.dest, log)?;
    if !opts.force {
        let wanted = opts.revision.as_deref().or(lock.as_ref().and_then(|l| l.commit.as_deref()));
        if let Some(m) = installed_already(opts, wanted) {
            log(&format!(
                "{} ({}) is already installed in {}, intact; --force fetches it again",
                m.repo,
                m.commit.as_deref().unwrap_or(&m.revision),
                opts.dest.display()
            ));
            return Ok(FetchReport {
                dest: opts.dest.clone(),
                manifest: m,
                already_installed: true,
                lock_written: None,
            });
        }
    }

    let hub = Hub::new(opts.hub.clone());
    let staging = staging_for(&opts.dest)?;
    let stage = staging.path.clone();
    let repo = opts.repo.as_str();
    let mut files: BTreeMap<String, SourceFile> = BTreeMap::new();
    let download = |remote: &RemoteFile, files: &mut BTreeMap<String, SourceFile>| -> Result<(), FetchError> {
        let size = remote.size.map(|s| format!(" ({})", fmt_bytes(s))).unwrap_or_default();
        log(&format!("downloading {repo}/{}{size}", remote.file));
        let bar = ProgressBar::new(opts.progress && remote.size.is_some_and(|s| s > 1 << 20));
        let d = hub.download(remote, &stage.join(&remote.file), &|got, total| bar.update(got, total), log)?;
        bar.finish();
        if !d.etag_checked {
            log(&format!("warning: {} has no hash as ETag; only its size was checked", remote.url));
        }
        files.insert(
            remote.file.clone(),
            SourceFile { sha256: d.sha256, size: d.size, etag: remote.etag.clone(), etag_checked: d.etag_checked },
        );
        Ok(())
    };

    // 1. config.json, and the commit the revision stands for.
    let Some(config) = hub.metadata(repo, &revision, "config.json", log)? else {
        return Err(FetchError::Missing {
            url: hub.resolve_url(repo, &revision, "config.json"),
            repo: repo.into(),
            revision: revision.clone(),
            file: "config.json".into(),
        });
    };
    let commit = config.commit.clone();
    let at = commit.clone().unwrap_or_else(|| revision.clone());
    match &commit {
        Some(c) if *c != revision => log(&format!("{repo}: revision {revision} is commit {c}")),
        _ => {}
    }
    download(&config, &mut files)?;
    let clip_config = ClipConfig::from_file(&stage.join("config.json"))
        .map_err(|e| FetchError::BadConfig { url: config.url.clone(), reason: e.to_string() })?;
    let (expected, against) = match opts.expect {
        Expect::VitB32 => {
            let differences = clip_config.shape_differences(&ClipConfig::vit_b32());
            if !differences.is_empty() {
                return Err(FetchError::NotVitB32 { url: config.url.clone(), differences });
            }
            (ClipConfig::vit_b32().tensor_shapes(), "ViT-B/32's".to_string())
        }
        Expect::AsConfigured => (clip_config.tensor_shapes(), "its config.json describes".to_string()),
    };

    // 2. The weights: model.safetensors, else pytorch_model.bin converted.
    let weights_from;
    let weights_url;
    if let Some(st) = hub.metadata(repo, &at, "model.safetensors", log)? {
        download(&st, &mut files)?;
        let tensors =
            safetensors_tensors(&stage.join("model.safetensors")).map_err(|reason| FetchError::WrongTensors {
                file: st.file.clone(),
                url: st.url.clone(),
                against: against.clone(),
                problems: vec![reason],
            })?;
        check_tensors(&st.file, &st.url, &against, &tensors, &expected)?;
        weights_from = st.file.clone();
        weights_url = st.url.clone();
    } else {
        let safetensors_url = hub.resolve_url(repo, &at, "model.safetensors");
        log(&format!("{repo} has no model.safetensors at {at}; trying pytorch_model.bin"));
        let Some(bin) = hub.metadata(repo, &at, "pytorch_model.bin", log)? else {
            return Err(FetchError::NoWeights {
                repo: repo.into(),
                revision: at.clone(),
                safetensors_url,
                bin_url: hub.resolve_url(repo, &at, "pytorch_model.bin"),
            });
        };
        download(&bin, &mut files)?;
        let bin_path = stage.join(&bin.file);
        let unreadable = |source| FetchError::Unreadable { file: bin.file.clone(), url: bin.url.clone(), source };
        let ckpt = TorchCheckpoint::open(&bin_path).map_err(unreadable)?;
        let tensors: Vec<(String, String, Vec<usize>)> =
            ckpt.tensors().iter().map(|t| (t.name.clone(), format!("{:?}", t.dtype), t.shape.clone())).collect();
        check_tensors(&bin.file, &bin.url, &against, &tensors, &expected)?;
        log(&format!("converting {} to model.safetensors", bin.file));
        ckpt.write_safetensors(&stage.join("model.safetensors")).map_err(unreadable)?;
        std::fs::remove_file(&bin_path).map_err(io_at(&bin_path))?;
        weights_from = bin.file.clone();
        weights_url = bin.url.clone();
    }

    // 3. What the loader uses when it is there.
    for file in OPTIONAL {
        match hub.metadata(repo, &at, file, log)? {
            Some(remote) => download(&remote, &mut files)?,
            None => log(&format!("{repo} has no {file} at {at}; the loader's default is used")),
        }
    }

    if let (Some(l), Some(p)) = (&lock, &opts.lock) {
        let mut problems = Vec::new();
        for (f, was) in &l.files {
            match files.get(f) {
                None => problems.push(format!("{f} is pinned but was not fetched")),
                Some(now) if now.sha256 != was.sha256 => {
                    problems.push(format!("{f} has sha256 {}, the lock pins {}", now.sha256, was.sha256))
                }
                _ => {}
            }
        }
        for f in files.keys().filter(|f| !l.files.contains_key(*f)) {
            problems.push(format!("{f} was fetched but is not pinned"));
        }
        if !problems.is_empty() {
            return Err(FetchError::Lock {
                path: p.clone(),
                reason: format!(
                    "{}; nothing was installed (if the model changed on purpose, remove the lock file and fetch again)",
                    problems.join("; ")
                ),
            });
        }
        log(&format!("every file matches the sha256 pinned in {}", p.display()));
    }

    Clip::load(&stage).map_err(|e| FetchError::DoesNotLoad { url: weights_url.clone(), reason: e.to_string() })?;

    let mut installed = BTreeMap::new();
    let mut sums = String::new();
    let mut names: Vec<&str> = vec!["config.json", "model.safetensors"];
    names.extend(OPTIONAL.iter().copied().filter(|f| files.contains_key(*f)));
    names.sort_unstable();
    for f in names {
        let sha = match files.get(f) {
            Some(s) if f != "model.safetensors" || weights_from == "model.safetensors" => s.sha256.clone(),
            _ => hub::sha256_file(&stage.join(f)).map_err(io_at(&stage.join(f)))?,
        };
        sums.push_str(&format!("{sha}  {f}\n"));
        installed.insert(f.to_string(), sha);
    }
    let manifest = Manifest {
        repo: repo.into(),
        endpoint: hub.options().endpoint.clone(),
        revision: revision.clone(),
        commit: commit.clone(),
        weights_from,
        files,
        installed,
    };
    let json = serde_json::to_string_pretty(&manifest).expect("a manifest serializes");
    std::fs::write(stage.join(SHA256SUMS), &sums).map_err(io_at(&stage.join(SHA256SUMS)))?;
    std::fs::write(stage.join(MANIFEST), &json).map_err(io_at(&stage.join(MANIFEST)))?;
    for f in manifest.installed.keys().map(String::as_str).chain([SHA256SUMS, MANIFEST]) {
        let p = stage.join(f);
        std::fs::File::open(&p).and_then(|f| f.sync_all()).map_err(io_at(&p))?;
    }

    install(&stage, &opts.dest)?;
    drop(staging);
    log(&format!(
        "{repo} ({}) is installed in {}{}",
        commit.as_deref().unwrap_or(&revision),
        opts.dest.display(),
        if manifest.weights_from == "pytorch_model.bin" { " (weights converted from pytorch_model.bin)" } else { "" }
    ));

    let mut lock_written = None;
    if let (None, Some(p)) = (&lock, &opts.lock) {
        write_atomically(p, json.as_bytes())
            .map_err(|e| FetchError::Lock { path: p.clone(), reason: format!("cannot write it: {e}") })?;
        log(&format!(
            "no lock file yet: recorded the commit and every file's sha256 in {} (commit it: later fetches then get \
             exactly these files)",
            p.display()
        ));
        lock_written = Some(p.clone());
    }
    Ok(FetchReport { dest: opts.dest.clone(), manifest, already_installed: false, lock_written })
}

fn fmt_bytes(n: u64) -> String {
    match n {
        n if n >= 1 << 20 => format!("{:.1} MB", n as f64 / 1e6),
        n if n >= 1 << 10 => format!("{:.1} kB", n as f64 / 1e3),
        n => format!("{n} bytes"),
    }
}

/// A progress bar on a terminal (stderr); nothing otherwise.
struct ProgressBar(Option<indicatif::ProgressBar>);

impl ProgressBar {
    fn new(show: bool) -> Self {
        use std::io::IsTerminal;
        ProgressBar((show && std::io::stderr().is_terminal()).then(|| {
            let b = indicatif::ProgressBar::new(0);
            if let Ok(style) =
                indicatif::ProgressStyle::with_template("{bar:40} {bytes}/{total_bytes} {bytes_per_sec}, {eta} left")
            {
                b.set_style(style);
            }
            b
        }))
    }

    fn update(&self, got: u64, total: Option<u64>) {
        if let Some(b) = &self.0 {
            if let Some(t) = total {
                b.set_length(t);
            }
            b.set_position(got);
        }
    }

    fn finish(&self) {
        if let Some(b) = &self.0 {
            b.finish_and_clear();
        }
    }
}
