//! The one error enum of the actor crate.

/// Everything that can stop an actor.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Joining, publishing or subscribing failed.
    #[error(transparent)]
    Bus(#[from] bus::BusError),
    /// The learner's weights do not load into this actor's network.
    #[error("weights version {version} do not fit this actor's network: {message}")]
    Weights {
        /// Version of the weights that did not load.
        version: u64,
        /// Why they did not load.
        message: String,
    },
    /// The algorithm library refused (a config it cannot run).
    #[error(transparent)]
    Comix(#[from] comix::Error),
    /// A key or message could not be built.
    #[error(transparent)]
    Proto(#[from] proto::ProtoError),
}
