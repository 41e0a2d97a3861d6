//! A local stand-in for the Hugging Face hub: the part of its protocol `gaze clip fetch`
//! uses, as huggingface_hub's `file_download.py` relies on it.
//!
//! - `HEAD`/`GET /{repo}/resolve/{revision}/{file}`, where the revision is a branch
//!   (`main`) or the repository's commit id:
//!   - a small file: 200, `ETag: "<git blob id>"`, `Content-Length`, `X-Repo-Commit`;
//!   - a Git LFS file: 302 to `/cdn/<sha256>` (an absolute URL, as the hub's CDN links
//!     are), with `X-Linked-Etag: "<sha256>"`, `X-Linked-Size`, `X-Repo-Commit`;
//!   - a renamed repository: 307 to the new name's URL, relative;
//!   - 404 with `X-Error-Code: EntryNotFound` (and `X-Repo-Commit`), `RevisionNotFound` or
//!     `RepoNotFound`.
//! - `GET /cdn/<sha256>`: the content, where faults can be injected: a truncated body, a
//!   status, a body that stops (the connection stays open, silent).
//!
//! Every connection is closed after one answer; every request is logged.

use std::collections::{BTreeMap, HashMap};
use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use sha2::Digest;

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

pub fn sha256(b: &[u8]) -> String {
    hex(&sha2::Sha256::digest(b))
}

pub fn git_blob_id(b: &[u8]) -> String {
    use sha1::Digest as _;
    let mut h = sha1::Sha1::new();
    h.update(format!("blob {}\0", b.len()).as_bytes());
    h.update(b);
    hex(&h.finalize())
}

/// What goes wrong when a file's content is fetched.
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    /// Announce the whole length, send this many bytes, close.
    Truncate(usize),
    /// Announce the whole length, send this many bytes, then nothing (the connection stays open).
    Stall(usize),
    /// Answer this status instead.
    Status(u16),
    /// Declare an ETag of other content in the metadata.
    WrongEtag,
}

#[derive(Debug, Clone)]
pub struct Repo {
    pub commit: String,
    pub files: BTreeMap<String, Vec<u8>>,
}

impl Repo {
    pub fn new(commit: &str) -> Repo {
        Repo { commit: commit.into(), files: BTreeMap::new() }
    }

    pub fn with(mut self, name: &str, bytes: Vec<u8>) -> Repo {
        self.files.insert(name.into(), bytes);
        self
    }
}

/// A request as the hub saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    pub method: String,
    pub path: String,
    pub headers: Vec<(String, String)>,
}

#[derive(Default)]
struct State {
    repos: HashMap<String, Repo>,
    renamed: HashMap<String, String>,
    /// file name → fault and how many more fetches it applies to.
    faults: HashMap<String, (Fault, usize)>,
    requests: Vec<Request>,
}

pub struct FakeHub {
    pub url: String,
    state: Arc<Mutex<State>>,
    stop: Arc<AtomicBool>,
}

/// Files stored with Git LFS on the hub (served through the CDN).
fn is_lfs(file: &str) -> bool {
    file.ends_with(".safetensors") || file.ends_with(".bin")
}

impl FakeHub {
    pub fn start() -> FakeHub {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let state = Arc::new(Mutex::new(State::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (s, st, u) = (state.clone(), stop.clone(), url.clone());
        std::thread::spawn(move || {
            for conn in listener.incoming() {
                if st.load(Ordering::SeqCst) {
                    break;
                }
                let Ok(conn) = conn else { continue };
                let (s, st, u) = (s.clone(), st.clone(), u.clone());
                std::thread::spawn(move || {
                    let _ = serve(conn, &s, &st, &u);
                });
            }
        });
        FakeHub { url, state, stop }
    }

    pub fn add_repo(&self, name: &str, repo: Repo) {
        self.state.lock().unwrap().repos.insert(name.into(), repo);
    }

    pub fn rename(&self, old: &str, new: &str) {
        self.state.lock().unwrap().renamed.insert(old.into(), new.into());
    }

    /// `fault` for the next `times` fetches of `file` (its metadata, for `WrongEtag`).
    pub fn fault(&self, file: &str, fault: Fault, times: usize) {
        self.state.lock().unwrap().faults.insert(file.into(), (fault, times));
    }

    pub fn requests(&self) -> Vec<Request> {
        self.state.lock().unwrap().requests.clone()
    }

    /// `METHOD path` of every request so far.
    pub fn log(&self) -> Vec<String> {
        self.requests().iter().map(|r| format!("{} {}", r.method, r.path)).collect()
    }
}

impl Drop for FakeHub {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        // Wake the accept loop.
        let _ = TcpStream::connect(self.url.trim_start_matches("http://"));
    }
}

fn take_fault(state: &Mutex<State>, file: &str, applies: impl Fn(&Fault) -> bool) -> Option<Fault> {
    let mut s = state.lock().unwrap();
    let (fault, left) = s.faults.get_mut(file)?;
    if *left == 0 || !applies(fault) {
        return None;
    }
    *left -= 1;
    Some(fault.clone())
}

fn respond(conn: &mut TcpStream, status: u16, headers: &[(&str, String)], body: &[u8]) -> std::io::Result<()> {
    let reason = match status {
        200 => "OK",
        302 => "Found",
        307 => "Temporary Redirect",
        404 => "Not Found",
        500 => "Internal Server Error",
        _ => "Other",
    };
    let mut head = format!("HTTP/1.1 {status} {reason}\r\nConnection: close\r\n");
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str("\r\n");
    conn.write_all(head.as_bytes())?;
    conn.write_all(body)?;
    conn.flush()
}

fn serve(mut conn: TcpStream, state: &Mutex<State>, stop: &AtomicBool, base: &str) -> std::io::Result<()> {
    conn.set_read_timeout(Some(Duration::from_secs(10)))?;
    let mut reader = BufReader::new(conn.try_clone()?);
    let mut line = String::new();
    reader.read_line(&mut line)?;
    let mut parts = line.split_whitespace();
    let (method, path) = (parts.next().unwrap_or("").to_string(), parts.next().unwrap_or("").to_string());
    let mut headers = Vec::new();
    loop {
        let mut h = String::new();
        if reader.read_line(&mut h)? == 0 || h.trim().is_empty() {
            break;
        }
        if let Some((k, v)) = h.split_once(':') {
            headers.push((k.trim().to_ascii_lowercase(), v.trim().to_string()));
        }
    }
    state.lock().unwrap().requests.push(Request { method: method.clone(), path: path.clone(), headers });
    let head = method == "HEAD";

    if let Some(sha) = path.strip_prefix("/cdn/") {
        let found = {
            let s = state.lock().unwrap();
            s.repos
                .values()
                .flat_map(|r| r.files.iter())
                .find(|(_, b)| sha256(b) == sha)
                .map(|(n, b)| (n.clone(), b.clone()))
        };
        let Some((name, body)) = found else { return respond(&mut conn, 404, &[], b"") };
        let len = ("Content-Length", body.len().to_string());
        return match take_fault(state, &name, |f| !matches!(f, Fault::WrongEtag)) {
            Some(Fault::Status(code)) => respond(&mut conn, code, &[("Content-Length", "0".into())], b""),
            Some(Fault::Truncate(n)) => respond(&mut conn, 200, &[len], &body[..n]),
            Some(Fault::Stall(n)) => {
                respond(&mut conn, 200, &[len], &body[..n])?;
                while !stop.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(50));
                }
                Ok(())
            }
            _ => respond(&mut conn, 200, &[len], if head { b"" } else { &body }),
        };
    }

    // /{org}/{name}/resolve/{revision}/{file}
    let segs: Vec<&str> = path.trim_start_matches('/').splitn(5, '/').collect();
    let [org, name, "resolve", revision, file] = segs.as_slice() else {
        return respond(&mut conn, 404, &[("Content-Length", "0".into())], b"");
    };
    let repo_name = format!("{org}/{name}");
    let error = |conn: &mut TcpStream, code: &str, commit: Option<&str>| {
        let mut h = vec![("X-Error-Code", code.to_string()), ("Content-Length", "0".into())];
        if let Some(c) = commit {
            h.push(("X-Repo-Commit", c.to_string()));
        }
        respond(conn, 404, &h, b"")
    };
    let (repo, renamed) = {
        let s = state.lock().unwrap();
        (s.repos.get(&repo_name).cloned(), s.renamed.get(&repo_name).cloned())
    };
    if let Some(new) = renamed {
        let to = format!("/{new}/resolve/{revision}/{file}");
        return respond(&mut conn, 307, &[("Location", to), ("Content-Length", "0".into())], b"");
    }
    let Some(repo) = repo else { return error(&mut conn, "RepoNotFound", None) };
    if *revision != "main" && *revision != repo.commit {
        return error(&mut conn, "RevisionNotFound", None);
    }
    let Some(body) = repo.files.get(*file) else { return error(&mut conn, "EntryNotFound", Some(&repo.commit)) };
    let wrong = take_fault(state, file, |f| matches!(f, Fault::WrongEtag)).is_some();
    let commit = ("X-Repo-Commit", repo.commit.clone());
    if is_lfs(file) {
        let sha = if wrong { sha256(b"other content") } else { sha256(body) };
        let headers = [
            ("Location", format!("{base}/cdn/{}", sha256(body))),
            ("X-Linked-Etag", format!("\"{sha}\"")),
            ("X-Linked-Size", body.len().to_string()),
            ("ETag", format!("\"{}\"", git_blob_id(b"version https://git-lfs.github.com/spec/v1\n"))),
            commit,
            ("Content-Length", "0".into()),
        ];
        return respond(&mut conn, 302, &headers, b"");
    }
    let etag = if wrong { git_blob_id(b"other content") } else { git_blob_id(body) };
    let headers = [("ETag", format!("\"{etag}\"")), commit, ("Content-Length", body.len().to_string())];
    respond(&mut conn, 200, &headers, if head { b"" } else { body })
}
