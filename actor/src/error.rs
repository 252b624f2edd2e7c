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
    /// Another process already acts as this actor number in the run.
    #[error(
        "actor {id} is already in the run (epoch {epoch} still up after {waited_s} s): give every \
         actor its own --id"
    )]
    DuplicateId {
        /// The actor number asked for.
        id: u32,
        /// The epoch of the process holding it.
        epoch: u64,
        /// How long this actor waited for it to go (a killed predecessor's token expires).
        waited_s: u64,
    },
    /// The learner never answered completely who is up, so this actor could not make sure
    /// that no other process acts as its number.
    #[error(
        "actor {id} could not make sure it is alone in the run: the learner's list of who is up \
         came back incomplete for {waited_s} s"
    )]
    ClaimUnconfirmed {
        /// The actor number asked for.
        id: u32,
        /// How long this actor asked.
        waited_s: u64,
    },
    /// A key or message could not be built.
    #[error(transparent)]
    Proto(#[from] proto::ProtoError),
}
