//! The distributed system as processes: a learner and actors (`comix-e2e learner|actor`) on
//! loopback, the learner's metrics read from its run directory. Every wait is bounded.

use std::time::Duration;

use comix_tests::cluster::{Harness, TINY, number_after, open_session};
use proto::{Control, RunId, TransitionChunk, Weights, keys};
use zenoh::Wait;

const EXE: &str = env!("CARGO_BIN_EXE_comix-e2e");
const WAIT: Duration = Duration::from_secs(90);

/// The cluster tests run one at a time: each is several processes on a 2-core machine.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// The epoch of the learner serving `weights/latest` (0 when none answers in time).
fn learner_epoch(s: &zenoh::Session, run: &RunId) -> u64 {
    let Ok(replies) = s
        .get(keys::weights_latest(run))
        .timeout(Duration::from_secs(5))
        .wait()
    else {
        return 0;
    };
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result()
            && let Ok(w) = proto::decode::<Weights>(&sample.payload().to_bytes())
        {
            return w.learner;
        }
    }
    0
}

/// Stop the run as its learner would (a stop names the learner that gives it).
fn stop(h: &Harness) {
    let s = open_session(&h.endpoint);
    let run = RunId::new("e2e").unwrap();
    let bytes = proto::encode(&Control::Stop {
        learner: learner_epoch(&s, &run),
        reason: "test over".into(),
    })
    .unwrap();
    // The learner may not have matched the new peer yet: repeat a few times.
    for _ in 0..5 {
        s.put(keys::control(&run), bytes.clone()).wait().unwrap();
        std::thread::sleep(Duration::from_millis(200));
    }
    let _ = s.close().wait();
}

fn streaming(h: &Harness, actor: u32, more_than: f64) -> bool {
    h.system(&format!("system/actor_{actor}_env_steps")) > more_than
}

#[test]
fn two_actors_feed_one_learner_and_act_on_new_weights() {
    let _serial = serial();
    let mut h = Harness::new(std::path::Path::new(EXE), TINY);
    h.start_learner(false);
    h.start_actor(0);
    h.start_actor(1);
    let ok = h.wait_until(WAIT, |h| {
        streaming(h, 0, 0.0) && streaming(h, 1, 0.0) && h.system("system/weights_version") > 3.0
    });
    assert!(
        ok,
        "no updates from both actors; last system record: {:?}",
        h.last_system()
    );
    // Updates were made from both actors' data.
    let updates = h
        .last_system()
        .and_then(|m| m["updates"].as_u64())
        .unwrap_or(0);
    assert!(updates > 0);
    stop(&h);
    let (learner_log, actor_logs) = h.wait_all(Duration::from_secs(60));
    assert!(learner_log.contains("learner done"), "{learner_log}");
    for (id, log) in actor_logs {
        let v = number_after(&log, "weights v").unwrap_or(0);
        let applied = number_after(&log, &format!("weights v{v} (")).unwrap_or(0);
        assert!(
            v > 1 && applied > 0,
            "actor {id} did not act with new weights:\n{log}"
        );
        assert!(
            log.contains("stop: test over"),
            "actor {id} did not get Stop:\n{log}"
        );
    }
    let ingest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(h.run_dir().join("ingest.json")).unwrap())
            .unwrap();
    assert_eq!(ingest["decode_errors"], 0);
    assert!(ingest["chunks_used"].as_u64().unwrap() > 10);
}

#[test]
fn a_killed_actor_leaves_the_learner_running_and_a_restarted_one_rejoins() {
    let _serial = serial();
    let mut h = Harness::new(std::path::Path::new(EXE), TINY);
    h.start_learner(false);
    h.start_actor(0);
    h.start_actor(1);
    assert!(
        h.wait_until(WAIT, |h| streaming(h, 0, 0.0) && streaming(h, 1, 0.0)),
        "{:?}",
        h.last_system()
    );

    let killed = h.kill_actor(1);
    assert!(Harness::log_of(&killed).contains("joined the learner"));
    let steps0 = h.system("system/actor_0_env_steps");
    let steps1 = h.system("system/actor_1_env_steps");
    let updates = h
        .last_system()
        .and_then(|m| m["updates"].as_f64())
        .unwrap_or(0.0);
    let version_at_kill = h.system("system/weights_version");
    // The other actor's data keeps arriving and the learner keeps updating.
    assert!(
        h.wait_until(WAIT, |h| streaming(h, 0, steps0 + 200.0)
            && h.last_system()
                .and_then(|m| m["updates"].as_f64())
                .unwrap_or(0.0)
                > updates + 5.0),
        "learner stalled after an actor was killed: {:?}",
        h.last_system()
    );
    assert!(
        Harness::running(h.learner.as_mut().unwrap()),
        "learner died"
    );

    // A restarted actor 1 joins with the latest weights and streams again (a new epoch).
    std::thread::sleep(Duration::from_millis(500));
    let steps1 = h.system("system/actor_1_env_steps").max(steps1);
    h.start_actor(1);
    assert!(
        h.wait_until(WAIT, |h| Harness::log_of(&h.actors[&1])
            .contains("joined the learner")),
        "restarted actor never joined"
    );
    assert!(
        h.wait_until(WAIT, |h| streaming(h, 1, steps1 + 50.0)),
        "{:?}",
        h.last_system()
    );
    let log = Harness::log_of(&h.actors[&1]);
    let joined_at = number_after(&log, "version=").unwrap_or(0) as f64;
    assert!(
        joined_at >= version_at_kill,
        "rejoined with version {joined_at} < {version_at_kill}:\n{log}"
    );
    stop(&h);
    h.wait_all(Duration::from_secs(60));
}

/// The IC3Net baseline through the cluster (docs/design.md "IC3Net through the cluster"): two
/// actors of one env row each share an update's `train.n_envs = 2` episodes. With one actor
/// killed the other, once `cluster.pace_wait_ms` passes without new weights, plays the rest of
/// the batch itself and the learner keeps updating; a restarted actor rejoins and streams.
#[test]
fn ic3net_goes_on_with_one_actor_killed_and_takes_the_restarted_one_back() {
    let _serial = serial();
    let cfg = TINY.replace("[agent]\n", "[agent]\nalgo = \"ic3net\"\n") + "[ic3net]\nhidden = 8\n";
    let cfg = cfg.replace(
        "step_deadline_ms = 200",
        "step_deadline_ms = 200\npace_wait_ms = 300",
    );
    let mut h = Harness::new(std::path::Path::new(EXE), &cfg);
    let updates = |h: &Harness| {
        h.last_system()
            .and_then(|m| m["updates"].as_f64())
            .unwrap_or(0.0)
    };
    h.start_learner(false);
    h.start_actor_with(0, &["--envs", "1"]);
    h.start_actor_with(1, &["--envs", "1"]);
    assert!(
        h.wait_until(WAIT, |h| streaming(h, 0, 0.0)
            && streaming(h, 1, 0.0)
            && updates(h) > 3.0),
        "{:?}",
        h.last_system()
    );
    h.kill_actor(1);
    let (steps0, done) = (h.system("system/actor_0_env_steps"), updates(&h));
    assert!(
        h.wait_until(WAIT, |h| streaming(h, 0, steps0 + 100.0)
            && updates(h) > done + 3.0),
        "the learner stalled with one actor: {:?}",
        h.last_system()
    );
    let steps1 = h.system("system/actor_1_env_steps");
    h.start_actor_with(1, &["--envs", "1"]);
    assert!(
        h.wait_until(WAIT, |h| streaming(h, 1, steps1 + 40.0)),
        "the restarted actor never streamed: {:?}",
        h.last_system()
    );
    stop(&h);
    let (learner_log, actors) = h.wait_all(Duration::from_secs(60));
    let actor0 = &actors[&0];
    let ran_out = actor0
        .lines()
        .find(|l| l.starts_with("actor 0:"))
        .and_then(|l| number_after(l, "times ("))
        .unwrap_or(0);
    assert!(ran_out > 0, "actor 0 never played on alone:\n{actor0}");
    let ingest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(h.run_dir().join("ingest.json")).unwrap())
            .unwrap();
    for k in ["decode_errors", "shape_errors", "future_version"] {
        assert_eq!(ingest[k].as_u64(), Some(0), "{k}: {ingest}\n{learner_log}");
    }
}

/// The ATOC baseline through the cluster (docs/design.md "ATOC through the cluster"): off-policy
/// as CoMix, so with one actor killed the other streams on and the learner keeps updating; the
/// restarted actor rejoins with a new epoch and streams again, and nothing it sent is refused.
#[test]
fn atoc_goes_on_with_one_actor_killed_and_takes_the_restarted_one_back() {
    let _serial = serial();
    let cfg = TINY.replace("[agent]\n", "[agent]\nalgo = \"atoc\"\n")
        + "[atoc]\nthought = 8\ngroup_every = 3\nbatch_size = 4\nchunk_len = 4\n\
           warmup_steps = 100\nratio = 0.05\nattention_batch = 8\n";
    let mut h = Harness::new(std::path::Path::new(EXE), &cfg);
    let updates = |h: &Harness| {
        h.last_system()
            .and_then(|m| m["updates"].as_f64())
            .unwrap_or(0.0)
    };
    h.start_learner(false);
    h.start_actor(0);
    h.start_actor(1);
    assert!(
        h.wait_until(WAIT, |h| streaming(h, 0, 0.0)
            && streaming(h, 1, 0.0)
            && updates(h) > 3.0),
        "{:?}",
        h.last_system()
    );
    h.kill_actor(1);
    let (steps0, done) = (h.system("system/actor_0_env_steps"), updates(&h));
    assert!(
        h.wait_until(WAIT, |h| streaming(h, 0, steps0 + 100.0)
            && updates(h) > done + 3.0),
        "the learner stalled with one actor: {:?}",
        h.last_system()
    );
    let steps1 = h.system("system/actor_1_env_steps");
    h.start_actor(1);
    assert!(
        h.wait_until(WAIT, |h| streaming(h, 1, steps1 + 40.0)),
        "the restarted actor never streamed: {:?}",
        h.last_system()
    );
    stop(&h);
    let (learner_log, _) = h.wait_all(Duration::from_secs(60));
    let ingest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(h.run_dir().join("ingest.json")).unwrap())
            .unwrap();
    for k in ["decode_errors", "shape_errors", "future_version"] {
        assert_eq!(ingest[k].as_u64(), Some(0), "{k}: {ingest}\n{learner_log}");
    }
    assert!(ingest["chunks_used"].as_u64().unwrap() > 0, "{ingest}");
}

#[test]
fn garbage_on_every_topic_is_counted_and_ignored() {
    let _serial = serial();
    let mut h = Harness::new(std::path::Path::new(EXE), TINY);
    h.start_learner(false);
    h.start_actor(0);
    assert!(
        h.wait_until(WAIT, |h| streaming(h, 0, 0.0)),
        "{:?}",
        h.last_system()
    );

    let s = open_session(&h.endpoint);
    let run = RunId::new("e2e").unwrap();
    let garbage: Vec<Vec<u8>> = vec![
        vec![],
        vec![0xff; 7],
        (0..300u32).map(|i| (i * 37 % 256) as u8).collect(),
        // A valid header of the wrong protocol version.
        vec![0xC0, 0x31, 0x09, 0x00, 0x02, 1, 2, 3],
    ];
    // A well-formed chunk that does not fit the run (3 agents instead of 2) and one from an
    // epoch nobody announced.
    let bad_shape = TransitionChunk {
        actor: 0,
        epoch: 1,
        seq: 0,
        policy_version: 1,
        env_slot: 0,
        episode: 0,
        t0: 0,
        n_agents: 3,
        obs_dim: 5,
        n_actions: 5,
        len: 1,
        hidden_len: 1,
        msg_dim: 1,
        obs: vec![0.0; 2 * 3 * 5],
        actions: vec![0; 3],
        rewards: vec![0.0; 3],
        alive: vec![1; 6],
        messages: vec![0.0; 3],
        listen: vec![0; 9],
        heard: vec![0; 9],
        terminated: vec![0],
        truncated: vec![0],
        hidden: vec![0.0; 3],
    };
    let control_garbage = vec![0xC0, 0x31, 0x01, 0x00, 0x06, 0xff, 0xff];
    for _ in 0..3 {
        for g in &garbage {
            for key in [
                keys::transitions(&run, 0),
                keys::episodes(&run, 0),
                keys::weights(&run),
                keys::a2a(&run, 0, 0),
                keys::status(&run),
            ] {
                s.put(key, g.clone()).wait().unwrap();
            }
        }
        s.put(
            keys::transitions(&run, 0),
            proto::encode(&bad_shape).unwrap(),
        )
        .wait()
        .unwrap();
        s.put(keys::control(&run), control_garbage.clone())
            .wait()
            .unwrap();
        std::thread::sleep(Duration::from_millis(200));
    }
    let ok = h.wait_until(WAIT, |h| {
        h.system("system/decode_errors") >= 4.0
            && h.system("system/episode_decode_errors") >= 4.0
            && h.system("system/unknown_epoch") + h.system("system/shape_errors") >= 1.0
    });
    assert!(ok, "garbage not counted: {:?}", h.last_system());
    // Still serving: updates continue after the garbage.
    let updates = h
        .last_system()
        .and_then(|m| m["updates"].as_f64())
        .unwrap_or(0.0);
    assert!(h.wait_until(WAIT, |h| {
        h.last_system()
            .and_then(|m| m["updates"].as_f64())
            .unwrap_or(0.0)
            > updates + 3.0
    }));
    assert!(Harness::running(h.learner.as_mut().unwrap()));
    assert!(Harness::running(h.actors.get_mut(&0).unwrap()));
    let _ = s.close().wait();
    stop(&h);
    let (_, logs) = h.wait_all(Duration::from_secs(60));
    let log = &logs[&0];
    assert!(
        number_after(log, "of another learner), intents late ").is_some(),
        "{log}"
    );
    let rejected = number_after(log, " applied, ").unwrap_or(0);
    assert!(rejected >= 4, "bad weights not counted:\n{log}");
    let intents = &log[log.rfind("intents late ").unwrap()..];
    let intents = &intents[..intents.find(", bad control").unwrap()];
    assert!(
        number_after(intents, " bad ").unwrap_or(0) >= 4,
        "bad intents not counted:\n{log}"
    );
    assert!(
        number_after(log, "bad control ").unwrap_or(0) >= 1,
        "bad control not counted:\n{log}"
    );
    let control = &log[log.rfind("bad control ").unwrap()..];
    assert!(
        number_after(control, " status ").unwrap_or(0) >= 4,
        "bad status messages not counted:\n{log}"
    );
}

/// The test is the learner: it serves weights v1, says one actor is alive and that it is not
/// waiting for data, and counts the env steps that arrive. A paced actor steps its window
/// (`pace_slack · weights_every / replay_ratio` = 1 · 1 / 0.05 = 20 env steps, plus the 2 × 2
/// its open chunks hold) and waits; when the learner reports 20 taken in, it steps 20 more; a
/// status saying the learner waits for data opens the window once more.
#[test]
fn a_paced_actor_keeps_to_its_window_and_goes_on_as_the_learner_takes_data_in() {
    use comix::config::Config;
    use comix::model::Policy;
    use comix_tests::cluster::open_router;
    use proto::Status;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::time::Instant;

    let _serial = serial();
    let text = format!("{TINY}pace_slack = 1.0\npace_wait_ms = 600000\n");
    let mut h = Harness::new(std::path::Path::new(EXE), &text);
    let cfg = Config::from_toml_str(&text, std::path::Path::new("tiny.toml"), &[]).unwrap();
    let run = RunId::new("e2e").unwrap();
    let router = open_router(&h.endpoint);
    let record = Policy::new(&cfg.agent, &cfg.env.info(), 7)
        .to_bytes()
        .unwrap();
    let v1 = proto::encode(&Weights::new(1, 0, 0, record.clone())).unwrap();
    let _queryable = router
        .declare_queryable(keys::weights_latest(&run))
        .callback(move |q| {
            let _ = q.reply(q.key_expr().clone(), v1.clone()).wait();
        })
        .wait()
        .unwrap();
    // Up as learner 0, the epoch of the weights above, as the learner announces itself
    // (learner/src/node.rs): an actor joins only once the run's liveliness answer holds the
    // token of the learner whose weights it took (`Links::claim`, actor/src/node.rs).
    let _up = router
        .liveliness()
        .declare_token(keys::alive(&run, proto::Role::Learner, 0).unwrap())
        .wait()
        .unwrap();
    let received = Arc::new(AtomicU64::new(0));
    let counter = received.clone();
    let _chunks = router
        .declare_subscriber(keys::transitions_all(&run))
        .callback(move |s| {
            if let Ok(c) = proto::decode::<TransitionChunk>(&s.payload().to_bytes()) {
                counter.fetch_add(u64::from(c.len), Ordering::SeqCst);
            }
        })
        .wait()
        .unwrap();
    let status = |waiting: bool, taken_in: u64| {
        let st = Status {
            updates: 0,
            env_steps: taken_in,
            weights_version: 1,
            actors: 1,
            lag_min: 0,
            lag_mean: 0.0,
            lag_max: 0,
            env_steps_per_s: 0.0,
            updates_per_s: 0.0,
            last_return: None,
            chunks_dropped: 0,
            decode_errors: 0,
            waiting_for_data: waiting,
        };
        router
            .put(keys::status(&run), proto::encode(&st).unwrap())
            .wait()
            .unwrap();
    };
    // Wait until arrivals have stopped for `quiet`, then return the count.
    let settle = |quiet: Duration, taken_in: u64| -> u64 {
        let start = Instant::now();
        let mut last = received.load(Ordering::SeqCst);
        let mut since = Instant::now();
        while start.elapsed() < WAIT {
            status(false, taken_in);
            std::thread::sleep(Duration::from_millis(100));
            let now = received.load(Ordering::SeqCst);
            if now != last {
                (last, since) = (now, Instant::now());
            } else if now > 0 && since.elapsed() >= quiet {
                return now;
            }
        }
        panic!("arrivals did not settle within {WAIT:?}: {last} env steps");
    };

    h.start_actor(0);
    // A chunk still open when the actor waits may hold back one step per env slot (2 here).
    let first = settle(Duration::from_secs(2), 0);
    assert!(
        (22..=24).contains(&first),
        "first window: {first} env steps"
    );
    // The learner took in the 20 and made an update.
    let v2 = Weights::new(2, 1, 20, record.clone());
    router
        .put(keys::weights(&run), proto::encode(&v2).unwrap())
        .wait()
        .unwrap();
    let second = settle(Duration::from_secs(2), 20);
    assert!(
        (42..=44).contains(&second),
        "after the learner took in 20: {second} env steps"
    );
    status(true, 20);
    let third = settle(Duration::from_secs(2), 20);
    assert!(
        (66..=68).contains(&third),
        "after a status asking for data: {third} env steps"
    );

    // This test plays the learner, whose weights name epoch 0.
    let stop_bytes = proto::encode(&Control::Stop {
        learner: 0,
        reason: "test over".into(),
    })
    .unwrap();
    for _ in 0..5 {
        router
            .put(keys::control(&run), stop_bytes.clone())
            .wait()
            .unwrap();
        std::thread::sleep(Duration::from_millis(200));
    }
    let (_, logs) = h.wait_all(Duration::from_secs(60));
    let log = &logs[&0];
    assert!(
        number_after(log, "paced ").unwrap_or(0) >= 3,
        "the actor did not report its waits:\n{log}"
    );
    assert_eq!(
        number_after(log, "times ("),
        Some(0),
        "no wait ran out:\n{log}"
    );
    let _ = router.close().wait();
}
