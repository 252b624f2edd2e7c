//! Who may use a run's bus, as data (ARCHITECTURE.md "Security"): TLS files, user/password
//! credentials and the router's access-control list, turned into Zenoh configuration pairs like
//! [`SessionSettings`](crate::bus::SessionSettings).
//!
//! The learner is the router, so it is the one place that checks: it authenticates every client
//! (mutual TLS, and a user name and password from its dictionary) and filters what each may
//! send and hear by the user it authenticated ([`acl`]). Its own publications (weights,
//! control, status) come from its own session, not over a link, so no rule is needed to send
//! them, only to deliver them to a client.

use std::path::PathBuf;

use crate::keys::{self, ROOT, RunId};

/// The user name of actor `id` (`actor-<id>`), as its credentials and the ACL name it.
pub fn actor_user(id: u32) -> String {
    format!("actor-{id}")
}

/// The user name of read-only tools (`comix probe`, `comix watch`).
pub const VIEWER_USER: &str = "viewer";

/// Certificate files for mutual TLS: every process proves itself with a certificate signed by
/// the run's CA and trusts the peer's only if the CA signed it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TlsFiles {
    /// The CA certificate (PEM).
    pub ca: PathBuf,
    /// This process's certificate (PEM), signed by the CA.
    pub cert: PathBuf,
    /// Its private key (PEM).
    pub key: PathBuf,
}

/// Zenoh's user/password authentication: the router checks, clients present.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Credentials {
    /// The router's side: a file of `user:password` lines it checks every client against.
    Dictionary(PathBuf),
    /// A client's side.
    User {
        /// `actor-<id>` or [`VIEWER_USER`].
        user: String,
        /// Its password.
        password: String,
    },
}

/// What a process adds to its session settings to join a protected bus.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Security {
    /// Mutual TLS (`quic/HOST:PORT` endpoints: Zenoh's QUIC link reads its certificates from
    /// `transport/link/tls/*`); `None`: TCP.
    pub tls: Option<TlsFiles>,
    /// User/password authentication; `None`: anyone who reaches the port may connect.
    pub auth: Option<Credentials>,
    /// The router's access-control list (JSON5 of Zenoh's `access_control`), from [`acl`].
    pub acl: Option<String>,
}

impl Security {
    /// No TLS, no authentication, no ACL: what a bus on loopback without secrets runs.
    pub fn open() -> Self {
        Self::default()
    }

    /// Whether a stranger who reaches the port is kept out (authentication on).
    pub fn authenticates(&self) -> bool {
        self.auth.is_some()
    }

    /// `(key, json5 value)` pairs for `zenoh::Config::insert_json5`.
    pub fn json5_pairs(&self) -> Vec<(&'static str, String)> {
        let mut out = Vec::new();
        if let Some(t) = &self.tls {
            let path = |p: &PathBuf| format!("{:?}", p.to_string_lossy());
            out.extend([
                ("transport/link/tls/root_ca_certificate", path(&t.ca)),
                ("transport/link/tls/listen_certificate", path(&t.cert)),
                ("transport/link/tls/listen_private_key", path(&t.key)),
                ("transport/link/tls/connect_certificate", path(&t.cert)),
                ("transport/link/tls/connect_private_key", path(&t.key)),
                ("transport/link/tls/enable_mtls", "true".to_string()),
            ]);
        }
        match &self.auth {
            Some(Credentials::Dictionary(file)) => out.push((
                "transport/auth/usrpwd/dictionary_file",
                format!("{:?}", file.to_string_lossy()),
            )),
            // User and password in one insert: Zenoh validates them as a pair.
            Some(Credentials::User { user, password }) => out.push((
                "transport/auth/usrpwd",
                format!("{{user: {user:?}, password: {password:?}}}"),
            )),
            None => {}
        }
        if let Some(acl) = &self.acl {
            out.push(("access_control", acl.clone()));
        }
        out
    }
}

/// One ACL rule: `permission` for `messages` on `key_exprs` in the flow `flow`.
fn rule(id: &str, flow: &str, messages: &[&str], key_exprs: &[String]) -> String {
    let list = |v: &[&str]| {
        v.iter()
            .map(|m| format!("{m:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let keys: Vec<&str> = key_exprs.iter().map(String::as_str).collect();
    format!(
        "{{ id: {id:?}, permission: \"allow\", flows: [{flow:?}], messages: [{}], key_exprs: [{}] }}",
        list(messages),
        list(&keys)
    )
}

/// The router's access-control list for run `run` with the actors `actors` (ARCHITECTURE.md
/// "Security"). Everything not allowed is denied; what each client may do:
///
/// | who | may send (ingress) | may hear (egress) |
/// |---|---|---|
/// | `actor-<k>` | its chunks, episodes and intents on its own keys; its liveliness token `alive/actor/<k>-<epoch>`; subscriptions to weights, control, status, its own intents; the weights query; presence | weights, control, status, its own intents, the weights reply, presence |
/// | `viewer` | subscriptions to status; presence; the weights query (`comix probe`) | status, presence, the weights reply |
///
/// Nobody but the learner may publish weights or control, answer `weights/latest`, or write
/// another actor's keys.
pub fn acl(run: &RunId, actors: &[u32]) -> String {
    let presence = [
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ];
    let alive_all = keys::alive_all(run);
    let mut rules = Vec::new();
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for &k in actors {
        let user = actor_user(k);
        let own_intents = keys::a2a_actor(run, k);
        let sends = [
            keys::transitions(run, k),
            keys::episodes(run, k),
            format!("{ROOT}/{run}/a2a/{k}/*"),
        ];
        let hears = [
            keys::weights(run),
            keys::control(run),
            keys::status(run),
            own_intents.clone(),
        ];
        let ids = [
            format!("{user}-put"),
            format!("{user}-token"),
            format!("{user}-subscribe"),
            format!("{user}-query"),
            format!("{user}-presence"),
            format!("{user}-hear"),
            format!("{user}-reply"),
            format!("{user}-routes"),
        ];
        rules.push(rule(&ids[0], "ingress", &["put"], &sends));
        rules.push(rule(
            &ids[1],
            "ingress",
            &["liveliness_token"],
            &[format!("{ROOT}/{run}/alive/actor/{k}-$*")],
        ));
        rules.push(rule(&ids[2], "ingress", &["declare_subscriber"], &hears));
        rules.push(rule(
            &ids[3],
            "ingress",
            &["query"],
            &[keys::weights_latest(run)],
        ));
        rules.push(rule(
            &ids[4],
            "ingress",
            &presence[1..],
            std::slice::from_ref(&alive_all),
        ));
        rules.push(rule(&ids[5], "egress", &["put"], &hears));
        rules.push(rule(
            &ids[6],
            "egress",
            &["reply", "liveliness_token"],
            &[keys::weights_latest(run), alive_all.clone()],
        ));
        // Where the learner's subscriptions and queryable are: a client's publisher sends only
        // toward subscribers it has been told of (the learner's `transitions/*`, …).
        rules.push(rule(
            &ids[7],
            "egress",
            &["declare_subscriber", "declare_queryable"],
            &[format!("{ROOT}/{run}/**")],
        ));
        subjects.push(format!("{{ id: {user:?}, usernames: [{user:?}] }}"));
        let list = ids
            .iter()
            .map(|i| format!("{i:?}"))
            .collect::<Vec<_>>()
            .join(", ");
        policies.push(format!("{{ rules: [{list}], subjects: [{user:?}] }}"));
    }
    let v = VIEWER_USER;
    rules.push(rule(
        "viewer-subscribe",
        "ingress",
        &["declare_subscriber"],
        &[keys::status(run)],
    ));
    rules.push(rule(
        "viewer-presence",
        "ingress",
        &presence[1..],
        std::slice::from_ref(&alive_all),
    ));
    rules.push(rule(
        "viewer-query",
        "ingress",
        &["query"],
        &[keys::weights_latest(run)],
    ));
    rules.push(rule(
        "viewer-hear",
        "egress",
        &["put", "liveliness_token"],
        &[keys::status(run), alive_all],
    ));
    rules.push(rule(
        "viewer-reply",
        "egress",
        &["reply", "declare_queryable"],
        &[keys::weights_latest(run)],
    ));
    subjects.push(format!("{{ id: {v:?}, usernames: [{v:?}] }}"));
    policies.push(format!(
        "{{ rules: [\"viewer-subscribe\", \"viewer-presence\", \"viewer-query\", \"viewer-hear\", \"viewer-reply\"], subjects: [{v:?}] }}"
    ));
    format!(
        "{{ enabled: true, default_permission: \"deny\", rules: [{}], subjects: [{}], policies: [{}] }}",
        rules.join(", "),
        subjects.join(", "),
        policies.join(", ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_client_presents_user_and_password_in_one_pair_and_the_router_its_dictionary() {
        let client = Security {
            auth: Some(Credentials::User {
                user: "actor-3".into(),
                password: "p\"w".into(),
            }),
            ..Security::open()
        };
        assert_eq!(
            client.json5_pairs(),
            vec![(
                "transport/auth/usrpwd",
                r#"{user: "actor-3", password: "p\"w"}"#.to_string()
            )]
        );
        let router = Security {
            tls: Some(TlsFiles {
                ca: "/s/ca.pem".into(),
                cert: "/s/learner.pem".into(),
                key: "/s/learner.key".into(),
            }),
            auth: Some(Credentials::Dictionary("/s/users.txt".into())),
            acl: Some("{}".into()),
        };
        let pairs = router.json5_pairs();
        assert!(pairs.contains(&("transport/link/tls/enable_mtls", "true".into())));
        assert!(pairs.contains(&(
            "transport/link/tls/listen_certificate",
            "\"/s/learner.pem\"".into()
        )));
        assert!(pairs.contains(&(
            "transport/auth/usrpwd/dictionary_file",
            "\"/s/users.txt\"".into()
        )));
        assert_eq!(pairs.last(), Some(&("access_control", "{}".to_string())));
        assert!(Security::open().json5_pairs().is_empty());
    }

    #[test]
    fn the_acl_names_every_actor_on_its_own_keys_and_nobody_on_weights_or_control() {
        let run = RunId::new("r1").unwrap();
        let acl = acl(&run, &[0, 7]);
        assert!(acl.starts_with("{ enabled: true, default_permission: \"deny\""));
        for k in [0, 7] {
            assert!(acl.contains(&format!("usernames: [\"actor-{k}\"]")));
            assert!(acl.contains(&format!(
                "\"comix/r1/transitions/{k}\", \"comix/r1/episodes/{k}\", \"comix/r1/a2a/{k}/*\""
            )));
            assert!(acl.contains(&format!("\"comix/r1/alive/actor/{k}-$*\"")));
        }
        // Weights and control appear only in subscriptions and egress, never as a client's put.
        for put in acl.split("{ id: ").filter(|r| r.contains("\"ingress\"]")) {
            if put.contains("messages: [\"put\"]") {
                assert!(
                    !put.contains("weights") && !put.contains("control"),
                    "{put}"
                );
            }
            assert!(
                !put.contains("declare_queryable") && !put.contains("\"reply\""),
                "{put}"
            );
        }
        assert!(acl.contains("usernames: [\"viewer\"]"));
    }
}
