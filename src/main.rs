//! The `gaze` binary: everything it does is the library's `cli` module.

fn main() -> std::process::ExitCode {
    gaze::cli::main()
}
