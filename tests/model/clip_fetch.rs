//! `gaze clip fetch` and `scripts/fetch-clip.sh` against a local copy of the Hugging Face
//! hub's protocol (`clip_fetch/hub.rs`), serving the committed tiny CLIP fixture in both
//! layouts a hub repository can have: `model.safetensors`, or only `pytorch_model.bin`
//! (made from it by `scripts/make-clip-torch-fixture.py`). Both must end in the same
//! installed `model.safetensors`, which loads with `Clip::load` and embeds exactly as the
//! fixture does; every fault must leave nothing half-installed and say what happened.

#[path = "clip_fetch/hub.rs"]
mod hub;

use std::path::{Path, PathBuf};
use std::time::Duration;

use gaze::vlm::clip::fetch::{fetch, Expect, FetchError, FetchOptions, Manifest, MANIFEST, SHA256SUMS};
use gaze::vlm::clip::hub::{HubError, HubOptions};
use gaze::vlm::clip::{Clip, ClipOptions, Precision};
use hub::{FakeHub, Fault, Repo};

const REPO: &str = "gaze-tests/clip-tiny";
const COMMIT: &str = "0123456789abcdef0123456789abcdef01234567";

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/clip-tiny")
}

fn read(name: &str) -> Vec<u8> {
    std::fs::read(fixture().join(name)).unwrap()
}

/// openai/clip-vit-base-patch32's preprocessor_config.json as written before
/// transformers 4.27 (square sizes); CLIP's standard preprocessing, which the fixture
/// was made with.
const PREPROCESSOR: &str = r#"{"crop_size": 224, "do_center_crop": true, "do_normalize": true, "do_resize": true,
 "feature_extractor_type": "CLIPFeatureExtractor", "image_mean": [0.48145466, 0.4578275, 0.40821073],
 "image_std": [0.26862954, 0.26130258, 0.27577711], "resample": 3, "size": 224}"#;

/// The fixture in the layout of a repository with `model.safetensors`.
fn safetensors_repo() -> Repo {
    Repo::new(COMMIT)
        .with("config.json", read("config.json"))
        .with("model.safetensors", read("model.safetensors"))
        .with("preprocessor_config.json", PREPROCESSOR.as_bytes().to_vec())
}

/// The fixture in the layout of a repository with only `pytorch_model.bin`.
fn pytorch_repo() -> Repo {
    Repo::new(COMMIT).with("config.json", read("config.json")).with("pytorch_model.bin", read("pytorch_model.bin"))
}

struct Setup {
    hub: FakeHub,
    tmp: tempfile::TempDir,
}

impl Setup {
    fn new(repo: Repo) -> Setup {
        let hub = FakeHub::start();
        hub.add_repo(REPO, repo);
        Setup { hub, tmp: tempfile::tempdir().unwrap() }
    }

    fn dest(&self) -> PathBuf {
        self.tmp.path().join("models").join("clip-tiny")
    }

    fn options(&self) -> FetchOptions {
        FetchOptions {
            hub: HubOptions {
                endpoint: self.hub.url.clone(),
                idle_timeout: Duration::from_secs(10),
                retries: 0,
                retry_delay: Duration::ZERO,
            },
            expect: Expect::AsConfigured,
            ..FetchOptions::new(REPO, &self.dest())
        }
    }

    fn fetch(&self, opts: &FetchOptions) -> Result<gaze::vlm::clip::fetch::FetchReport, FetchError> {
        fetch(opts, &|m| eprintln!("fetch: {m}"))
    }

    /// What is in the destination's parent: nothing but the destination, if that.
    fn beside_dest(&self) -> Vec<String> {
        let parent = self.dest().parent().unwrap().to_path_buf();
        let mut v: Vec<String> = std::fs::read_dir(parent)
            .map(|d| d.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect())
            .unwrap_or_default();
        v.sort();
        v
    }

    /// Asserts that a failed fetch installed nothing and left nothing behind.
    fn assert_nothing_installed(&self) {
        assert!(!self.dest().exists(), "a failed fetch created {}", self.dest().display());
        assert!(self.beside_dest().is_empty(), "a failed fetch left {:?}", self.beside_dest());
    }
}

fn f32_options() -> ClipOptions {
    ClipOptions { precision: Precision::F32, ..Default::default() }
}

/// Asserts that the model in `dir` embeds images and texts exactly as the fixture does.
fn assert_embeds_as_the_fixture(dir: &Path) {
    let want = Clip::load_with(&fixture(), f32_options()).unwrap();
    let got = Clip::load_with(dir, f32_options()).unwrap();
    let images: Vec<image::RgbImage> = ["synthetic_320x240.png", "coffee_160x107.png"]
        .iter()
        .map(|f| image::open(fixture().join(f)).unwrap().to_rgb8())
        .collect();
    let images: Vec<&image::RgbImage> = images.iter().collect();
    let texts = ["find the mug", "Point the camera at my hands!", ""];
    assert_eq!(got.encode_images(&images).unwrap(), want.encode_images(&images).unwrap());
    assert_eq!(got.encode_texts(&texts).unwrap(), want.encode_texts(&texts).unwrap());
}

fn manifest(dir: &Path) -> Manifest {
    serde_json::from_str(&std::fs::read_to_string(dir.join(MANIFEST)).unwrap()).unwrap()
}

#[test]
fn a_repository_with_model_safetensors_installs_it_as_it_is() {
    let s = Setup::new(safetensors_repo());
    let r = s.fetch(&s.options()).unwrap();
    let dest = s.dest();
    assert!(!r.already_installed);
    assert_eq!(std::fs::read(dest.join("model.safetensors")).unwrap(), read("model.safetensors"));
    assert_eq!(std::fs::read(dest.join("config.json")).unwrap(), read("config.json"));
    assert_eq!(std::fs::read_to_string(dest.join("preprocessor_config.json")).unwrap(), PREPROCESSOR);
    assert!(!dest.join("tokenizer.json").exists(), "the hub has no tokenizer.json, yet one was installed");
    assert_embeds_as_the_fixture(&dest);

    let m = manifest(&dest);
    assert_eq!((m.repo.as_str(), m.revision.as_str(), m.commit.as_deref()), (REPO, "main", Some(COMMIT)));
    assert_eq!(m.weights_from, "model.safetensors");
    assert!(m.files.values().all(|f| f.etag_checked), "{m:?}");
    let sums = std::fs::read_to_string(dest.join(SHA256SUMS)).unwrap();
    assert!(sums.contains(&format!("{}  model.safetensors", hub::sha256(&read("model.safetensors")))), "{sums}");
    assert_eq!(s.beside_dest(), ["clip-tiny"]);

    // The revision is resolved once, from config.json; every later file is asked for at
    // that commit, so that a branch moving meanwhile cannot mix two commits. The CDN gets
    // no Authorization (none is sent at all).
    let log = s.hub.log();
    assert_eq!(log[0], format!("HEAD /{REPO}/resolve/main/config.json"), "{log:#?}");
    assert!(log.contains(&format!("HEAD /{REPO}/resolve/{COMMIT}/model.safetensors")), "{log:#?}");
    assert!(
        !log.iter().any(|l| l.contains("pytorch_model.bin")),
        "fell back although model.safetensors is there: {log:#?}"
    );
    assert!(s.hub.requests().iter().all(|r| r.headers.iter().all(|(k, _)| k != "authorization")));
    // HEADs ask for the file's own size, not a compressed one.
    assert!(s
        .hub
        .requests()
        .iter()
        .filter(|r| r.method == "HEAD")
        .all(|r| r.headers.contains(&("accept-encoding".into(), "identity".into()))));
}

#[test]
fn a_repository_with_only_pytorch_model_bin_is_converted_to_the_same_safetensors() {
    let s = Setup::new(pytorch_repo());
    s.fetch(&s.options()).unwrap();
    let dest = s.dest();
    // Byte for byte the fixture's model.safetensors, which python's safetensors wrote.
    let installed = std::fs::read(dest.join("model.safetensors")).unwrap();
    assert_eq!(hub::sha256(&installed), hub::sha256(&read("model.safetensors")));
    assert!(!dest.join("pytorch_model.bin").exists(), "the PyTorch checkpoint was installed too");
    assert_embeds_as_the_fixture(&dest);

    let m = manifest(&dest);
    assert_eq!(m.weights_from, "pytorch_model.bin");
    assert_eq!(m.files["pytorch_model.bin"].sha256, hub::sha256(&read("pytorch_model.bin")));
    assert_eq!(m.installed["model.safetensors"], hub::sha256(&installed));

    let log = s.hub.log();
    let missing = log.iter().position(|l| l == &format!("HEAD /{REPO}/resolve/{COMMIT}/model.safetensors"));
    let fallback = log.iter().position(|l| l == &format!("HEAD /{REPO}/resolve/{COMMIT}/pytorch_model.bin"));
    assert!(missing.is_some() && fallback > missing, "no fallback after the 404: {log:#?}");
}

#[test]
fn a_truncated_download_installs_nothing_and_says_so() {
    let s = Setup::new(safetensors_repo());
    let half = read("model.safetensors").len() / 2;
    s.hub.fault("model.safetensors", Fault::Truncate(half), usize::MAX);
    let e = s.fetch(&FetchOptions { hub: HubOptions { retries: 1, ..s.options().hub }, ..s.options() }).unwrap_err();
    let msg = e.to_string();
    eprintln!("{msg}");
    assert!(
        matches!(&e, FetchError::Hub(HubError::Download { source, .. }) if matches!(**source, HubError::Truncated { .. })),
        "{e:?}"
    );
    assert!(msg.contains("model.safetensors") && msg.contains(&format!("after {half} of")), "{msg}");
    s.assert_nothing_installed();
    // Tried twice (retries: 1).
    assert_eq!(s.hub.log().iter().filter(|l| l.starts_with("GET /cdn/")).count(), 2);

    // A truncation that a second try gets past installs the whole file.
    s.hub.fault("model.safetensors", Fault::Truncate(half), 1);
    s.fetch(&FetchOptions { hub: HubOptions { retries: 1, ..s.options().hub }, ..s.options() }).unwrap();
    assert_eq!(std::fs::read(s.dest().join("model.safetensors")).unwrap(), read("model.safetensors"));
}

#[test]
fn a_wrong_etag_is_rejected() {
    for file in ["model.safetensors", "config.json"] {
        let s = Setup::new(safetensors_repo());
        s.hub.fault(file, Fault::WrongEtag, usize::MAX);
        let e = s.fetch(&s.options()).unwrap_err();
        let msg = e.to_string();
        eprintln!("{msg}");
        assert!(matches!(&e, FetchError::Hub(HubError::WrongEtag { file: f, .. }) if f == file), "{e:?}");
        let kind = if file == "config.json" { "Git blob id" } else { "sha256" };
        assert!(msg.contains(file) && msg.contains(kind) && msg.contains("does not match its ETag"), "{msg}");
        s.assert_nothing_installed();
    }
}

#[test]
fn a_500_midway_leaves_the_earlier_install_as_it_was() {
    let s = Setup::new(pytorch_repo());
    s.fetch(&s.options()).unwrap();
    let before = std::fs::read(s.dest().join("model.safetensors")).unwrap();
    let manifest_before = std::fs::read(s.dest().join(MANIFEST)).unwrap();

    // config.json comes through, then the weights answer 500.
    s.hub.fault("pytorch_model.bin", Fault::Status(500), usize::MAX);
    let e = s.fetch(&FetchOptions { force: true, ..s.options() }).unwrap_err();
    let msg = e.to_string();
    eprintln!("{msg}");
    assert!(msg.contains("HTTP 500") && msg.contains("pytorch_model.bin"), "{msg}");
    assert!(s.hub.log().iter().filter(|l| l.contains("config.json")).count() >= 2, "config.json was not fetched again");
    assert_eq!(std::fs::read(s.dest().join("model.safetensors")).unwrap(), before);
    assert_eq!(std::fs::read(s.dest().join(MANIFEST)).unwrap(), manifest_before);
    assert_eq!(s.beside_dest(), ["clip-tiny"], "the failed fetch left its staging folder");
    assert_embeds_as_the_fixture(&s.dest());
}

#[test]
fn a_server_that_stops_answering_is_given_up_on() {
    // Mid-download: the body stops after 1000 bytes, the connection stays open.
    let s = Setup::new(safetensors_repo());
    s.hub.fault("model.safetensors", Fault::Stall(1000), usize::MAX);
    let opts =
        FetchOptions { hub: HubOptions { idle_timeout: Duration::from_secs(1), ..s.options().hub }, ..s.options() };
    let e = s.fetch(&opts).unwrap_err();
    let msg = e.to_string();
    eprintln!("{msg}");
    assert!(
        matches!(&e, FetchError::Hub(HubError::Download { source, .. }) if matches!(**source, HubError::Stalled { got: 1000, .. })),
        "{e:?}"
    );
    assert!(msg.contains("model.safetensors") && msg.contains("stopped answering"), "{msg}");
    s.assert_nothing_installed();

    // Before any answer: a server that accepts the connection and says nothing.
    let silent = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", silent.local_addr().unwrap());
    let opts = FetchOptions { hub: HubOptions { endpoint: url.clone(), ..opts.hub }, ..opts };
    let e = s.fetch(&opts).unwrap_err();
    let msg = e.to_string();
    eprintln!("{msg}");
    assert!(
        msg.contains(&format!("{url}/{REPO}/resolve/main/config.json")) && msg.contains("stopped answering"),
        "{msg}"
    );
    s.assert_nothing_installed();
}

#[test]
fn tensors_that_do_not_fit_are_refused_naming_the_file() {
    // config.json says ViT-B/32; the weights are the tiny model's.
    let vit = std::fs::read(fixture().join("vit-b32-config.json")).unwrap();
    for (repo, file) in [(safetensors_repo(), "model.safetensors"), (pytorch_repo(), "pytorch_model.bin")] {
        let s = Setup::new(repo.with("config.json", vit.clone()));
        let e = s.fetch(&s.options()).unwrap_err();
        let msg = e.to_string();
        eprintln!("{msg}");
        assert!(matches!(&e, FetchError::WrongTensors { file: f, .. } if f == file), "{e:?}");
        assert!(
            msg.contains(&format!("{REPO}/resolve/{COMMIT}/{file}"))
                && msg.contains("token_embedding.weight` has shape [49408, 12], expected [49408, 512]")
                && msg.contains("more problem(s)"),
            "{msg}"
        );
        s.assert_nothing_installed();
    }

    // Fetching as ViT-B/32 (what scripts/fetch-clip.sh does for openai/clip-vit-base-patch32):
    // the tiny config.json itself is refused, by name and field.
    let s = Setup::new(safetensors_repo());
    let e = s.fetch(&FetchOptions { expect: Expect::VitB32, ..s.options() }).unwrap_err();
    let msg = e.to_string();
    eprintln!("{msg}");
    assert!(matches!(e, FetchError::NotVitB32 { .. }), "{msg}");
    assert!(msg.contains("config.json") && msg.contains("vision_config.hidden_size 16, not 768"), "{msg}");
    s.assert_nothing_installed();
}

#[test]
fn missing_files_revisions_and_repositories_are_named() {
    let s = Setup::new(Repo::new(COMMIT).with("config.json", read("config.json")));
    let e = s.fetch(&s.options()).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, FetchError::NoWeights { .. }), "{msg}");
    assert!(
        msg.contains("resolve/") && msg.contains("model.safetensors") && msg.contains("pytorch_model.bin"),
        "{msg}"
    );
    s.assert_nothing_installed();

    let s = Setup::new(safetensors_repo());
    let e = s.fetch(&FetchOptions { revision: Some("v9".into()), ..s.options() }).unwrap_err();
    assert!(matches!(e, FetchError::Hub(HubError::RevisionNotFound { .. })), "{e}");
    assert!(e.to_string().contains("no revision `v9`"), "{e}");
    let e = s.fetch(&FetchOptions { repo: "gaze-tests/nothing".into(), ..s.options() }).unwrap_err();
    assert!(matches!(e, FetchError::Hub(HubError::RepoNotFound { .. })), "{e}");
    assert!(e.to_string().contains("gaze-tests/nothing"), "{e}");
    s.assert_nothing_installed();
}

#[test]
fn a_renamed_repository_is_followed() {
    let s = Setup::new(safetensors_repo());
    s.hub.rename("gaze-tests/old-name", REPO);
    s.fetch(&FetchOptions { repo: "gaze-tests/old-name".into(), ..s.options() }).unwrap();
    assert_eq!(std::fs::read(s.dest().join("model.safetensors")).unwrap(), read("model.safetensors"));
}

#[test]
fn an_intact_install_is_not_fetched_again_unless_forced() {
    let s = Setup::new(safetensors_repo());
    s.fetch(&s.options()).unwrap();
    let n = s.hub.log().len();
    let r = s.fetch(&s.options()).unwrap();
    assert!(r.already_installed);
    assert_eq!(s.hub.log().len(), n, "an intact install was fetched again");
    // A damaged one is.
    let st = s.dest().join("model.safetensors");
    let mut bytes = std::fs::read(&st).unwrap();
    *bytes.last_mut().unwrap() ^= 1;
    std::fs::write(&st, bytes).unwrap();
    let r = s.fetch(&s.options()).unwrap();
    assert!(!r.already_installed);
    assert_eq!(std::fs::read(&st).unwrap(), read("model.safetensors"));
}

#[test]
fn a_lock_pins_the_commit_and_the_hashes() {
    let s = Setup::new(safetensors_repo());
    let lock = s.tmp.path().join("clip.lock.json");
    let r = s.fetch(&FetchOptions { lock: Some(lock.clone()), ..s.options() }).unwrap();
    assert_eq!(r.lock_written.as_deref(), Some(lock.as_path()));
    let pinned: Manifest = serde_json::from_str(&std::fs::read_to_string(&lock).unwrap()).unwrap();
    assert_eq!(pinned.commit.as_deref(), Some(COMMIT));

    // With the lock, the pinned commit is asked for from the first request on.
    let n = s.hub.log().len();
    s.fetch(&FetchOptions { lock: Some(lock.clone()), force: true, ..s.options() }).unwrap();
    assert_eq!(s.hub.log()[n], format!("HEAD /{REPO}/resolve/{COMMIT}/config.json"));

    // Content that differs from the pins (a tampered mirror) is not installed.
    let mut other = read("model.safetensors");
    let at = other.len() - 1;
    other[at] ^= 1;
    s.hub.add_repo(REPO, safetensors_repo().with("model.safetensors", other));
    let before = std::fs::read(s.dest().join("model.safetensors")).unwrap();
    let e = s.fetch(&FetchOptions { lock: Some(lock.clone()), force: true, ..s.options() }).unwrap_err();
    let msg = e.to_string();
    eprintln!("{msg}");
    assert!(matches!(e, FetchError::Lock { .. }) && msg.contains("model.safetensors has sha256"), "{msg}");
    assert_eq!(std::fs::read(s.dest().join("model.safetensors")).unwrap(), before);

    // Another revision than the pinned one is refused, not silently overridden.
    let e = s.fetch(&FetchOptions { lock: Some(lock), revision: Some("main".into()), ..s.options() }).unwrap_err();
    assert!(e.to_string().contains("pins commit"), "{e}");
}

/// Runs `scripts/fetch-clip.sh` with the built `gaze` against the local hub.
fn script(hub: &FakeHub, tmp: &Path, repo: Option<&str>) -> std::process::Output {
    let mut cmd = std::process::Command::new("bash");
    cmd.arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/fetch-clip.sh"))
        .env("GAZE_BIN", env!("CARGO_BIN_EXE_gaze"))
        .env("GAZE_CLIP_ENDPOINT", &hub.url)
        .env("GAZE_MODELS_DIR", tmp.join("models"))
        .env("GAZE_CLIP_LOCK", tmp.join("lock.json"))
        .env_remove("GAZE_CLIP_REVISION")
        .env_remove("GAZE_CLIP_REPO")
        .env_remove("GAZE_CONFIG");
    if let Some(r) = repo {
        cmd.env("GAZE_CLIP_REPO", r);
    }
    cmd.output().unwrap()
}

#[test]
fn the_script_fetches_through_the_endpoint_it_is_given() {
    let s = Setup::new(pytorch_repo());
    // The tiny model served as openai/clip-vit-base-patch32: refused as not ViT-B/32.
    s.hub.add_repo("openai/clip-vit-base-patch32", pytorch_repo());
    let out = script(&s.hub, s.tmp.path(), None);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stderr}");
    assert!(!out.status.success());
    assert!(
        stderr.contains("openai/clip-vit-base-patch32/resolve/main/config.json") && stderr.contains("ViT-B/32"),
        "{stderr}"
    );
    assert!(stderr.contains("nothing was installed"), "{stderr}");
    assert!(!s.tmp.path().join("models/clip-vit-base-patch32").exists());
    assert!(!s.tmp.path().join("lock.json").exists());

    let out = script(&s.hub, s.tmp.path(), Some(REPO));
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stderr}");
    assert!(out.status.success(), "{stderr}");
    let dest = s.tmp.path().join("models/clip-tiny");
    assert_eq!(
        hub::sha256(&std::fs::read(dest.join("model.safetensors")).unwrap()),
        hub::sha256(&read("model.safetensors"))
    );
    assert!(stdout.contains(&hub::sha256(&read("model.safetensors"))), "{stdout}");
    assert!(
        stderr.contains("converted from pytorch_model.bin") || stderr.contains("converting pytorch_model.bin"),
        "{stderr}"
    );
    assert!(s.tmp.path().join("lock.json").is_file(), "the first fetch wrote no lock file");
}

mod doctor {
    use super::*;
    use gaze::cli::doctor::{run, Check};
    use gaze::config::{Config, VlmKind};

    fn find(checks: &[Check], what: &str) -> Check {
        checks.iter().find(|c| c.what == what).cloned().unwrap_or_else(|| panic!("no {what} check in {checks:?}"))
    }

    fn config(dir: &Path, kind: VlmKind, models: &Path) -> Config {
        let mut cfg = Config::default();
        cfg.vlm.kind = kind;
        cfg.vlm.clip_dir = dir.to_path_buf();
        cfg.model.dir = models.to_path_buf();
        cfg
    }

    #[test]
    fn doctor_reports_presence_hashes_and_loading() {
        let s = Setup::new(pytorch_repo());
        let models = s.tmp.path().join("spnpb");
        // None there: fine for the oracle, a failure for CLIP.
        let w = find(&run(&config(&s.dest(), VlmKind::Oracle, &models)), "CLIP weights");
        assert!(w.ok && !w.warn && w.detail.contains("none in") && w.detail.contains("fetch-clip.sh"), "{w:?}");
        let w = find(&run(&config(&s.dest(), VlmKind::Clip, &models)), "CLIP weights");
        assert!(!w.ok && w.detail.contains("GAZE_CLIP_ENDPOINT"), "{w:?}");

        s.fetch(&s.options()).unwrap();
        let sha = hub::sha256(&read("model.safetensors"));
        let checks = run(&config(&s.dest(), VlmKind::Clip, &models));
        let w = find(&checks, "CLIP weights");
        assert!(w.ok, "{w:?}");
        assert!(w.detail.contains(&format!("model.safetensors sha256 {sha}")), "{w:?}");
        assert!(w.detail.contains(COMMIT) && w.detail.contains("converted from pytorch_model.bin"), "{w:?}");
        let v = find(&checks, "vision-language model");
        assert!(v.ok && v.detail.contains("CLIP loads") && v.detail.contains("10-d"), "{v:?}");
        let w = find(&run(&config(&s.dest(), VlmKind::Oracle, &models)), "CLIP weights");
        assert!(w.ok && !w.warn && w.detail.contains("they load"), "{w:?}");

        // Damaged since the install: the hash says so, and the load fails.
        let st = s.dest().join("model.safetensors");
        let bytes = std::fs::read(&st).unwrap();
        std::fs::write(&st, &bytes[..bytes.len() - 100]).unwrap();
        let checks = run(&config(&s.dest(), VlmKind::Clip, &models));
        let w = find(&checks, "CLIP weights");
        assert!(!w.ok && w.detail.contains("model.safetensors differ") && w.detail.contains("--force"), "{w:?}");
        assert!(!find(&checks, "vision-language model").ok);
        let w = find(&run(&config(&s.dest(), VlmKind::Oracle, &models)), "CLIP weights");
        assert!(w.ok && w.warn, "with the oracle, damaged weights are a warning: {w:?}");
    }
}
