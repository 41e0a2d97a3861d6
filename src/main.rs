use clap::Parser;

fn main() -> anyhow::Result<()> {
    // libgomp's default busy-waiting makes torch's threads fight other processes for a
    // small machine's cores (measured: 20× slower on a shared 2-core machine); it must be
    // set before libtorch starts its thread pool.
    if std::env::var_os("OMP_WAIT_POLICY").is_none() {
        std::env::set_var("OMP_WAIT_POLICY", "PASSIVE");
    }
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    gaze::cli::run(gaze::cli::Cli::parse())
}
