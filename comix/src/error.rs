//! The one error enum of the `comix` crate.

use std::path::PathBuf;

/// Everything that can go wrong inside `comix` (configs, checkpoints, weights, replay input).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    // Config files (load, parse, validate).
    /// A config file that cannot be read.
    #[error("cannot read config {path}")]
    Read {
        /// The config file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Config text that is not TOML or does not fit the config's keys and types (an unknown key,
    /// a wrong type or value).
    #[error("config {path}: {message}")]
    Parse {
        /// The config file (or the origin named for TOML text).
        path: PathBuf,
        /// The TOML parser's or deserialiser's message.
        message: String,
    },
    /// A config that parsed but breaks rules (or `--set` overrides that could not be applied),
    /// every problem listed.
    #[error("config {path} is invalid:\n  - {}", problems.join("\n  - "))]
    Invalid {
        /// The config file (or the origin named for TOML text).
        path: PathBuf,
        /// One message per problem, each naming its key.
        problems: Vec<String>,
    },

    /// `--set` overrides that name unknown keys or cannot be applied (the config file itself is
    /// fine), every problem listed.
    #[error("--set is invalid:\n  - {}", problems.join("\n  - "))]
    Overrides {
        /// One message per problem, each naming its `--set` key.
        problems: Vec<String>,
    },

    // Networks, learner state and replay input (model/, learn/).
    /// Weight bytes that cannot be decoded or do not fit the network (wrong sizes, corrupt).
    #[error("weights: {message}")]
    Weights {
        /// What could not be decoded or did not fit.
        message: String,
    },
    /// Learner state bytes (checkpoint) that cannot be decoded or do not fit this learner.
    #[error("learner state: {message}")]
    Checkpoint {
        /// What could not be decoded or did not fit.
        message: String,
    },
    /// An input array whose length does not match the shapes it claims (e.g. a replay batch).
    #[error("shape of {what}: {message}")]
    Shape {
        /// What was checked (e.g. `batch.obs`, `policy network`).
        what: String,
        /// What was expected and what was found.
        message: String,
    },
}

impl Error {
    /// True for problems with the user's configuration (the CLI exits with code 2 for these).
    pub fn is_config(&self) -> bool {
        matches!(
            self,
            Error::Read { .. }
                | Error::Parse { .. }
                | Error::Invalid { .. }
                | Error::Overrides { .. }
        )
    }
}
