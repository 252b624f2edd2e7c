//! Presence on the bus: every process holds a liveliness [`Token`] under
//! `comix/<run>/alive/<role>/<id>` ([`proto::keys::alive`]); a [`Presence`] reports the
//! tokens that appear and go.

use proto::{Role, keys};
use zenoh::handlers::FifoChannelHandler;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::sample::{Sample, SampleKind};

/// This process's presence; dropping it tells the others it is gone.
pub struct Token {
    pub(crate) _token: LivelinessToken,
}

/// A token that appeared or went.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PresenceEvent {
    /// The role in the key.
    pub role: Role,
    /// The id in the key (an actor's is `<actor>-<epoch>`).
    pub id: String,
    /// True when it appeared, false when it went.
    pub joined: bool,
}

impl PresenceEvent {
    /// An actor's id `<actor>-<epoch>` parsed, for actor tokens.
    pub fn actor_epoch(&self) -> Option<(u32, u64)> {
        if self.role != Role::Actor {
            return None;
        }
        keys::parse_actor_token(&self.id)
    }
}

/// Liveliness changes under a key expression (keys that are not presence keys are skipped).
pub struct Presence {
    pub(crate) sub: Subscriber<FifoChannelHandler<Sample>>,
}

impl Presence {
    /// The next change already queued.
    pub fn try_next(&self) -> Option<PresenceEvent> {
        while let Ok(Some(s)) = self.sub.try_recv() {
            let Some((role, id)) = keys::parse_alive(s.key_expr().as_str()) else {
                continue;
            };
            return Some(PresenceEvent {
                role,
                id,
                joined: s.kind() == SampleKind::Put,
            });
        }
        None
    }
}
