//! Zenoh key expressions, one builder per topic, all under `comix/<run>/…` so two runs never mix.
//!
//! Builders take a [`RunId`], which can only be made from a valid id, so every key they return
//! is a valid zenoh key expression. Wildcard builders (`*_all`, [`a2a_actor`]) are for
//! subscriptions only.
//!
//! [`weights_latest`] is deliberately not under a wildcard of [`weights`]: an actor subscribed to
//! `comix/<run>/weights` does not see replies of the `…/weights/latest` queryable, and the
//! weights subscription must stay an exact key.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::ProtoError;

/// First chunk of every comix key.
pub const ROOT: &str = "comix";

const MAX_ID_LEN: usize = 64;

fn is_valid_chunk(s: &str) -> bool {
    (1..=MAX_ID_LEN).contains(&s.len())
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// Checks that `run` is 1 to 64 characters of `[A-Za-z0-9_-]`, so it is one plain key chunk
/// (no `/`, no wildcard, nothing zenoh reserves).
pub fn validate_run_id(run: &str) -> Result<(), ProtoError> {
    if is_valid_chunk(run) {
        Ok(())
    } else {
        Err(ProtoError::BadKey {
            what: "run id",
            value: run.to_owned(),
        })
    }
}

/// A validated run id (see [`validate_run_id`]); deserialising checks it too.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct RunId(String);

impl RunId {
    /// Validates `run` and wraps it.
    pub fn new(run: impl Into<String>) -> Result<Self, ProtoError> {
        let run = run.into();
        validate_run_id(&run)?;
        Ok(Self(run))
    }

    /// The id as written in keys.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for RunId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl AsRef<str> for RunId {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

impl FromStr for RunId {
    type Err = ProtoError;

    fn from_str(s: &str) -> Result<Self, ProtoError> {
        Self::new(s)
    }
}

impl TryFrom<String> for RunId {
    type Error = ProtoError;

    fn try_from(s: String) -> Result<Self, ProtoError> {
        Self::new(s)
    }
}

impl From<RunId> for String {
    fn from(run: RunId) -> String {
        run.0
    }
}

/// Kind of comix process, as it appears in liveliness keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    /// The learner process.
    Learner,
    /// An actor process.
    Actor,
    /// The `comix` launcher.
    Launcher,
}

impl Role {
    /// Every role, in key order.
    pub const ALL: [Role; 3] = [Role::Learner, Role::Actor, Role::Launcher];

    /// `learner`, `actor` or `launcher`.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Learner => "learner",
            Role::Actor => "actor",
            Role::Launcher => "launcher",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Role {
    type Err = ProtoError;

    fn from_str(s: &str) -> Result<Self, ProtoError> {
        Role::ALL
            .into_iter()
            .find(|r| r.as_str() == s)
            .ok_or_else(|| ProtoError::BadKey {
                what: "role",
                value: s.to_owned(),
            })
    }
}

/// `comix/<run>/a2a/<actor>/<agent>`: intents of one agent ([`Intent`](crate::Intent)).
pub fn a2a(run: &RunId, actor: u32, agent: u16) -> String {
    format!("{ROOT}/{run}/a2a/{actor}/{agent}")
}

/// `comix/<run>/a2a/<actor>/*`: intents of every agent of one actor (subscription).
pub fn a2a_actor(run: &RunId, actor: u32) -> String {
    format!("{ROOT}/{run}/a2a/{actor}/*")
}

/// `comix/<run>/transitions/<actor>`: chunks of one actor
/// ([`TransitionChunk`](crate::TransitionChunk)).
pub fn transitions(run: &RunId, actor: u32) -> String {
    format!("{ROOT}/{run}/transitions/{actor}")
}

/// `comix/<run>/transitions/*`: chunks of every actor (the learner's subscription).
pub fn transitions_all(run: &RunId) -> String {
    format!("{ROOT}/{run}/transitions/*")
}

/// `comix/<run>/weights`: weights publications ([`Weights`](crate::Weights)).
pub fn weights(run: &RunId) -> String {
    format!("{ROOT}/{run}/weights")
}

/// `comix/<run>/weights/latest`: the learner's queryable answering the latest
/// [`Weights`](crate::Weights).
pub fn weights_latest(run: &RunId) -> String {
    format!("{ROOT}/{run}/weights/latest")
}

/// `comix/<run>/episodes/<actor>`: episode summaries of one actor
/// ([`EpisodeStats`](crate::EpisodeStats)).
pub fn episodes(run: &RunId, actor: u32) -> String {
    format!("{ROOT}/{run}/episodes/{actor}")
}

/// `comix/<run>/episodes/*`: episode summaries of every actor (subscription).
pub fn episodes_all(run: &RunId) -> String {
    format!("{ROOT}/{run}/episodes/*")
}

/// `comix/<run>/alive/<role>/<id>`: liveliness token of one process.
///
/// `id` (an actor number, a host name, …) must render to 1 to 64 characters of
/// `[A-Za-z0-9_-]`, else [`ProtoError::BadKey`].
pub fn alive(run: &RunId, role: Role, id: impl fmt::Display) -> Result<String, ProtoError> {
    let id = id.to_string();
    if !is_valid_chunk(&id) {
        return Err(ProtoError::BadKey {
            what: "alive id",
            value: id,
        });
    }
    Ok(format!("{ROOT}/{run}/alive/{role}/{id}"))
}

/// A fresh process epoch (an actor's `<epoch>` in its [`alive`] id, the learner's id and the
/// `learner` of its [`Weights`](crate::Weights) and [`Control`](crate::Control)): it differs
/// between restarts of the same process, so a message of an earlier incarnation is told apart.
/// 52 bits, so it survives a round trip through an f64 in the JSON records.
pub fn fresh_epoch(salt: u64) -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0) as u64;
    let mut x = nanos ^ (u64::from(std::process::id()) << 32) ^ salt.rotate_left(17);
    // splitmix64 finaliser, so consecutive starts give unrelated ids.
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (x ^ (x >> 31)) & 0x000f_ffff_ffff_ffff
}

/// `comix/<run>/alive/**`: every liveliness token of the run (subscription).
pub fn alive_all(run: &RunId) -> String {
    format!("{ROOT}/{run}/alive/**")
}

/// Role and id of a key made by [`alive`]; `None` for any other key.
pub fn parse_alive(key: &str) -> Option<(Role, String)> {
    match split_run_key(key)?.as_slice() {
        ["alive", role, id] if is_valid_chunk(id) => Some((role.parse().ok()?, (*id).to_owned())),
        _ => None,
    }
}

/// Actor number and epoch of an actor's [`alive`] id `<actor>-<epoch>`.
pub fn parse_actor_token(id: &str) -> Option<(u32, u64)> {
    let (a, e) = id.split_once('-')?;
    Some((parse_canonical_u32(a)?, e.parse().ok()?))
}

/// `comix/<run>/status`: learner progress ([`Status`](crate::Status)).
pub fn status(run: &RunId) -> String {
    format!("{ROOT}/{run}/status")
}

/// `comix/<run>/control`: run-wide commands ([`Control`](crate::Control)).
pub fn control(run: &RunId) -> String {
    format!("{ROOT}/{run}/control")
}

/// Actor of a key made by [`transitions`]; `None` for any other key.
pub fn parse_actor_from_transitions(key: &str) -> Option<u32> {
    match split_run_key(key)?.as_slice() {
        ["transitions", actor] => parse_canonical_u32(actor),
        _ => None,
    }
}

/// Actor of a key made by [`episodes`]; `None` for any other key.
pub fn parse_actor_from_episodes(key: &str) -> Option<u32> {
    match split_run_key(key)?.as_slice() {
        ["episodes", actor] => parse_canonical_u32(actor),
        _ => None,
    }
}

/// The chunks after `comix/<run>/`, if `key` starts that way with a valid run id.
fn split_run_key(key: &str) -> Option<Vec<&str>> {
    let mut chunks = key.split('/');
    if chunks.next()? != ROOT || !is_valid_chunk(chunks.next()?) {
        return None;
    }
    Some(chunks.collect())
}

/// Only the form [`transitions`] writes: no sign, no leading zeros.
fn parse_canonical_u32(s: &str) -> Option<u32> {
    let canonical = s == "0" || (!s.starts_with('0') && s.bytes().all(|b| b.is_ascii_digit()));
    if canonical { s.parse().ok() } else { None }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run() -> RunId {
        RunId::new("exp-1_a").unwrap()
    }

    #[test]
    fn builders_write_the_documented_keys() {
        let r = run();
        assert_eq!(a2a(&r, 3, 1), "comix/exp-1_a/a2a/3/1");
        assert_eq!(a2a_actor(&r, 3), "comix/exp-1_a/a2a/3/*");
        assert_eq!(transitions(&r, 12), "comix/exp-1_a/transitions/12");
        assert_eq!(transitions_all(&r), "comix/exp-1_a/transitions/*");
        assert_eq!(weights(&r), "comix/exp-1_a/weights");
        assert_eq!(weights_latest(&r), "comix/exp-1_a/weights/latest");
        assert_eq!(episodes(&r, 0), "comix/exp-1_a/episodes/0");
        assert_eq!(episodes_all(&r), "comix/exp-1_a/episodes/*");
        assert_eq!(
            alive(&r, Role::Actor, 4).unwrap(),
            "comix/exp-1_a/alive/actor/4"
        );
        assert_eq!(
            alive(&r, Role::Learner, "main").unwrap(),
            "comix/exp-1_a/alive/learner/main"
        );
        assert_eq!(alive_all(&r), "comix/exp-1_a/alive/**");
        assert_eq!(status(&r), "comix/exp-1_a/status");
        assert_eq!(control(&r), "comix/exp-1_a/control");
    }

    #[test]
    fn run_ids_are_validated() {
        for ok in ["a", "A-z_09", &"x".repeat(64)] {
            assert!(RunId::new(ok).is_ok(), "{ok}");
        }
        for bad in [
            "",
            "a/b",
            "*",
            "**",
            "a b",
            "é",
            "r$",
            "r?x",
            "r#",
            &"x".repeat(65),
        ] {
            assert!(
                matches!(
                    RunId::new(bad),
                    Err(ProtoError::BadKey { what: "run id", .. })
                ),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn run_id_serde_validates() {
        // Through a minimal serde round trip: bincode, as the crate has no JSON.
        let cfg = bincode::config::standard();
        let bytes = bincode::serde::encode_to_vec("ok-run", cfg).unwrap();
        let (r, _): (RunId, _) = bincode::serde::decode_from_slice(&bytes, cfg).unwrap();
        assert_eq!(r.as_str(), "ok-run");
        let bytes = bincode::serde::encode_to_vec("bad/run", cfg).unwrap();
        assert!(bincode::serde::decode_from_slice::<RunId, _>(&bytes, cfg).is_err());
    }

    #[test]
    fn alive_ids_are_validated() {
        assert!(alive(&run(), Role::Actor, "a/b").is_err());
        assert!(alive(&run(), Role::Actor, "").is_err());
        assert!(alive(&run(), Role::Actor, "*").is_err());
    }

    #[test]
    fn parse_alive_inverts_alive() {
        for role in Role::ALL {
            let key = alive(&run(), role, "node-7").unwrap();
            assert_eq!(parse_alive(&key), Some((role, "node-7".to_owned())));
        }
        for bad in [
            "comix/r/alive/actor",
            "comix/r/alive/actor/1/2",
            "comix/r/alive/boss/1",
            "comix/r/alive/actor/*",
            "comix/r/alive/actor/",
            "comix/r/a2a/actor/1",
            "comix/a/b/alive/actor/1",
            "other/r/alive/actor/1",
            "comix//alive/actor/1",
            "",
        ] {
            assert_eq!(parse_alive(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn parse_actor_inverts_transitions() {
        for actor in [0, 1, 42, u32::MAX] {
            assert_eq!(
                parse_actor_from_transitions(&transitions(&run(), actor)),
                Some(actor)
            );
        }
        for bad in [
            "comix/r/transitions/*",
            "comix/r/transitions/+1",
            "comix/r/transitions/01",
            "comix/r/transitions/-1",
            "comix/r/transitions/4294967296",
            "comix/r/transitions/",
            "comix/r/transitions/1/2",
            "comix/r/episodes/1",
            "comix/bad run/transitions/1",
        ] {
            assert_eq!(parse_actor_from_transitions(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn parse_actor_inverts_episodes() {
        for actor in [0, 1, 42, u32::MAX] {
            assert_eq!(
                parse_actor_from_episodes(&episodes(&run(), actor)),
                Some(actor)
            );
        }
        for bad in [
            "comix/r/episodes/*",
            "comix/r/episodes/01",
            "comix/r/episodes/1/2",
            "comix/r/transitions/1",
            "comix/bad run/episodes/1",
        ] {
            assert_eq!(parse_actor_from_episodes(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn roles_round_trip_through_strings() {
        for role in Role::ALL {
            assert_eq!(role.to_string().parse::<Role>().unwrap(), role);
        }
        assert!("Actor".parse::<Role>().is_err());
    }
}
