//! `gaze train` end to end on a small store: checkpoint written, loadable, PB per trial.

use gaze::cli::train::{train_cli, TrainArgs};
use gaze::spnpb::synthetic::SyntheticWorld;
use gaze::spnpb::Spnpb;
use gaze::store::Store;

fn args(data: &std::path::Path, out: &std::path::Path) -> TrainArgs {
    TrainArgs {
        data: data.to_path_buf(),
        out: out.to_path_buf(),
        trials: vec![],
        config: None,
        variant: None,
        loss: None,
        beta: None,
        epochs: Some(3),
        seed: None,
        threads: 1,
        quiet: true,
    }
}

#[test]
fn train_cli_writes_a_loadable_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::create(dir.path().join("data"), 8).unwrap();
    store.import(&SyntheticWorld::new(8).dataset(&[("E0-B0", -1.0), ("E1-B0", 0.0), ("E2-B1", 1.0)], 60, 1)).unwrap();
    drop(store);
    let out = dir.path().join("models/basic.safetensors");
    train_cli(args(&dir.path().join("data"), &out)).unwrap();
    let m = Spnpb::load(&out).unwrap();
    assert_eq!(m.pb_table().names, ["E0-B0", "E1-B0", "E2-B1"]);
    assert_eq!(m.net_config().variant(), "PB+ST");
    assert_eq!(m.train_config().loss, gaze::spnpb::StochasticLoss::Faithful, "the default loss");

    // The paper's loss by name, kept in the checkpoint.
    let mut a = args(&dir.path().join("data"), &dir.path().join("paper.safetensors"));
    a.loss = Some("nll".into());
    train_cli(a).unwrap();
    let m = Spnpb::load(dir.path().join("paper.safetensors")).unwrap();
    assert_eq!(m.train_config().loss, gaze::spnpb::StochasticLoss::Nll);
    let mut a = args(&dir.path().join("data"), &dir.path().join("beta.safetensors"));
    (a.loss, a.beta) = (Some("beta-nll".into()), Some(0.7));
    train_cli(a).unwrap();
    let m = Spnpb::load(dir.path().join("beta.safetensors")).unwrap();
    assert_eq!((m.train_config().loss, m.train_config().beta), (gaze::spnpb::StochasticLoss::BetaNll, 0.7));

    let mut a = args(&dir.path().join("data"), &dir.path().join("st.safetensors"));
    a.variant = Some("st".into());
    a.trials = vec!["E0-B0".into(), "E2-B1".into()];
    train_cli(a).unwrap();
    let m = Spnpb::load(dir.path().join("st.safetensors")).unwrap();
    assert_eq!((m.n_p(), m.pb_table().names.len()), (0, 2));

    // The dataset file `gaze eval` writes trains too, with --trials picking from it.
    let file = dir.path().join("dataset.safetensors");
    SyntheticWorld::new(8).dataset(&[("E0-B0", -1.0), ("E1-B1", 1.0)], 60, 1).write_safetensors(&file).unwrap();
    let mut a = args(&file, &dir.path().join("from-file.safetensors"));
    a.trials = vec!["E1-B1".into()];
    train_cli(a).unwrap();
    assert_eq!(Spnpb::load(dir.path().join("from-file.safetensors")).unwrap().pb_table().names, ["E1-B1"]);
    let mut a = args(&file, &dir.path().join("x.safetensors"));
    a.trials = vec!["E9-B9".into()];
    let err = format!("{:#}", train_cli(a).unwrap_err());
    assert!(err.contains("has no trial \"E9-B9\"") && err.contains("E0-B0, E1-B1"), "{err}");
}

#[test]
fn train_cli_user_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.safetensors");
    let err = format!("{:#}", train_cli(args(&dir.path().join("missing"), &out)).unwrap_err());
    assert!(err.contains("not a gaze dataset store"), "{err}");

    Store::create(dir.path().join("empty"), 8).unwrap();
    let err = format!("{:#}", train_cli(args(&dir.path().join("empty"), &out)).unwrap_err());
    assert!(err.contains("no trials"), "{err}");

    let mut a = args(&dir.path().join("empty"), &out);
    a.variant = Some("bogus".into());
    assert!(format!("{:#}", train_cli(a).unwrap_err()).contains("unknown variant"));
    let mut a = args(&dir.path().join("empty"), &out);
    a.loss = Some("huber".into());
    let err = format!("{:#}", train_cli(a).unwrap_err());
    assert!(err.contains("unknown loss \"huber\"") && err.contains("faithful, beta-nll or nll"), "{err}");
    let mut a = args(&dir.path().join("empty"), &out);
    a.beta = Some(0.5);
    assert!(format!("{:#}", train_cli(a).unwrap_err()).contains("add --loss beta-nll"));
    let mut a = args(&dir.path().join("empty"), &out);
    (a.loss, a.beta) = (Some("beta-nll".into()), Some(1.5));
    assert!(format!("{:#}", train_cli(a).unwrap_err()).contains("beta must be in [0, 1]"));

    let cfg = dir.path().join("train.toml");
    std::fs::write(&cfg, "max_epochs = 5\nlearning_rat = 0.1\n").unwrap();
    let mut a = args(&dir.path().join("empty"), &out);
    a.config = Some(cfg);
    let err = format!("{:#}", train_cli(a).unwrap_err());
    assert!(err.contains("learning_rat"), "{err}");
}
