//! The `sqdm` command line (see `sqdm_host::cli`).

fn main() -> std::process::ExitCode {
    sqdm_host::cli::main()
}
