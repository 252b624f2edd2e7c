//! The one error enum of the `comix` crate.

use std::path::PathBuf;

/// Everything that can go wrong inside `comix` (configs, checkpoints, weights, replay input).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    // Config files (load, parse, validate).
    #[error("cannot read config {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config {path} is invalid:\n  - {}", problems.join("\n  - "))]
    Invalid {
        path: PathBuf,
        problems: Vec<String>,
    },

    // Networks, learner state and replay input (model/, learn/).
    /// Weight bytes that cannot be decoded or do not fit the network (wrong sizes, corrupt).
    #[error("weights: {message}")]
    Weights { message: String },
    /// Learner state bytes (checkpoint) that cannot be decoded or do not fit this learner.
    #[error("learner state: {message}")]
    Checkpoint { message: String },
    /// An input array whose length does not match the shapes it claims (e.g. a replay batch).
    #[error("shape of {what}: {message}")]
    Shape { what: String, message: String },
}

impl Error {
    /// True for problems with the user's configuration (the CLI exits with code 2 for these).
    pub fn is_config(&self) -> bool {
        matches!(
            self,
            Error::Read { .. } | Error::Parse { .. } | Error::Invalid { .. }
        )
    }
}
