//! The one error enum of the learner crate.

use std::path::PathBuf;

/// Everything that can fail in the learner crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An error of the algorithm crate: a config file, weights or learner state that do not fit.
    #[error(transparent)]
    Comix(#[from] comix::Error),
    /// An error encoding or decoding a wire message.
    #[error(transparent)]
    Proto(#[from] proto::ProtoError),
    /// A file operation on `path` failed.
    #[error("{what} {path}")]
    Io {
        /// What was being done, e.g. `"reading"`, `"writing metrics"`.
        what: &'static str,
        /// The file or directory concerned.
        path: PathBuf,
        /// The underlying I/O error.
        source: std::io::Error,
    },
    /// A checkpoint file refused: bad magic, checksum mismatch, truncated section or bad header.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// An error of the Zenoh bus (session, publisher, subscriber).
    #[error(transparent)]
    Bus(#[from] bus::BusError),
    /// A run directory that cannot be used: a resume with different env or agent settings, or
    /// a run name that is not a valid run id.
    #[error("run directory {path}: {reason}")]
    RunDir {
        /// The run directory.
        path: PathBuf,
        /// Why it cannot be used.
        reason: String,
    },
    /// A setting this process cannot run with, e.g. a method that trains in one process only.
    #[error("{message}")]
    Config {
        /// What is not supported, and what to do instead.
        message: String,
    },
}

impl Error {
    pub(crate) fn io(what: &'static str, path: &std::path::Path, source: std::io::Error) -> Self {
        Error::Io {
            what,
            path: path.to_path_buf(),
            source,
        }
    }
}
