//! Opening a Zenoh session from [`SessionSettings`], and what is declared on it: typed
//! publishers and subscribers, presence, the latest-weights queryable and its query.

use std::marker::PhantomData;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use proto::Message;
use proto::bus::SessionSettings;
use tracing::warn;
use zenoh::Wait;
use zenoh::handlers::{FifoChannel, RingChannel};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::query::Queryable;

use crate::BusError;
use crate::error::zenoh_err;
use crate::presence::{Presence, Token};
use crate::topic::{DroppingQueue, Encoded, Inner, Qos, Queue, Receiver, Sender};

/// One process's Zenoh session.
pub struct Session {
    inner: zenoh::Session,
}

impl Session {
    /// Open a session with the settings every comix process applies (ARCHITECTURE.md: the
    /// learner a router, actors and tools its clients).
    pub fn open(settings: &SessionSettings) -> Result<Self, BusError> {
        Self::open_pairs(settings.json5_pairs())
    }

    /// A client session (`settings` of [`SessionSettings::member`]) that gives up connecting
    /// after `timeout` (an actor waits for its learner forever; a health check must not). A
    /// learner that refuses the credentials is a failure to connect too.
    pub fn open_bounded(settings: &SessionSettings, timeout: Duration) -> Result<Self, BusError> {
        let mut pairs = settings.json5_pairs();
        pairs.retain(|(k, _)| {
            !k.starts_with("connect/timeout_ms") && !k.starts_with("connect/exit_on_failure")
        });
        pairs.push(("connect/timeout_ms", timeout.as_millis().to_string()));
        pairs.push(("connect/exit_on_failure", "true".to_string()));
        Self::open_pairs(pairs)
    }

    /// A peer session on its own, listening and connecting nowhere: Zenoh routes its
    /// publications to its own subscribers (tests and tools of one process).
    pub fn open_isolated() -> Result<Self, BusError> {
        Self::open_pairs(vec![
            ("mode", "\"peer\"".to_string()),
            ("scouting/multicast/enabled", "false".to_string()),
            ("listen/endpoints", "[]".to_string()),
        ])
    }

    fn open_pairs(pairs: Vec<(&'static str, String)>) -> Result<Self, BusError> {
        let inner = zenoh::open(config(pairs)?)
            .wait()
            .map_err(zenoh_err("opening the session"))?;
        Ok(Self { inner })
    }

    /// A typed publisher on `key`.
    pub fn sender<M: Message>(&self, key: String, qos: Qos) -> Result<Sender<M>, BusError> {
        let mut b = self.inner.declare_publisher(key);
        if qos.block {
            b = b.congestion_control(CongestionControl::Block);
        }
        if qos.interactive {
            b = b.priority(Priority::InteractiveHigh).express(true);
        }
        let publisher = b.wait().map_err(zenoh_err("declaring a publisher"))?;
        Ok(Sender {
            publisher,
            _m: PhantomData,
        })
    }

    /// A typed subscriber on `key` (a key expression, wildcards allowed).
    pub fn receiver<M: Message>(&self, key: String, queue: Queue) -> Result<Receiver<M>, BusError> {
        let b = self.inner.declare_subscriber(key);
        let inner = match queue {
            Queue::Fifo(n) => Inner::Fifo(
                b.with(FifoChannel::new(n))
                    .wait()
                    .map_err(zenoh_err("declaring a subscriber"))?,
            ),
            Queue::Latest(n) => Inner::Ring(
                b.with(RingChannel::new(n))
                    .wait()
                    .map_err(zenoh_err("declaring a subscriber"))?,
            ),
            Queue::Dropping(n) => {
                let (tx, rx) = std::sync::mpsc::sync_channel(n);
                let dropped = Arc::new(AtomicU64::new(0));
                let count = dropped.clone();
                // Runs on the putting thread for a local publisher: it must never wait.
                let sub = b
                    .callback(move |sample| {
                        if tx.try_send(sample).is_err() {
                            count.fetch_add(1, Ordering::Relaxed);
                        }
                    })
                    .wait()
                    .map_err(zenoh_err("declaring a subscriber"))?;
                Inner::Dropping(DroppingQueue {
                    _sub: sub,
                    rx,
                    dropped,
                })
            }
        };
        Ok(Receiver::new(inner))
    }

    /// Watch the liveliness tokens under `key` (those already declared are reported first).
    pub fn presence(&self, key: String, queue: usize) -> Result<Presence, BusError> {
        let sub = self
            .inner
            .liveliness()
            .declare_subscriber(key)
            .history(true)
            .with(FifoChannel::new(queue))
            .wait()
            .map_err(zenoh_err("subscribing to liveliness"))?;
        Ok(Presence { sub })
    }

    /// The liveliness tokens up under `key` now, as `(role, id)` (a liveliness query: complete
    /// when the router has answered, unlike a [`Presence`], whose history has no end marker);
    /// empty when the query fails or nothing answers within `timeout`.
    pub fn alive_now(&self, key: String, timeout: Duration) -> Vec<(proto::Role, String)> {
        let Ok(replies) = self.inner.liveliness().get(key).timeout(timeout).wait() else {
            return Vec::new();
        };
        let mut up = Vec::new();
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result()
                && let Some(token) = proto::keys::parse_alive(sample.key_expr().as_str())
            {
                up.push(token);
            }
        }
        up
    }

    /// Declare this process present under `key` until the token is dropped.
    pub fn announce(&self, key: String) -> Result<Token, BusError> {
        let token = self
            .inner
            .liveliness()
            .declare_token(key)
            .wait()
            .map_err(zenoh_err("declaring liveliness"))?;
        Ok(Token { _token: token })
    }

    /// Answer queries on `key` with the latest frame given to [`LatestServer::set`].
    pub fn serve_latest<M: Message>(&self, key: String) -> Result<LatestServer<M>, BusError> {
        let latest: Arc<Mutex<Option<Vec<u8>>>> = Arc::new(Mutex::new(None));
        let served = latest.clone();
        let queryable = self
            .inner
            .declare_queryable(key)
            .callback(move |query| {
                // The lock is held only to clone the bytes.
                let bytes = served.lock().ok().and_then(|g| g.clone());
                if let Some(bytes) = bytes
                    && let Err(e) = query.reply(query.key_expr().clone(), bytes).wait()
                {
                    warn!(error = %e, "could not answer a query for the latest {}", M::NAME);
                }
            })
            .wait()
            .map_err(zenoh_err("declaring a queryable"))?;
        Ok(LatestServer {
            latest,
            _queryable: queryable,
            _m: PhantomData,
        })
    }

    /// Query `key` once; the first reply that decodes (a bad reply is logged and skipped),
    /// or `None` when nothing answered within `timeout`.
    pub fn fetch_latest<M: Message>(&self, key: String, timeout: Duration) -> Option<M> {
        let replies = self.inner.get(key).timeout(timeout).wait().ok()?;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                match proto::decode::<M>(&sample.payload().to_bytes()) {
                    Ok(m) => return Some(m),
                    Err(e) => warn!(error = %e, "bad {} reply", M::NAME),
                }
            }
        }
        None
    }

    /// Close the session (its publishers, subscribers and tokens go with it).
    pub fn close(self) {
        let _ = self.inner.close().wait();
    }
}

/// The Zenoh configuration for `(key, json5 value)` pairs.
fn config(pairs: Vec<(&'static str, String)>) -> Result<zenoh::Config, BusError> {
    let mut config = zenoh::Config::default();
    for (key, value) in pairs {
        config
            .insert_json5(key, &value)
            .map_err(|e| BusError::Zenoh {
                what: "configuring the session",
                message: format!("{key} = {value}: {e}"),
            })?;
    }
    Ok(config)
}

/// The learner's side of "give me the latest weights": a queryable that answers with the
/// frame last [`set`](LatestServer::set).
pub struct LatestServer<M> {
    latest: Arc<Mutex<Option<Vec<u8>>>>,
    _queryable: Queryable<()>,
    _m: PhantomData<fn(M)>,
}

impl<M: Message> LatestServer<M> {
    /// Answer from now on with `frame`.
    pub fn set(&self, frame: &Encoded<M>) {
        if let Ok(mut g) = self.latest.lock() {
            *g = Some(frame.bytes().to_vec());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::bus::{CONNECT_RETRY_INIT_MS, CONNECT_RETRY_MAX_MS};

    #[test]
    fn zenoh_takes_every_setting_and_the_client_retries_within_a_second() {
        for s in [
            SessionSettings::member("tcp/127.0.0.1:7447"),
            SessionSettings::learner("tcp/127.0.0.1:7447"),
        ] {
            let config = config(s.json5_pairs()).expect("zenoh accepts the bus settings");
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
