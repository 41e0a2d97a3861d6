//! The part of the Hugging Face hub's HTTP protocol that `gaze clip fetch` speaks, as
//! `huggingface_hub`'s `hf_hub_download` does:
//!
//! - `HEAD {endpoint}/{repo}/resolve/{revision}/{file}` (with `Accept-Encoding: identity`, so
//!   sizes are the file's) gives the file's metadata without following redirects to a CDN:
//!   `X-Repo-Commit` (the commit the revision resolved to), the ETag (`X-Linked-Etag` for a
//!   Git LFS file, else `ETag`: the sha256 of an LFS file, the Git blob id of a small one),
//!   the size (`X-Linked-Size`, else `Content-Length`), and for LFS files a `302` whose
//!   `Location` is the CDN URL to download from. Relative redirects (a renamed repository)
//!   are followed.
//! - A 404 carries `X-Error-Code`: `EntryNotFound` (no such file at that revision: the one
//!   answer that means "try another file"), `RevisionNotFound`, `RepoNotFound`; `GatedRepo`
//!   comes with 403, and 401 means a private or missing repository.
//! - `GET` of the location downloads the file.
//!
//! Downloads are checked against what the HEAD declared: the size, and the ETag when it is
//! a hash (64 hex digits: sha256; 40: the Git blob id, sha1 of `blob <size>\0` + content).

use std::fs::File;
use std::io::{Read, Write};
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use sha2::Digest;

/// The Hugging Face hub.
pub const DEFAULT_ENDPOINT: &str = "https://huggingface.co";

/// What the hub says about one file at one revision.
#[derive(Debug, Clone, PartialEq)]
pub struct RemoteFile {
    pub file: String,
    /// The `/resolve/` URL asked.
    pub url: String,
    /// Where to download it from: the CDN for LFS files, else the resolve URL.
    pub location: String,
    pub commit: Option<String>,
    pub etag: Option<String>,
    pub size: Option<u64>,
}

impl RemoteFile {
    /// How the ETag can check a download, if it can.
    pub fn etag_kind(&self) -> EtagKind {
        match &self.etag {
            Some(e) if e.len() == 64 && e.bytes().all(|b| b.is_ascii_hexdigit()) => EtagKind::Sha256,
            Some(e) if e.len() == 40 && e.bytes().all(|b| b.is_ascii_hexdigit()) => EtagKind::GitBlob,
            Some(_) => EtagKind::Opaque,
            None => EtagKind::Missing,
        }
    }
}

/// What an ETag is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EtagKind {
    /// The sha256 of the content (a Git LFS file).
    Sha256,
    /// The Git blob id of the content (a file stored in Git itself).
    GitBlob,
    /// Something else (a mirror's own ETag): it cannot check the content.
    Opaque,
    Missing,
}

/// A downloaded file, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct Downloaded {
    pub sha256: String,
    pub size: u64,
    /// Whether the ETag checked the content (else only its size was checked).
    pub etag_checked: bool,
}

/// What can go wrong talking to the hub. Every message names the URL.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum HubError {
    #[error(
        "{url}: the hub has no revision `{revision}` of {repo} (a branch, tag or commit id; check GAZE_CLIP_REVISION)"
    )]
    RevisionNotFound { url: String, repo: String, revision: String },
    #[error(
        "{url}: the hub has no repository {repo} (or it is private; HTTP {status}); check the repository name \
         and GAZE_CLIP_ENDPOINT"
    )]
    RepoNotFound { url: String, repo: String, status: u16 },
    #[error("{url}: {repo} is gated (HTTP {status}): accept its terms on the hub first")]
    Gated { url: String, repo: String, status: u16 },
    #[error("{url}: HTTP {status}{}", status_detail(*status, detail.as_deref()))]
    Status { url: String, status: u16, detail: Option<String> },
    #[error("{url}: more than {max} redirects")]
    TooManyRedirects { url: String, max: usize },
    #[error("{url}: {reason}")]
    Transport { url: String, reason: String },
    #[error("{url}: {}; the server stopped answering", stalled(*got, *expected, *idle))]
    Stalled { url: String, got: u64, expected: Option<u64>, idle: Duration },
    #[error("{url}: the download ended after {got} of {} bytes (a truncated download: try again)", fmt_size(*expected))]
    Truncated { url: String, got: u64, expected: Option<u64> },
    #[error("{url}: {file} has {got} bytes, but the hub declared {declared}")]
    WrongSize { url: String, file: String, got: u64, declared: u64 },
    #[error(
        "{url}: {file} does not match its ETag: the hub declared {kind} {declared}, the download has {got} \
         (corrupted on the way, or changed at the source)"
    )]
    WrongEtag { url: String, file: String, kind: &'static str, declared: String, got: String },
    #[error("cannot write {}: {source}", path.display())]
    Write { path: std::path::PathBuf, source: std::io::Error },
    /// A download that failed, with the file and its `/resolve/` URL (the failing URL
    /// itself may be a CDN's).
    #[error("downloading {file} ({url}): {source}")]
    Download { file: String, url: String, source: Box<HubError> },
}

fn status_detail(status: u16, detail: Option<&str>) -> String {
    match (detail, status) {
        (Some(d), _) => format!(" ({d})"),
        (None, 429) => " (too many requests: try again later)".into(),
        (None, s) if s >= 500 => " (a server error: try again later)".into(),
        (None, _) => String::new(),
    }
}

fn stalled(got: u64, expected: Option<u64>, idle: Duration) -> String {
    let secs = idle.as_secs_f64();
    if got == 0 && expected.is_none() {
        format!("no answer for {secs} s")
    } else {
        format!("no data for {secs} s after {got} of {} bytes", fmt_size(expected))
    }
}

fn fmt_size(s: Option<u64>) -> String {
    s.map_or("an unknown number of".into(), |n| n.to_string())
}

impl HubError {
    /// Worth another try: the connection, not the content, failed.
    pub fn is_transient(&self) -> bool {
        match self {
            HubError::Transport { .. } | HubError::Stalled { .. } | HubError::Truncated { .. } => true,
            HubError::Status { status, .. } => *status == 429 || *status >= 500,
            HubError::Download { source, .. } => source.is_transient(),
            _ => false,
        }
    }
}

/// How to reach the hub.
#[derive(Debug, Clone)]
pub struct HubOptions {
    /// Base URL, without a trailing slash (`GAZE_CLIP_ENDPOINT`; a mirror, or a test's server).
    pub endpoint: String,
    /// How long a connection may stay silent (connecting, waiting for the answer, between
    /// two reads of a download) before the server counts as not answering.
    pub idle_timeout: Duration,
    /// Further tries after a transient failure (a dropped connection, a stall, 5xx).
    pub retries: u32,
    /// Wait before each further try.
    pub retry_delay: Duration,
}

impl Default for HubOptions {
    fn default() -> Self {
        HubOptions {
            endpoint: DEFAULT_ENDPOINT.into(),
            idle_timeout: Duration::from_secs(60),
            retries: 3,
            retry_delay: Duration::from_secs(2),
        }
    }
}

/// A client of one hub.
pub struct Hub {
    opts: HubOptions,
    /// Follows no redirect: the HEAD must see the hub's own answer.
    head_agent: ureq::Agent,
    /// Follows the CDN's redirects, if it has any.
    get_agent: ureq::Agent,
}

const MAX_RELATIVE_REDIRECTS: usize = 5;

fn agent(opts: &HubOptions, redirects: u32) -> ureq::Agent {
    // rustls deprecates ring's provider for lacking post-quantum key exchange; for public
    // weights checked against their sha256 that is no loss, and aws-lc-rs (which has it)
    // is a much longer C build on the small machines gaze targets.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let tls = ureq::tls::TlsConfig::builder()
        .provider(ureq::tls::TlsProvider::Rustls)
        .unversioned_rustls_crypto_provider(Arc::new(provider))
        .build();
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .max_redirects(redirects)
        .max_redirects_will_error(false)
        .user_agent(concat!("gaze/", env!("CARGO_PKG_VERSION")))
        .timeout_connect(Some(opts.idle_timeout))
        .timeout_recv_response(Some(opts.idle_timeout))
        .timeout_per_read(Some(opts.idle_timeout))
        .tls_config(tls)
        .build()
        .into()
}

/// Percent-encodes a path segment (a revision such as `refs/pr/1` becomes `refs%2Fpr%2F1`).
fn quote(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'.' | b'_' | b'~' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// `scheme://host[:port]` of a URL.
fn origin(url: &str) -> &str {
    let after = url.find("://").map_or(0, |i| i + 3);
    url[after..].find('/').map_or(url, |i| &url[..after + i])
}

fn header(resp: &ureq::http::Response<ureq::Body>, name: &str) -> Option<String> {
    resp.headers().get(name).and_then(|v| v.to_str().ok()).map(str::to_string)
}

/// An ETag as the hub means it: without `W/` and quotes.
fn normalize_etag(e: &str) -> String {
    e.trim().trim_start_matches("W/").trim_matches('"').to_string()
}

fn transport(url: &str, e: ureq::Error, idle: Duration) -> HubError {
    match e {
        ureq::Error::Timeout(_) => HubError::Stalled { url: url.into(), got: 0, expected: None, idle },
        ureq::Error::HostNotFound => HubError::Transport { url: url.into(), reason: "host not found".into() },
        ureq::Error::ConnectionFailed => HubError::Transport { url: url.into(), reason: "connection failed".into() },
        ureq::Error::Io(io) if io.kind() == std::io::ErrorKind::TimedOut => {
            HubError::Stalled { url: url.into(), got: 0, expected: None, idle }
        }
        e => HubError::Transport { url: url.into(), reason: e.to_string() },
    }
}

impl Hub {
    pub fn new(opts: HubOptions) -> Hub {
        let opts = HubOptions { endpoint: opts.endpoint.trim_end_matches('/').to_string(), ..opts };
        Hub { head_agent: agent(&opts, 0), get_agent: agent(&opts, 5), opts }
    }

    pub fn options(&self) -> &HubOptions {
        &self.opts
    }

    /// The `/resolve/` URL of a file.
    pub fn resolve_url(&self, repo: &str, revision: &str, file: &str) -> String {
        format!("{}/{repo}/resolve/{}/{file}", self.opts.endpoint, quote(revision))
    }

    fn retrying<T>(&self, mut f: impl FnMut() -> Result<T, HubError>, log: &dyn Fn(&str)) -> Result<T, HubError> {
        let mut tries = 0;
        loop {
            match f() {
                Err(e) if e.is_transient() && tries < self.opts.retries => {
                    tries += 1;
                    log(&format!("{e}; trying again ({tries} of {})", self.opts.retries));
                    std::thread::sleep(self.opts.retry_delay);
                }
                r => return r,
            }
        }
    }

    /// A file's metadata; `None` when the hub says the revision has no such file
    /// (`EntryNotFound`, or a 404 without an error code, as a plain mirror answers).
    pub fn metadata(
        &self,
        repo: &str,
        revision: &str,
        file: &str,
        log: &dyn Fn(&str),
    ) -> Result<Option<RemoteFile>, HubError> {
        self.retrying(|| self.head(repo, revision, file), log)
    }

    fn head(&self, repo: &str, revision: &str, file: &str) -> Result<Option<RemoteFile>, HubError> {
        let first = self.resolve_url(repo, revision, file);
        let mut url = first.clone();
        for _ in 0..=MAX_RELATIVE_REDIRECTS {
            let resp = self
                .head_agent
                .head(&url)
                .header("Accept-Encoding", "identity")
                .call()
                .map_err(|e| transport(&url, e, self.opts.idle_timeout))?;
            let status = resp.status().as_u16();
            let location = header(&resp, "location");
            if (300..400).contains(&status) {
                let Some(loc) = location else {
                    return Err(HubError::Status { url, status, detail: Some("a redirect without a Location".into()) });
                };
                if !loc.contains("://") {
                    // Same site (a renamed repository): follow, as huggingface_hub does.
                    url = if loc.starts_with('/') {
                        format!("{}{loc}", origin(&url))
                    } else {
                        format!("{}/{loc}", url.rsplit_once('/').map_or(url.as_str(), |(a, _)| a))
                    };
                    continue;
                }
                return Ok(Some(self.remote(file, &first, &resp, loc)));
            }
            let code = header(&resp, "x-error-code");
            let message = header(&resp, "x-error-message");
            return match (status, code.as_deref()) {
                (200..=299, _) => Ok(Some(self.remote(file, &first, &resp, url.clone()))),
                (_, Some("EntryNotFound")) | (404, None) => Ok(None),
                (_, Some("RevisionNotFound")) => {
                    Err(HubError::RevisionNotFound { url, repo: repo.into(), revision: revision.into() })
                }
                (_, Some("GatedRepo")) | (403, _) => Err(HubError::Gated { url, repo: repo.into(), status }),
                (_, Some("RepoNotFound")) | (401, _) => Err(HubError::RepoNotFound { url, repo: repo.into(), status }),
                _ => Err(HubError::Status { url, status, detail: message.or(code) }),
            };
        }
        Err(HubError::TooManyRedirects { url: first, max: MAX_RELATIVE_REDIRECTS })
    }

    fn remote(&self, file: &str, url: &str, resp: &ureq::http::Response<ureq::Body>, location: String) -> RemoteFile {
        let size = header(resp, "x-linked-size")
            .or_else(|| header(resp, "content-length"))
            .and_then(|s| s.trim().parse().ok());
        RemoteFile {
            file: file.into(),
            url: url.into(),
            location,
            commit: header(resp, "x-repo-commit"),
            etag: header(resp, "x-linked-etag").or_else(|| header(resp, "etag")).map(|e| normalize_etag(&e)),
            size,
        }
    }

    /// Downloads `remote` to `to` (created or truncated), checks its size and ETag, and
    /// returns its sha256. On failure `to` may hold part of the file: the caller's staging
    /// folder is removed as a whole.
    pub fn download(
        &self,
        remote: &RemoteFile,
        to: &Path,
        progress: &dyn Fn(u64, Option<u64>),
        log: &dyn Fn(&str),
    ) -> Result<Downloaded, HubError> {
        let got = self.retrying(
            || {
                self.get(remote, to, progress).map_err(|e| HubError::Download {
                    file: remote.file.clone(),
                    url: remote.url.clone(),
                    source: Box::new(e),
                })
            },
            log,
        )?;
        let (sha256, size) = got;
        let url = &remote.url;
        if let Some(declared) = remote.size {
            if declared != size {
                return Err(HubError::WrongSize { url: url.clone(), file: remote.file.clone(), got: size, declared });
            }
        }
        let declared = remote.etag.clone().unwrap_or_default();
        let wrong = |kind: &'static str, got: String| HubError::WrongEtag {
            url: url.clone(),
            file: remote.file.clone(),
            kind,
            declared: declared.clone(),
            got,
        };
        let etag_checked = match remote.etag_kind() {
            EtagKind::Sha256 => {
                if !sha256.eq_ignore_ascii_case(&declared) {
                    return Err(wrong("sha256", sha256));
                }
                true
            }
            EtagKind::GitBlob => {
                let blob = git_blob_id(to).map_err(|e| HubError::Write { path: to.to_path_buf(), source: e })?;
                if !blob.eq_ignore_ascii_case(&declared) {
                    return Err(wrong("Git blob id", blob));
                }
                true
            }
            EtagKind::Opaque | EtagKind::Missing => false,
        };
        Ok(Downloaded { sha256, size, etag_checked })
    }

    fn get(
        &self,
        remote: &RemoteFile,
        to: &Path,
        progress: &dyn Fn(u64, Option<u64>),
    ) -> Result<(String, u64), HubError> {
        let url = remote.location.as_str();
        let idle = self.opts.idle_timeout;
        let resp = self
            .get_agent
            .get(url)
            .header("Accept-Encoding", "identity")
            .call()
            .map_err(|e| transport(url, e, idle))?;
        let status = resp.status().as_u16();
        if status != 200 {
            let detail = header(&resp, "x-error-message").or_else(|| header(&resp, "x-error-code"));
            return Err(HubError::Status { url: url.into(), status, detail });
        }
        let announced: Option<u64> = header(&resp, "content-length").and_then(|s| s.trim().parse().ok());
        let expected = remote.size.or(announced);
        let write_err = |e| HubError::Write { path: to.to_path_buf(), source: e };
        let mut out = File::create(to).map_err(write_err)?;
        let mut reader = resp.into_body().into_reader();
        let mut hasher = sha2::Sha256::new();
        let mut buf = vec![0u8; 1 << 20];
        let mut got = 0u64;
        loop {
            let n = match reader.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => n,
                Err(e) => {
                    return Err(match ureq::Error::from(e) {
                        ureq::Error::Timeout(_) | ureq::Error::BodyStalled => {
                            HubError::Stalled { url: url.into(), got, expected, idle }
                        }
                        ureq::Error::Io(io) if io.kind() == std::io::ErrorKind::TimedOut => {
                            HubError::Stalled { url: url.into(), got, expected, idle }
                        }
                        ureq::Error::Io(io)
                            if matches!(
                                io.kind(),
                                std::io::ErrorKind::UnexpectedEof
                                    | std::io::ErrorKind::ConnectionReset
                                    | std::io::ErrorKind::ConnectionAborted
                                    | std::io::ErrorKind::BrokenPipe
                            ) =>
                        {
                            HubError::Truncated { url: url.into(), got, expected }
                        }
                        e => HubError::Transport { url: url.into(), reason: format!("after {got} bytes: {e}") },
                    })
                }
            };
            out.write_all(&buf[..n]).map_err(write_err)?;
            hasher.update(&buf[..n]);
            got += n as u64;
            progress(got, expected);
        }
        if let Some(want) = announced.or(expected) {
            if got < want {
                return Err(HubError::Truncated { url: url.into(), got, expected: Some(want) });
            }
        }
        out.sync_all().map_err(write_err)?;
        Ok((hex(&hasher.finalize()), got))
    }
}

/// Lower-case hex digits.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The sha256 of a file.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut f = File::open(path)?;
    let mut h = sha2::Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(hex(&h.finalize()))
}

/// The Git blob id of a file: sha1 of `blob <size>\0` and the content.
pub fn git_blob_id(path: &Path) -> std::io::Result<String> {
    use sha1::Digest as _;
    let size = std::fs::metadata(path)?.len();
    let mut h = sha1::Sha1::new();
    h.update(format!("blob {size}\0").as_bytes());
    let mut f = File::open(path)?;
    std::io::copy(&mut f, &mut h)?;
    Ok(hex(&h.finalize()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_are_built_as_the_hub_expects() {
        let hub = Hub::new(HubOptions { endpoint: "https://mirror.example/hf/".into(), ..HubOptions::default() });
        assert_eq!(
            hub.resolve_url("openai/clip-vit-base-patch32", "refs/pr/1", "config.json"),
            "https://mirror.example/hf/openai/clip-vit-base-patch32/resolve/refs%2Fpr%2F1/config.json"
        );
        assert_eq!(origin("http://127.0.0.1:8080/a/b"), "http://127.0.0.1:8080");
        assert_eq!(normalize_etag("W/\"abc\""), "abc");
    }

    #[test]
    fn git_blob_ids_match_git() {
        // `printf 'hello\n' | git hash-object --stdin`
        let dir = std::env::temp_dir().join(format!("gaze-hub-blob-{}", std::process::id()));
        std::fs::write(&dir, b"hello\n").unwrap();
        assert_eq!(git_blob_id(&dir).unwrap(), "ce013625030ba8dba906f756967f9e9ca394464a");
        std::fs::remove_file(&dir).unwrap();
    }
}
