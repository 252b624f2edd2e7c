//! The `comix` command: parses arguments, sets up tracing once, and hands over to the library.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = comix_deploy::cli::Cli::parse();
    comix_deploy::init_tracing();
    match comix_deploy::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            let code = comix_deploy::exit_code(&err);
            eprintln!("error: {err:#}");
            ExitCode::from(code)
        }
    }
}
