//! # comix-deploy — the `comix` command
//!
//! The launcher and user-facing tools: environment rollouts and traces, config inspection,
//! training (one process or the local cluster), evaluation, plots, seed tables, benchmarks and
//! the health probe.
//! It only parses arguments, loads configs and moves data between files, the terminal and the
//! library crates; the algorithm lives in `comix`. Start at [`cli::Cli`] for the command tree and
//! [`run`] for the dispatch.

#![warn(missing_docs)]
// The doc comments of `cli` are clap's `--help` text, where `<runs>/<name>` means a path to fill
// in, not an HTML tag.
#![allow(rustdoc::invalid_html_tags)]

pub mod cli;
mod cmd;

use std::path::Path;

use anyhow::Context;
use comix::config::Config;

/// Exit code for a bad configuration or bad arguments (as documented in the README).
pub const EXIT_CONFIG: u8 = 2;
/// Exit code of a run stopped by Ctrl-C (SIGINT) after its clean stop (checkpoint written), as
/// shells report a process ended by SIGINT.
pub const EXIT_INTERRUPTED: u8 = 130;

/// A command that was stopped by Ctrl-C and stopped cleanly: exits [`EXIT_INTERRUPTED`].
#[derive(Debug)]
pub(crate) struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("interrupted")
    }
}

impl std::error::Error for Interrupted {}

/// Set up structured logging once, from `RUST_LOG` (default: `info` for our crates, `warn` else).
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new(
            "warn,comix=info,comix_deploy=info,actor=info,learner=info,zenoh=warn",
        )
    });
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal() && !no_color())
        // Log lines print with the progress bar suspended, so they never tear it.
        .with_writer(learner::progress::LogWriter::default)
        .init();
}

/// Whether `NO_COLOR` asks for no colours (set and not empty, <https://no-color.org>).
pub fn no_color() -> bool {
    std::env::var_os("NO_COLOR").is_some_and(|v| !v.is_empty())
}

/// Map an error to the process exit code: 2 for configuration problems, 130 for a clean stop
/// after Ctrl-C, 1 otherwise.
pub fn exit_code(err: &anyhow::Error) -> u8 {
    if err.downcast_ref::<Interrupted>().is_some() {
        return EXIT_INTERRUPTED;
    }
    if err.chain().any(|e| {
        e.downcast_ref::<comix::Error>()
            .is_some_and(comix::Error::is_config)
    }) {
        EXIT_CONFIG
    } else {
        1
    }
}

/// The whole program: parse arguments, set up tracing once, run, map the error to an exit code.
pub fn main() -> std::process::ExitCode {
    use clap::Parser;
    let cli = cli::Cli::parse();
    init_tracing();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            if err.downcast_ref::<Interrupted>().is_none() {
                eprintln!("error: {err:#}");
            }
            std::process::ExitCode::from(exit_code(&err))
        }
    }
}

/// Run one parsed command line.
pub fn run(cli: cli::Cli) -> anyhow::Result<()> {
    cmd::dispatch(cli)
}

/// The thesis Switch preset, compiled in so that `comix train` works with no file at hand.
pub const EMBEDDED_CONFIG: &str = include_str!("../../configs/switch.toml");

/// Load and validate a config file (or the embedded default) with `--set` overrides.
pub(crate) fn load_config(path: Option<&Path>, overrides: &[String]) -> anyhow::Result<Config> {
    let (cfg, notes) = match path {
        Some(path) => Config::load_noting(path, overrides)
            .with_context(|| format!("loading {}", path.display()))?,
        None => Config::from_toml_str_noting(
            EMBEDDED_CONFIG,
            Path::new("<embedded configs/switch.toml>"),
            overrides,
        )
        .context("loading the embedded default config")?,
    };
    let origin = path.map_or("<embedded configs/switch.toml>".into(), |p| {
        p.display().to_string()
    });
    for note in notes {
        // Printed directly: the log subscriber may not be up yet, and the user must see it.
        eprintln!("warning: {origin}: {note}");
    }
    Ok(cfg)
}
