//! The one error enum of the actor crate.

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Comix(#[from] comix::Error),
    #[error(transparent)]
    Proto(#[from] proto::ProtoError),
    #[error("bus: {what}: {message}")]
    Bus { what: &'static str, message: String },
    #[error("weights version {version} do not fit this actor's network: {message}")]
    Weights { version: u64, message: String },
}
