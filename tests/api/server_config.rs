//! `[server]` from the environment. Each test runs in a process of its own
//! ([`alone`]): it sets process environment variables, which no other test may read
//! meanwhile (nor a daemon that another test starts inherit).

use gaze::config::Config;

use crate::common::alone;

#[test]
fn a_token_from_the_environment_is_a_string_whatever_it_looks_like() {
    if !alone(module_path!(), "a_token_from_the_environment_is_a_string_whatever_it_looks_like") {
        return;
    }
    for token in ["1234567890", "0012345678", "1.500000000", "true-ish-token", "[not, toml]"] {
        std::env::set_var("GAZE_SERVER__TOKEN", token);
        let cfg = Config::load(None).unwrap_or_else(|e| panic!("{token}: {e}"));
        assert_eq!(cfg.server.token.as_deref(), Some(token));
    }
    std::env::set_var("GAZE_SERVER__TOKEN", "short");
    assert!(Config::load(None).unwrap_err().to_string().contains("at least 8"));
    std::env::remove_var("GAZE_SERVER__TOKEN");
    // The rest of [server] still comes from the environment as typed values.
    std::env::set_var("GAZE_SERVER__MAX_CONNECTIONS", "64");
    std::env::set_var("GAZE_SERVER__ALLOWED_ORIGINS", r#"["http://ha.local:8123"]"#);
    let cfg = Config::load(None).unwrap();
    assert_eq!(cfg.server.max_connections, 64);
    assert_eq!(cfg.server.allowed_origins, vec!["http://ha.local:8123".to_string()]);
    std::env::set_var("GAZE_SERVER__ALLOWED_ORIGINS", r#"["homeassistant.local"]"#);
    assert!(Config::load(None).unwrap_err().to_string().contains("allowed_origins"));
    std::env::remove_var("GAZE_SERVER__ALLOWED_ORIGINS");
    std::env::remove_var("GAZE_SERVER__MAX_CONNECTIONS");
    assert_eq!(Config::load(None).unwrap().server.token, None);
}

#[test]
fn a_token_file_and_the_config_variable() {
    if !alone(module_path!(), "a_token_file_and_the_config_variable") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // GAZE_CONFIG names the file (`--config`); it is not a setting.
    std::env::set_var("GAZE_CONFIG", "/nowhere/default.toml");
    // A Docker secret: the file's first line, without its newline.
    let secret = dir.path().join("gaze_token");
    std::fs::write(&secret, "a-secret-from-a-file\n").unwrap();
    std::env::set_var("GAZE_SERVER__TOKEN_FILE", &secret);
    let cfg = Config::load(None).unwrap();
    assert_eq!(cfg.server.token.as_deref(), Some("a-secret-from-a-file"));
    // GAZE_SERVER__TOKEN wins over the file.
    std::env::set_var("GAZE_SERVER__TOKEN", "the-direct-token");
    assert_eq!(Config::load(None).unwrap().server.token.as_deref(), Some("the-direct-token"));
    std::env::remove_var("GAZE_SERVER__TOKEN");
    std::fs::write(&secret, "\n").unwrap();
    let err = Config::load(None).unwrap_err().to_string();
    assert!(err.contains("GAZE_SERVER__TOKEN_FILE") && err.contains("empty"), "{err}");
    std::env::set_var("GAZE_SERVER__TOKEN_FILE", dir.path().join("missing"));
    let err = Config::load(None).unwrap_err().to_string();
    assert!(err.contains("GAZE_SERVER__TOKEN_FILE") && err.contains("cannot read"), "{err}");
    std::env::remove_var("GAZE_SERVER__TOKEN_FILE");
    std::env::remove_var("GAZE_CONFIG");
}

#[test]
fn a_token_a_header_cannot_carry_is_refused_at_start() {
    if !alone(module_path!(), "a_token_a_header_cannot_carry_is_refused_at_start") {
        return;
    }
    for (token, says) in [
        ("pässwort-geheim", "printable ASCII"),
        ("tokenwith\u{7f}del", "printable ASCII"),
        ("line\nbreak-token", "printable ASCII"),
        ("short", "at least 8"),
    ] {
        std::env::set_var("GAZE_SERVER__TOKEN", token);
        let err = Config::load(None).map(|_| ()).unwrap_err().to_string();
        std::env::remove_var("GAZE_SERVER__TOKEN");
        assert!(err.contains("server.token") && err.contains(says), "{token:?}: {err}");
    }
    // The server refuses them as well, for a configuration built in code (or a file: the
    // environment's values come trimmed, a file's spaces do not).
    for (token, says) in [
        ("pässwort-geheim", "printable ASCII"),
        (" leading-space-token", "space"),
        ("trailing-space-token ", "space"),
        ("short", "at least 8"),
    ] {
        let mut cfg = Config::default();
        cfg.server.token = Some(token.into());
        let err = gaze::api::checked_bind(&cfg.server).unwrap_err().to_string();
        assert!(err.contains("server.token") && err.contains(says), "{token:?}: {err}");
    }
    std::env::set_var("GAZE_SERVER__TOKEN", "inner spaces are fine");
    let ok = Config::load(None).map(|c| c.server.token);
    std::env::remove_var("GAZE_SERVER__TOKEN");
    assert_eq!(ok.unwrap().as_deref(), Some("inner spaces are fine"));
}

#[test]
fn public_reads_replaces_protect_reads() {
    if !alone(module_path!(), "public_reads_replaces_protect_reads") {
        return;
    }
    std::env::set_var("GAZE_SERVER__TOKEN", "a-long-enough-token");
    let cfg = Config::load(None).unwrap();
    assert!(cfg.server.reads_need_token(), "a token protects reads by default");
    assert!(cfg.server.warnings().is_empty(), "{:?}", cfg.server.warnings());
    // The old key still loads, but `false` no longer opens reads; it is warned about.
    std::env::set_var("GAZE_SERVER__PROTECT_READS", "false");
    let cfg = Config::load(None).unwrap();
    assert!(cfg.server.reads_need_token());
    assert!(cfg.server.warnings().iter().any(|w| w.contains("no longer opens")), "{:?}", cfg.server.warnings());
    std::env::remove_var("GAZE_SERVER__PROTECT_READS");
    // Only the explicit opt-out opens them, and beyond loopback it is warned about.
    std::env::set_var("GAZE_SERVER__PUBLIC_READS", "true");
    std::env::set_var("GAZE_SERVER__BIND", "0.0.0.0:8080");
    let cfg = Config::load(None).unwrap();
    assert!(!cfg.server.reads_need_token());
    assert!(cfg.server.warnings().iter().any(|w| w.contains("without the token")), "{:?}", cfg.server.warnings());
    std::env::remove_var("GAZE_SERVER__PUBLIC_READS");
    std::env::remove_var("GAZE_SERVER__BIND");
    std::env::remove_var("GAZE_SERVER__TOKEN");
    assert!(!Config::load(None).unwrap().server.reads_need_token(), "no token: nothing to need");
}

#[test]
fn the_per_address_share_defaults_to_an_eighth_and_the_body_deadline_is_checked() {
    if !alone(module_path!(), "the_per_address_share_defaults_to_an_eighth_and_the_body_deadline_is_checked") {
        return;
    }
    let cfg = Config::load(None).unwrap();
    assert_eq!(cfg.server.max_connections, 512);
    assert_eq!(cfg.server.per_client_connections(), 64);
    assert_eq!(cfg.server.body_read_timeout_s, 10.0);
    std::env::set_var("GAZE_SERVER__MAX_CONNECTIONS", "40");
    assert_eq!(Config::load(None).unwrap().server.per_client_connections(), 5);
    std::env::set_var("GAZE_SERVER__MAX_CONNECTIONS_PER_CLIENT", "30");
    let cfg = Config::load(None).unwrap();
    assert_eq!(cfg.server.per_client_connections(), 30);
    assert!(cfg.server.warnings().iter().any(|w| w.contains("two addresses")), "{:?}", cfg.server.warnings());
    std::env::remove_var("GAZE_SERVER__MAX_CONNECTIONS_PER_CLIENT");
    std::env::remove_var("GAZE_SERVER__MAX_CONNECTIONS");
    for bad in ["0", "-1", "100000"] {
        std::env::set_var("GAZE_SERVER__BODY_READ_TIMEOUT_S", bad);
        let err = Config::load(None).unwrap_err().to_string();
        assert!(err.contains("body_read_timeout_s"), "{bad}: {err}");
    }
    std::env::remove_var("GAZE_SERVER__BODY_READ_TIMEOUT_S");
}
