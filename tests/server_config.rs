//! `[server]` from the environment, in a binary of its own: it sets process environment
//! variables, which no other test may read meanwhile.

use gaze::config::Config;

#[test]
fn a_token_from_the_environment_is_a_string_whatever_it_looks_like() {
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
