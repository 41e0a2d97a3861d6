use clap::Parser;

fn main() -> anyhow::Result<()> {
    // libgomp's default busy-waiting makes torch's threads fight other processes for a
    // small machine's cores (measured: 20× slower on a shared 2-core machine); it must be
    // set before libtorch starts its thread pool.
    if std::env::var_os("OMP_WAIT_POLICY").is_none() {
        std::env::set_var("OMP_WAIT_POLICY", "PASSIVE");
    }
    // RUST_BACKTRACE=1 is for panics: a user's error (a missing file, a bad flag) is a
    // message, not a 20-frame backtrace. RUST_LIB_BACKTRACE=1 still gets them.
    if std::env::var_os("RUST_LIB_BACKTRACE").is_none() {
        std::env::set_var("RUST_LIB_BACKTRACE", "0");
    }
    // The HTTP and MQTT clients log URLs (a Home Assistant webhook's path is its secret,
    // a camera URL may carry a password) and raw bytes at debug and trace: they stay at
    // info whatever RUST_LOG says.
    let filter = ["ureq=info", "ureq_proto=info", "rumqttc=info"]
        .iter()
        .fold(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()), |f, d| {
            f.add_directive(d.parse().expect("a valid directive"))
        });
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    let cli = gaze::cli::Cli::parse();
    if cli.command.is_one_shot() {
        gaze::cli::quit_quietly_on_closed_stdout();
    }
    gaze::cli::run(cli)
}
