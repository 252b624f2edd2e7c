//! A protected bus on loopback (ARCHITECTURE.md "Security"): the learner's router with mutual
//! TLS, the user dictionary and the run's ACL, clients with and without the right secrets.
//! Every wait is bounded.

use std::net::TcpListener;
use std::time::Duration;

use bus::{Encoded, Qos, Queue, Secrets, Session};
use proto::bus::SessionSettings;
use proto::security::{Credentials, Security};
use proto::{Control, Role, RunId, Weights, keys};

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .expect("a free port")
        .local_addr()
        .unwrap()
        .port()
}

const JOIN: Duration = Duration::from_secs(3);

fn stop() -> Control {
    Control::Stop {
        learner: 0,
        reason: "a stranger".into(),
    }
}

/// The router's secured session and what it hears: `(session, receivers by key)`.
struct Router {
    _session: Session,
    heard: Vec<(String, bus::Receiver<Control>)>,
}

impl Router {
    fn open(endpoint: &str, security: Security, listen_on: &[String]) -> Router {
        let session =
            Session::open(&SessionSettings::learner(endpoint).with_security(security)).unwrap();
        let heard = listen_on
            .iter()
            .map(|k| {
                let r = session
                    .receiver::<Control>(k.clone(), Queue::Fifo(64))
                    .unwrap();
                (k.clone(), r)
            })
            .collect();
        Router {
            _session: session,
            heard,
        }
    }

    /// The keys of the frames that arrive on the subscription `sub` until none has come for
    /// 300 ms (waiting at most `first` for the first).
    fn keys_heard(&self, sub: &str, first: Duration) -> Vec<String> {
        let (_, r) = self
            .heard
            .iter()
            .find(|(k, _)| k == sub)
            .expect("a receiver");
        let mut keys = Vec::new();
        let mut wait = first;
        while let Ok(Some(f)) = r.frame_timeout(wait) {
            keys.push(f.key().to_string());
            wait = Duration::from_millis(300);
        }
        keys
    }

    /// Whether a frame arrives on `key` within `wait`.
    fn hears(&self, key: &str, wait: Duration) -> bool {
        let (_, r) = self
            .heard
            .iter()
            .find(|(k, _)| k == key)
            .expect("a receiver");
        matches!(r.frame_timeout(wait), Ok(Some(_)))
    }
}

fn client(endpoint: &str, security: Security) -> Result<Session, bus::BusError> {
    Session::open_bounded(
        &SessionSettings::member(endpoint).with_security(security),
        JOIN,
    )
}

#[test]
fn over_quic_only_the_runs_actors_connect_and_an_actor_can_write_only_its_own_keys() {
    let dir = tempfile::tempdir().unwrap();
    let secrets = Secrets::generate(dir.path(), 2, &[]).unwrap();
    let other = tempfile::tempdir().unwrap();
    let foreign = Secrets::generate(other.path(), 2, &[]).unwrap();
    let run = RunId::new("sec").unwrap();
    let ep = format!("quic/127.0.0.1:{}", free_port());
    let own = keys::transitions(&run, 0);
    let others = keys::transitions(&run, 1);
    let weights = keys::weights(&run);
    let control = keys::control(&run);
    // The learner's own subscriptions: every actor's chunks under one wildcard.
    let all_chunks = keys::transitions_all(&run);
    let router = Router::open(
        &ep,
        secrets.learner(&run, true).unwrap(),
        &[all_chunks.clone(), weights.clone(), control.clone()],
    );

    // Strangers: no credentials at all, another run's CA, the right certificate with a wrong
    // password, credentials without a certificate.
    assert!(client(&ep, Security::open()).is_err(), "no credentials");
    assert!(
        client(&ep, foreign.client("actor-0", true).unwrap()).is_err(),
        "another CA's certificate and password"
    );
    let mut wrong = secrets.client("actor-0", true).unwrap();
    wrong.auth = Some(Credentials::User {
        user: "actor-0".into(),
        password: "guessed".into(),
    });
    assert!(client(&ep, wrong).is_err(), "a wrong password");
    assert!(
        client(&ep, secrets.client("actor-0", false).unwrap()).is_err(),
        "no client certificate"
    );

    // Actor 0 with its own secrets: its own key arrives; weights, control and actor 1's key
    // do not.
    let actor = client(&ep, secrets.client("actor-0", true).unwrap()).expect("actor 0 joins");
    let put = |key: &str| {
        let s = actor
            .sender::<Control>(key.to_string(), Qos::RELIABLE)
            .unwrap();
        for _ in 0..3 {
            s.put(&stop()).unwrap();
        }
    };
    // A client's publisher sends only toward the subscribers it has been told of, which takes a
    // moment after joining: repeat the round (bounded) until actor 0's own chunks arrive. Sent
    // last on one reliable link, so anything let through before them would be in too.
    let start = std::time::Instant::now();
    let mut chunks = Vec::new();
    while chunks.is_empty() && start.elapsed() < Duration::from_secs(20) {
        for k in [&weights, &control, &others] {
            put(k);
        }
        put(&own);
        chunks = router.keys_heard(&all_chunks, Duration::from_secs(1));
    }
    assert!(!chunks.is_empty(), "actor 0's own chunk key");
    assert!(
        chunks.iter().all(|k| *k == own),
        "only its own key: {chunks:?}"
    );
    for k in [&weights, &control] {
        assert!(
            !router.hears(k, Duration::from_millis(300)),
            "{k} was let through"
        );
    }

    // Nor may it answer the weights query in the learner's place, or claim another's presence:
    // the learner's token, or actor 1's. Its own token goes last on the link: once it is up,
    // any let through before it would be too.
    let fake = actor
        .serve_latest::<Weights>(keys::weights_latest(&run))
        .unwrap();
    fake.set(&Encoded::new(&Weights::new(1 << 30, 0, 0, vec![1, 2, 3])).unwrap());
    let _tokens = [
        actor
            .announce(keys::alive(&run, Role::Learner, 1).unwrap())
            .unwrap(),
        actor
            .announce(keys::alive(&run, Role::Actor, "1-5").unwrap())
            .unwrap(),
        actor
            .announce(keys::alive(&run, Role::Actor, "0-7").unwrap())
            .unwrap(),
    ];
    let peer = client(&ep, secrets.client("actor-1", true).unwrap()).expect("actor 1 joins");
    let start = std::time::Instant::now();
    let mut up = Vec::new();
    while up.is_empty() && start.elapsed() < Duration::from_secs(5) {
        up = peer.alive_now(keys::alive_all(&run), Duration::from_secs(1));
    }
    assert_eq!(
        up,
        vec![(Role::Actor, "0-7".to_string())],
        "only actor 0's own token"
    );
    let answer =
        peer.fetch_latest::<Weights>(keys::weights_latest(&run), Duration::from_millis(500));
    assert!(answer.is_none(), "actor 0 answered the weights query");
}

#[test]
fn over_tcp_a_password_is_needed_and_the_viewer_may_only_listen() {
    let dir = tempfile::tempdir().unwrap();
    let secrets = Secrets::generate(dir.path(), 1, &[]).unwrap();
    let run = RunId::new("sec").unwrap();
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let control = keys::control(&run);
    let episodes = keys::episodes(&run, 0);
    let router = Router::open(
        &ep,
        secrets.learner(&run, false).unwrap(),
        &[control.clone(), episodes.clone()],
    );
    assert!(client(&ep, Security::open()).is_err(), "no credentials");
    let viewer = client(&ep, secrets.client("viewer", false).unwrap()).expect("the viewer joins");
    let s = viewer
        .sender::<Control>(control.clone(), Qos::RELIABLE)
        .unwrap();
    let e = viewer
        .sender::<Control>(episodes.clone(), Qos::RELIABLE)
        .unwrap();
    for _ in 0..3 {
        s.put(&stop()).unwrap();
        e.put(&stop()).unwrap();
    }
    assert!(!router.hears(&control, Duration::from_millis(500)));
    assert!(!router.hears(&episodes, Duration::from_millis(100)));
    // Actor 0 over TCP with its password writes its episodes.
    let actor = client(&ep, secrets.client("actor-0", false).unwrap()).expect("actor 0 joins");
    let a = actor
        .sender::<Control>(episodes.clone(), Qos::RELIABLE)
        .unwrap();
    // Repeated until heard (bounded): the publisher learns of the router's subscriber a moment
    // after joining.
    let start = std::time::Instant::now();
    let mut heard = false;
    while !heard && start.elapsed() < Duration::from_secs(20) {
        a.put(&stop()).unwrap();
        heard = router.hears(&episodes, Duration::from_millis(500));
    }
    assert!(heard, "actor 0's episodes");
}

#[test]
fn a_secrets_directory_keeps_its_keys_private_and_names_what_is_missing() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let s = Secrets::generate(dir.path(), 1, &["learner".into()]).unwrap();
    for f in [
        "ca.key",
        "learner.key",
        "actor-0.key",
        "actor-0.password",
        "users.txt",
    ] {
        let mode = std::fs::metadata(dir.path().join(f))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o077, 0, "{f} is private: {mode:o}");
    }
    let users = std::fs::read_to_string(dir.path().join("users.txt")).unwrap();
    assert_eq!(users.lines().count(), 2, "actor-0 and viewer: {users}");
    assert!(users.starts_with("actor-0:") && users.contains("\nviewer:"));
    let err = s.client("actor-5", false).unwrap_err().to_string();
    assert!(err.contains("actor-5.password"), "{err}");
    let empty = tempfile::tempdir().unwrap();
    let err = Secrets::open(empty.path()).unwrap_err().to_string();
    assert!(err.contains("ca.pem"), "{err}");
}
