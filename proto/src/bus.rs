//! Bus settings as data: the Zenoh configuration every comix process applies, without
//! depending on zenoh here. Each process turns [`SessionSettings::json5_pairs`] into a
//! `zenoh::Config` with `insert_json5(key, value)`.
//!
//! Topology: the learner is a Zenoh **router** listening on its endpoint; actors (and tools)
//! are **clients** that connect to it and keep retrying when it is gone. Multicast and
//! gossip scouting are off: only explicit endpoints connect, so two runs on one LAN never mix.

use crate::security::Security;

/// Whether `endpoint` is encrypted: `quic/…` (QUIC, TLS 1.3 over UDP, with the run's
/// certificates); `tcp/…` is not.
///
/// Zenoh's `tls/` link is not offered: in Zenoh 1.10 it reads and writes one rustls stream
/// from two tasks at once through an `UnsafeCell` (eclipse-zenoh/zenoh issue 2557), and here
/// that showed as actors aborting on an impossible allocation inside rustls, frames delivered
/// under the wrong key and links torn down under load. The QUIC link keeps its send and
/// receive streams apart.
pub fn is_encrypted(endpoint: &str) -> bool {
    endpoint.starts_with("quic/")
}

/// Whether `endpoint`'s host is this machine only (`127.0.0.1`, `localhost`, `::1`, `[::1]`):
/// nobody else can reach a listener there.
pub fn is_loopback(endpoint: &str) -> bool {
    let rest = endpoint.split_once('/').map_or(endpoint, |(_, r)| r);
    let host = rest.rsplit_once(':').map_or(rest, |(h, _)| h);
    matches!(host, "localhost" | "::1" | "[::1]") || host.starts_with("127.")
}

/// Why a learner listening on `listen` with `security` must not start (ARCHITECTURE.md
/// "Security"): off loopback, a bus without TLS and authentication is anyone's who reaches the
/// port. `None`: it may.
pub fn refuse_listen(listen: &str, security: &Security) -> Option<String> {
    if is_loopback(listen)
        || (is_encrypted(listen) && security.tls.is_some() && security.authenticates())
    {
        return None;
    }
    Some(format!(
        "listening on {listen} (not loopback) without TLS and authentication would let anyone who reaches the port stop the run, feed it data or take its actors over; make secrets with `comix secrets --out DIR --actors N --host HOST`, listen on quic/HOST:PORT with --secrets DIR, or pass --insecure to accept that"
    ))
}

/// The Zenoh mode of a process.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Routes for its clients and listens on its endpoints: the learner.
    Router,
    /// Talks to other peers directly; no comix process uses it (routed peers did not deliver
    /// peer-to-peer in zenoh 1.10, see ARCHITECTURE.md).
    Peer,
    /// Connects to a router and sends and hears everything through it: actors and tools.
    Client,
}

impl Mode {
    /// The value of Zenoh's `mode` key: `"router"`, `"peer"` or `"client"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Router => "router",
            Mode::Peer => "peer",
            Mode::Client => "client",
        }
    }
}

/// First wait (ms) before a client retries a learner it cannot reach; it doubles per try…
pub const CONNECT_RETRY_INIT_MS: u64 = 200;
/// … up to this (ms).
pub const CONNECT_RETRY_MAX_MS: u64 = 1_000;

/// What a process needs to join the bus.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SessionSettings {
    /// Router for the learner, client for everyone else.
    pub mode: Mode,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to, e.g. `tcp/learner:7447`.
    pub connect: Vec<String>,
    /// Link lease in milliseconds: how fast a frozen peer is declared gone.
    pub lease_ms: u64,
    /// TLS, authentication and the router's ACL ([`crate::security`]); open by default.
    pub security: Security,
}

impl SessionSettings {
    /// The learner: a router listening on `listen`.
    pub fn learner(listen: &str) -> Self {
        Self {
            mode: Mode::Router,
            listen: vec![listen.to_string()],
            connect: Vec::new(),
            lease_ms: 2_000,
            security: Security::open(),
        }
    }

    /// An actor (or a tool): a client of the learner's router at `connect`. Everything it
    /// sends or hears goes through the router, which is what lets actors on other machines
    /// reach each other with nothing but the learner's endpoint.
    pub fn member(connect: &str) -> Self {
        Self {
            mode: Mode::Client,
            listen: Vec::new(),
            connect: vec![connect.to_string()],
            lease_ms: 2_000,
            security: Security::open(),
        }
    }

    /// The same settings with `security`.
    pub fn with_security(mut self, security: Security) -> Self {
        self.security = security;
        self
    }

    /// `(key, json5 value)` pairs for `zenoh::Config::insert_json5`.
    pub fn json5_pairs(&self) -> Vec<(&'static str, String)> {
        let list = |v: &[String]| {
            let quoted: Vec<String> = v.iter().map(|e| format!("{e:?}")).collect();
            format!("[{}]", quoted.join(","))
        };
        let mut out = vec![
            ("mode", format!("{:?}", self.mode.as_str())),
            ("scouting/multicast/enabled", "false".to_string()),
            ("scouting/gossip/enabled", "false".to_string()),
            ("listen/endpoints", list(&self.listen)),
            ("connect/endpoints", list(&self.connect)),
            ("transport/link/tx/lease", self.lease_ms.to_string()),
            // A sender blocked on a full queue gives the link up after 2 s (µs here): a peer
            // cut off the network is then dropped in seconds instead of stalling the sender
            // (the learner's loop, the other actors) for Zenoh's default 5 s or longer. A
            // receiver paused longer than that is rejoined by the actors with a new epoch.
            (
                "transport/link/tx/queue/congestion_control/block/wait_before_close",
                "2000000".to_string(),
            ),
            // Keep retrying, in the background, a learner that is not up yet or went away.
            ("connect/exit_on_failure", "false".to_string()),
            ("connect/timeout_ms", "-1".to_string()),
            // ... and retry often: Zenoh's default backoff grows to 4 s between tries, so an
            // actor whose link came back (a network cut, a restarted learner) sat up to 4 s
            // more before it saw the learner again. 200 ms doubling to 1 s costs a few
            // refused TCP connects per second while the learner is away.
            (
                "connect/retry",
                format!(
                    "{{period_init_ms: {}, period_max_ms: {}, period_increase_factor: 2}}",
                    CONNECT_RETRY_INIT_MS, CONNECT_RETRY_MAX_MS
                ),
            ),
        ];
        if self.mode == Mode::Router {
            out.push(("timestamping/enabled", "true".to_string()));
        }
        out.extend(self.security.json5_pairs());
        out
    }
}

/// Check an endpoint string of the form `tcp/HOST:PORT` or `quic/HOST:PORT` (`tls/` is refused
/// with the reason, see [`is_encrypted`]).
pub fn validate_endpoint(endpoint: &str) -> Result<(), String> {
    if endpoint.starts_with("tls/") {
        return Err(format!(
            "endpoint {endpoint:?}: Zenoh's tls/ link is unsound in Zenoh 1.10 (eclipse-zenoh/zenoh issue 2557); use quic/HOST:PORT, which is TLS 1.3 with the same certificates"
        ));
    }
    let rest = endpoint
        .strip_prefix("tcp/")
        .or_else(|| endpoint.strip_prefix("quic/"))
        .ok_or_else(|| {
            format!("endpoint {endpoint:?}: expected tcp/HOST:PORT or quic/HOST:PORT")
        })?;
    let (host, port) = rest
        .rsplit_once(':')
        .ok_or_else(|| format!("endpoint {endpoint:?}: missing :PORT"))?;
    if host.is_empty() {
        return Err(format!("endpoint {endpoint:?}: empty host"));
    }
    port.parse::<u16>()
        .map(|_| ())
        .map_err(|_| format!("endpoint {endpoint:?}: bad port {port:?}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn off_loopback_a_learner_needs_encryption_and_authentication() {
        use crate::security::{Credentials, TlsFiles};
        let secure = Security {
            tls: Some(TlsFiles {
                ca: "ca.pem".into(),
                cert: "learner.pem".into(),
                key: "learner.key".into(),
            }),
            auth: Some(Credentials::Dictionary("users.txt".into())),
            acl: None,
        };
        for open in ["tcp/127.0.0.1:7447", "tcp/localhost:1", "tcp/[::1]:7447"] {
            assert!(is_loopback(open), "{open}");
            assert_eq!(refuse_listen(open, &Security::open()), None, "{open}");
        }
        for far in ["tcp/0.0.0.0:7447", "tcp/10.0.0.2:7447", "quic/0.0.0.0:7447"] {
            assert!(!is_loopback(far), "{far}");
            assert!(refuse_listen(far, &Security::open()).is_some(), "{far}");
        }
        // Encryption needs the QUIC endpoint, the certificates and the password check together.
        assert_eq!(refuse_listen("quic/0.0.0.0:7447", &secure), None);
        assert!(refuse_listen("tcp/0.0.0.0:7447", &secure).is_some());
        let no_auth = Security {
            auth: None,
            ..secure.clone()
        };
        assert!(refuse_listen("quic/0.0.0.0:7447", &no_auth).is_some());
        assert!(validate_endpoint("quic/learner:7447").is_ok());
        let tls = validate_endpoint("tls/learner:7447").unwrap_err();
        assert!(tls.contains("quic/") && tls.contains("2557"), "{tls}");
        assert!(validate_endpoint("udp/learner:7447").is_err());
    }

    #[test]
    fn pairs_quote_endpoints_and_turn_scouting_off() {
        let s = SessionSettings::member("tcp/127.0.0.1:7447");
        let pairs = s.json5_pairs();
        assert!(pairs.contains(&("mode", "\"client\"".to_string())));
        assert!(pairs.contains(&("connect/endpoints", "[\"tcp/127.0.0.1:7447\"]".to_string())));
        assert!(pairs.contains(&("listen/endpoints", "[]".to_string())));
        assert!(pairs.contains(&("scouting/multicast/enabled", "false".to_string())));
        let retry = pairs.iter().find(|(k, _)| *k == "connect/retry").unwrap();
        assert!(retry.1.contains("period_max_ms: 1000"), "{}", retry.1);
    }

    #[test]
    fn endpoints_are_checked() {
        assert!(validate_endpoint("tcp/127.0.0.1:7447").is_ok());
        assert!(validate_endpoint("tcp/learner:7447").is_ok());
        assert!(validate_endpoint("udp/1.2.3.4:5").is_err());
        assert!(validate_endpoint("tcp/host").is_err());
        assert!(validate_endpoint("tcp/:80").is_err());
        assert!(validate_endpoint("tcp/h:99999").is_err());
    }
}
