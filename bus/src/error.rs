//! The bus's error type, wrapped by the actor's and the learner's errors.

/// What can go wrong on the bus.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// A Zenoh call failed; `what` names the step (e.g. "subscribing to weights").
    #[error("bus: {what}: {message}")]
    Zenoh {
        /// The step that failed.
        what: &'static str,
        /// Zenoh's own message.
        message: String,
    },
    /// A secrets directory could not be made or read (the message names the file).
    #[error("secrets: {message}")]
    Secrets {
        /// What failed, with the file.
        message: String,
    },
    /// A message could not be encoded (or a key could not be built).
    #[error(transparent)]
    Proto(#[from] proto::ProtoError),
}

/// Map a Zenoh error into [`BusError::Zenoh`] naming the step.
pub(crate) fn zenoh_err(what: &'static str) -> impl Fn(zenoh::Error) -> BusError {
    move |e| BusError::Zenoh {
        what,
        message: e.to_string(),
    }
}
