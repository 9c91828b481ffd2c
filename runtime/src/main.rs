//! The `reverie` command line.

fn main() -> std::process::ExitCode {
    reverie::cli::main()
}
