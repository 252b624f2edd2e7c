//! # comix-actor — the actor process
//!
//! Hosts E environment instances and their decentralised CoMix agents on the Zenoh bus
//! (ARCHITECTURE.md). Every step each [`agent::Agent`] publishes its [`proto::Intent`] on
//! `comix/<run>/a2a/<actor>/<agent>`; the [`agent::Inbox`] gathers the peers' intents of that
//! step from the bus under the step deadline (a late or missing one counts as "not listened
//! to"); then the agents coordinate and act, and the actor streams [`proto::TransitionChunk`]s
//! and [`proto::EpisodeStats`] to the learner, hot-swapping newer [`proto::Weights`] between
//! steps. If the learner vanishes the actor waits, rejoins with a new epoch id and the latest
//! weights, and never splices a sequence across the restart.
//!
//! Start reading at [`node::run`] (the process loop), then [`agent`] (the agent's boundary:
//! observation rows in, intent out, peers' intents in, action out) and [`pace`] (how an actor
//! keeps to its share of what the learner consumes).

pub mod agent;
mod error;
pub mod node;
pub mod pace;

pub use error::Error;

/// The role name this process declares on the bus (`comix/<run>/alive/actor/<id>`).
pub const ROLE: &str = "actor";

/// Open a Zenoh session from bus settings (the one place this crate configures Zenoh).
pub fn open_session(settings: &proto::bus::SessionSettings) -> Result<zenoh::Session, Error> {
    use zenoh::Wait;
    zenoh::open(zenoh_config(settings)?)
        .wait()
        .map_err(|e| Error::Bus {
            what: "opening the session",
            message: e.to_string(),
        })
}

/// The Zenoh configuration for bus settings.
fn zenoh_config(settings: &proto::bus::SessionSettings) -> Result<zenoh::Config, Error> {
    let mut config = zenoh::Config::default();
    for (key, value) in settings.json5_pairs() {
        config.insert_json5(key, &value).map_err(|e| Error::Bus {
            what: "configuring the session",
            message: format!("{key} = {value}: {e}"),
        })?;
    }
    Ok(config)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::bus::{CONNECT_RETRY_INIT_MS, CONNECT_RETRY_MAX_MS, SessionSettings};

    #[test]
    fn zenoh_takes_every_setting_and_the_client_retries_within_a_second() {
        for s in [
            SessionSettings::member("tcp/127.0.0.1:7447"),
            SessionSettings::learner("tcp/127.0.0.1:7447"),
        ] {
            let config = zenoh_config(&s).expect("zenoh accepts the bus settings");
            let retry = config.get_json("connect/retry").unwrap();
            assert!(
                retry.contains(&format!("\"period_init_ms\":{CONNECT_RETRY_INIT_MS}"))
                    && retry.contains(&format!("\"period_max_ms\":{CONNECT_RETRY_MAX_MS}")),
                "{retry}"
            );
            assert_eq!(config.get_json("transport/link/tx/lease").unwrap(), "2000");
        }
    }
}
