//! A run directory's life through the binary: the one-command cluster resumes a run where it
//! stopped (`train --actors N --resume DIR`), and a learner started without `--resume` or
//! `--overwrite` on a run that exists refuses instead of replacing its checkpoint. Loopback
//! only, every wait bounded.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A Switch config that trains in seconds; the cluster takes its `--listen` from the test.
const TINY: &str = r#"
name = "tiny"
seed = 4
[env]
kind = "switch"
n_agents = 2
horizon = 20
[agent]
hidden = 16
coord_hidden = 16
mixer_hidden = 8
[train]
env_steps = 800
n_envs = 2
log_every = 5
checkpoint_every = 10
[train.replay]
batch_size = 4
chunk_len = 2
capacity = 1000
warmup_steps = 100
ratio = 0.05
[eval]
every_episodes = 0
episodes = 4
"#;

/// `comix ARGS` in `dir`, killed after `limit`.
fn comix_bounded(dir: &Path, args: &[&str], limit: Duration) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_comix"))
        .args(args)
        .current_dir(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run comix");
    let start = Instant::now();
    while child.try_wait().expect("wait").is_none() {
        if start.elapsed() > limit {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    child.wait_with_output().expect("output")
}

/// The output of a spawned `child` once it exits; killed, and the test failed, if it runs
/// past `limit` (`what` names it).
fn output_within(mut child: std::process::Child, limit: Duration, what: &str) -> Output {
    let start = Instant::now();
    while child.try_wait().expect("wait").is_none() {
        if start.elapsed() > limit {
            let _ = child.kill();
            let out = child.wait_with_output().expect("output");
            panic!(
                "{what} still ran after {limit:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    child.wait_with_output().expect("output")
}

/// A loopback endpoint with a port nobody holds now.
fn free_endpoint() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    format!("tcp/127.0.0.1:{}", l.local_addr().unwrap().port())
}

/// The env steps of the learner's closing line, `…: learner done: N env steps, …`.
fn env_steps_done(stdout: &str) -> u64 {
    let line = stdout
        .lines()
        .find(|l| l.contains("learner done:"))
        .unwrap_or_else(|| panic!("no closing line in {stdout}"));
    let after = line.split("learner done: ").nth(1).unwrap();
    after.split(' ').next().unwrap().parse().unwrap()
}

#[test]
fn the_cluster_resumes_a_run_and_a_fresh_learner_refuses_to_replace_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("tiny.toml"), TINY).unwrap();
    let limit = Duration::from_secs(180);
    let ep = free_endpoint();
    let first = comix_bounded(
        d,
        &[
            "train",
            "--actors",
            "1",
            "--config",
            "tiny.toml",
            "--listen",
            &ep,
            "--quiet",
        ],
        limit,
    );
    let (out, err) = (
        String::from_utf8_lossy(&first.stdout),
        String::from_utf8_lossy(&first.stderr),
    );
    assert!(first.status.success(), "first run: {out}\n{err}");
    let steps_first = env_steps_done(&out);
    assert!(steps_first >= 800, "{out}");
    let metrics = d.join("runs/tiny/metrics.jsonl");
    let records_first = std::fs::read_to_string(&metrics).unwrap().lines().count();

    // A learner on the same run without --resume or --overwrite: a clear refusal, nothing
    // touched.
    let refused = comix_bounded(
        d,
        &[
            "learner",
            "--config",
            "tiny.toml",
            "--listen",
            &free_endpoint(),
            "--quiet",
        ],
        limit,
    );
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(
        err.contains("already holds a run") && err.contains("--resume"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(&metrics).unwrap().lines().count(),
        records_first
    );

    // Evaluating zero episodes is a mistake, not a success.
    let none = comix_bounded(
        d,
        &["eval", "--checkpoint", "runs/tiny", "--episodes", "0"],
        limit,
    );
    assert!(!none.status.success());
    assert!(String::from_utf8_lossy(&none.stderr).contains("--episodes 0"));

    // The cluster resumed with a larger budget goes on from the checkpoint: the learner says
    // so, the env steps continue past the first run's, and the first run's records are kept.
    let ep = free_endpoint();
    let second = comix_bounded(
        d,
        &[
            "train",
            "--actors",
            "1",
            "--resume",
            "runs/tiny",
            "--set",
            "train.env_steps=1600",
            "--listen",
            &ep,
            "--quiet",
        ],
        limit,
    );
    let (out, err) = (
        String::from_utf8_lossy(&second.stdout),
        String::from_utf8_lossy(&second.stderr),
    );
    assert!(second.status.success(), "resumed run: {out}\n{err}");
    assert!(err.contains("resumed from checkpoint"), "{err}");
    assert!(env_steps_done(&out) >= 1600, "{out}");
    let records = std::fs::read_to_string(&metrics).unwrap();
    assert!(records.lines().count() > records_first);
    let first_steps: Vec<u64> = records
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).ok()?;
            v["env_steps"].as_u64()
        })
        .collect();
    assert!(
        first_steps.iter().any(|&s| s < steps_first)
            && first_steps.iter().any(|&s| s > steps_first),
        "records from both parts of the run: {first_steps:?}"
    );
}

#[test]
fn an_actor_refuses_bad_env_counts_and_fails_when_no_learner_answers() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("tiny.toml"), TINY).unwrap();
    let limit = Duration::from_secs(60);
    for envs in ["0", "100000000"] {
        let o = comix_bounded(
            d,
            &[
                "actor",
                "--config",
                "tiny.toml",
                "--envs",
                envs,
                "--learner",
                &free_endpoint(),
                "--join-timeout",
                "1",
            ],
            limit,
        );
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "--envs {envs}: {err}");
        assert!(
            err.contains(&format!("--envs {envs}")) && !err.contains("panicked"),
            "{err}"
        );
    }
    // Nobody listens at the endpoint: after --join-timeout the actor exits with an error (so
    // a supervisor's restart-on-failure brings it back).
    let start = Instant::now();
    let o = comix_bounded(
        d,
        &[
            "actor",
            "--config",
            "tiny.toml",
            "--learner",
            &free_endpoint(),
            "--join-timeout",
            "1",
        ],
        limit,
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        start.elapsed() < Duration::from_secs(30),
        "it gave up on its own: {err}"
    );
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("no learner answered within --join-timeout 1 s"),
        "{err}"
    );
}

#[test]
fn a_second_learner_on_a_running_run_fails_and_a_killed_learner_leaves_no_lock_behind() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("tiny.toml"), TINY).unwrap();
    let learner = |extra: &[&str]| {
        let mut args = vec!["learner", "--config", "tiny.toml", "--quiet"];
        args.extend_from_slice(extra);
        let listen = free_endpoint();
        Command::new(env!("CARGO_BIN_EXE_comix"))
            .args(&args)
            .args(["--listen", &listen])
            .current_dir(d)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("run comix learner")
    };
    // The first learner waits for actors that never come, holding the run.
    let mut first = learner(&[]);
    let config = d.join("runs/tiny/config.toml");
    let start = Instant::now();
    while !config.exists() {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the first learner never started"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // A second one, even with --overwrite, fails at once and clears nothing.
    let second = comix_bounded(
        d,
        &[
            "learner",
            "--config",
            "tiny.toml",
            "--overwrite",
            "--listen",
            &free_endpoint(),
            "--quiet",
        ],
        Duration::from_secs(60),
    );
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success(), "{err}");
    assert!(
        err.contains("another process is running this run")
            && err.contains(&first.id().to_string()),
        "{err}"
    );
    assert!(config.exists(), "the running run's config was kept");
    // So does a one-process trainer on the same run.
    let local = comix_bounded(
        d,
        &[
            "train",
            "--local",
            "--config",
            "tiny.toml",
            "--overwrite",
            "--quiet",
        ],
        Duration::from_secs(60),
    );
    assert!(!local.status.success());
    assert!(String::from_utf8_lossy(&local.stderr).contains("another process is running this run"));
    // SIGKILL releases the lock with the process: the next learner starts (and waits for
    // actors until this test stops it).
    first.kill().unwrap();
    first.wait().unwrap();
    let mut next = learner(&["--overwrite"]);
    std::thread::sleep(Duration::from_secs(3));
    let still_running = next.try_wait().unwrap().is_none();
    let _ = next.kill();
    let out = next.wait_with_output().unwrap();
    assert!(
        still_running,
        "the learner after a killed one exited: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Whether process `pid` is gone (or a zombie nobody has reaped yet).
fn gone(pid: &str) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat
            .rsplit(')')
            .next()
            .is_some_and(|rest| rest.trim_start().starts_with('Z')),
    }
}

#[test]
fn the_clusters_children_stop_cleanly_when_the_launcher_is_killed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("tiny.toml"), TINY).unwrap();
    let mut launcher = Command::new(env!("CARGO_BIN_EXE_comix"))
        .args([
            "train",
            "--actors",
            "1",
            "--config",
            "tiny.toml",
            "--quiet",
            "--listen",
            &free_endpoint(),
            "--set",
            "train.env_steps=100000000",
        ])
        .current_dir(d)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("run the cluster");
    // The learner writes its pid into the run's lock; wait until it trains.
    let run = d.join("runs/tiny");
    let start = Instant::now();
    let learner_pid = loop {
        let pid = std::fs::read_to_string(run.join("lock")).unwrap_or_default();
        let metrics = std::fs::metadata(run.join("metrics.jsonl")).map_or(0, |m| m.len());
        if !pid.trim().is_empty() && metrics > 0 {
            break pid.trim().to_string();
        }
        assert!(
            start.elapsed() < Duration::from_secs(90),
            "the cluster never trained"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(!run.join("summary.json").exists());
    launcher.kill().unwrap();
    launcher.wait().unwrap();
    let start = Instant::now();
    while !gone(&learner_pid) {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the learner (pid {learner_pid}) outlived its launcher"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // `summary.json` is written only by a run's end, after its last checkpoint.
    let summary = std::fs::read_to_string(run.join("summary.json"))
        .expect("the learner stopped cleanly, through its end of run");
    assert!(summary.contains("\"interrupted\": true"), "{summary}");
    assert!(run.join("checkpoint.bin").exists());
}

/// The actor's closing line in `actor-K.log`: (weights version, applied, rejected).
fn actor_weights(log: &str) -> (u64, u64, u64) {
    let line = log
        .lines()
        .find(|l| l.starts_with("actor ") && l.contains(" env steps, "))
        .unwrap_or_else(|| panic!("no closing line in {log}"));
    let after = line.split("weights v").nth(1).unwrap();
    let version = after.split(' ').next().unwrap().parse().unwrap();
    let inside = after.split('(').nth(1).unwrap();
    let applied = inside.split(' ').next().unwrap().parse().unwrap();
    let rejected = inside
        .split(", ")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap();
    (version, applied, rejected.parse().unwrap())
}

/// The number just before `label` in an actor's closing line (`… 5 of another learner …`).
fn count_before(line: &str, label: &str) -> u64 {
    let before = line
        .split(label)
        .next()
        .filter(|b| b.len() < line.len())
        .unwrap_or_else(|| panic!("no {label:?} in {line}"));
    before
        .trim_end()
        .rsplit(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

#[test]
fn a_stranger_can_neither_take_the_actor_over_with_replayed_weights_nor_feed_the_learner_episodes()
{
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("tiny.toml"), TINY).unwrap();
    let ep = free_endpoint();
    // Learner and actor without secrets (a bus on loopback may run open): what the messages
    // themselves must withstand when the access-control list is not there to stop a forger.
    let long = "train.env_steps=100000000";
    let mut launcher = Command::new(env!("CARGO_BIN_EXE_comix"))
        .args([
            "learner",
            "--config",
            "tiny.toml",
            "--quiet",
            "--listen",
            &ep,
            "--set",
            long,
        ])
        .current_dir(d)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("run the learner");
    let actor_out = std::fs::File::create(d.join("actor-0.out")).unwrap();
    let mut actor = Command::new(env!("CARGO_BIN_EXE_comix"))
        .args([
            "actor",
            "--config",
            "tiny.toml",
            "--learner",
            &ep,
            "--id",
            "0",
            "--set",
            long,
        ])
        .current_dir(d)
        .stdout(actor_out)
        .stderr(Stdio::null())
        .spawn()
        .expect("run the actor");
    let run = d.join("runs/tiny");
    let start = Instant::now();
    while std::fs::metadata(run.join("metrics.jsonl")).map_or(0, |m| m.len()) == 0 {
        assert!(
            start.elapsed() < Duration::from_secs(90),
            "the cluster never trained"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // A second process asking to be actor 0 is refused (after waiting out a predecessor).
    let twin = Command::new(env!("CARGO_BIN_EXE_comix"))
        .args([
            "actor",
            "--config",
            "tiny.toml",
            "--learner",
            &ep,
            "--id",
            "0",
            "--join-timeout",
            "30",
            "--set",
            long,
        ])
        .current_dir(d)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run a second actor 0");
    // A stranger on the bus captures the latest weights and re-publishes them as version 2^62.
    let stranger = bus::Session::open(&proto::bus::SessionSettings::member(&ep)).unwrap();
    let id = proto::keys::RunId::new("tiny".to_string()).unwrap();
    let captured: proto::Weights = stranger
        .fetch_latest(proto::keys::weights_latest(&id), Duration::from_secs(10))
        .expect("the learner answers");
    // With the learner's own epoch: the version bound is what refuses it.
    let forged = proto::Weights::new(1 << 62, captured.updates, 0, captured.record.clone())
        .by(captured.learner);
    let out = stranger
        .sender::<proto::Weights>(proto::keys::weights(&id), bus::Qos::RELIABLE)
        .unwrap();
    for _ in 0..5 {
        out.put(&forged).unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    // A record one version ahead, as another learner of the run would have published it, and
    // that learner's stop: neither is the learner the actor joined.
    let other = captured.learner ^ 1;
    let replayed = proto::Weights::new(
        captured.version + 1,
        captured.updates,
        0,
        captured.record.clone(),
    )
    .by(other);
    let control = stranger
        .sender::<proto::Control>(proto::keys::control(&id), bus::Qos::RELIABLE)
        .unwrap();
    for _ in 0..5 {
        out.put(&replayed).unwrap();
        control
            .put(&proto::Control::Stop {
                learner: other,
                reason: "replayed".into(),
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    // 10 000 junk frames on the learner's transitions topic, as fast as they go out.
    let junk = stranger
        .sender::<proto::Control>(proto::keys::transitions(&id, 0), bus::Qos::RELIABLE)
        .unwrap();
    for _ in 0..10_000 {
        junk.put(&proto::Control::Pause { learner: other }).unwrap();
    }
    // And 1 000 episode summaries of a made-up actor epoch under actor 0's key.
    let episodes = stranger
        .sender::<proto::EpisodeStats>(proto::keys::episodes(&id, 0), bus::Qos::RELIABLE)
        .unwrap();
    for k in 0..1000 {
        episodes
            .put(&proto::EpisodeStats {
                actor: 0,
                epoch: 42,
                policy_version: 1,
                env_slot: 0,
                episode: k,
                length: 20,
                team_return: 99.0,
                agent_returns: vec![49.5, 49.5],
                success: Some(true),
                captures: None,
                listened_pairs: 0,
                alive_pairs: 0,
                intents_late: 0,
                intents_missing: 0,
            })
            .unwrap();
    }
    // Training goes on for a while, then a clean stop.
    let metrics_len = || std::fs::metadata(run.join("metrics.jsonl")).map_or(0, |m| m.len());
    let before = metrics_len();
    std::thread::sleep(Duration::from_secs(2));
    let start = Instant::now();
    while metrics_len() == before {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the learner stopped writing metrics after the stranger's messages"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let twin = output_within(twin, Duration::from_secs(60), "the second actor 0");
    let said = String::from_utf8_lossy(&twin.stderr);
    assert!(
        !twin.status.success() && said.contains("actor 0 is already in the run"),
        "a second actor 0 was let in: {:?} {said}",
        twin.status
    );
    // SAFETY: kill(2) on the child we spawned and have not reaped.
    unsafe {
        libc::kill(launcher.id() as libc::pid_t, libc::SIGINT);
    }
    let start = Instant::now();
    while launcher.try_wait().unwrap().is_none() || actor.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(60) {
            let _ = launcher.kill();
            let _ = actor.kill();
            panic!("the learner and its actor did not stop");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let log = std::fs::read_to_string(d.join("actor-0.out")).unwrap();
    let (version, applied, rejected) = actor_weights(&log);
    assert!(
        rejected >= 5,
        "the forged broadcasts were refused: {rejected}"
    );
    assert!(
        version < 1 << 40,
        "the actor kept the learner's versions: v{version}"
    );
    assert!(applied > 1, "and went on applying them: {applied}");
    let closing = log.lines().find(|l| l.starts_with("actor 0:")).unwrap();
    assert!(
        count_before(closing, "of another learner)") >= 5,
        "another learner's weights were taken: {closing}"
    );
    assert!(
        count_before(closing, "control of another learner") >= 5
            && !closing.contains("stop: replayed"),
        "another learner's stop was obeyed: {closing}"
    );
    let ingest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("ingest.json")).unwrap()).unwrap();
    assert_eq!(ingest["episodes_unknown"], 1000, "{ingest}");
    assert!(ingest["control_foreign"].as_u64().unwrap() >= 5, "{ingest}");
    let junk_seen =
        ingest["decode_errors"].as_u64().unwrap() + ingest["arrivals_dropped"].as_u64().unwrap();
    assert!(
        junk_seen >= 10_000,
        "every junk frame was counted, as bad or as dropped: {ingest}"
    );
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let forged_episodes = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|r| r["kind"] == "episode" && r["charts/team_return"] == 99.0)
        .count();
    assert_eq!(forged_episodes, 0, "no forged episode reached the metrics");
}

#[test]
fn the_local_cluster_keeps_strangers_out_and_an_actors_credentials_cannot_stop_or_take_it_over() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("tiny.toml"), TINY).unwrap();
    let ep = free_endpoint();
    let mut launcher = Command::new(env!("CARGO_BIN_EXE_comix"))
        .args([
            "train",
            "--actors",
            "1",
            "--config",
            "tiny.toml",
            "--quiet",
            "--listen",
            &ep,
            "--set",
            "train.env_steps=100000000",
        ])
        .current_dir(d)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("run the cluster");
    let run = d.join("runs/tiny");
    let metrics_len = || std::fs::metadata(run.join("metrics.jsonl")).map_or(0, |m| m.len());
    let start = Instant::now();
    while metrics_len() == 0 {
        assert!(
            start.elapsed() < Duration::from_secs(90),
            "the cluster never trained"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let member = proto::bus::SessionSettings::member(&ep);
    // A stranger cannot join the bus at all.
    assert!(
        bus::Session::open_bounded(&member, Duration::from_secs(3)).is_err(),
        "a client without the run's secrets joined"
    );
    // An insider with the run's own secrets: the viewer may fetch the weights, actor 0's
    // credentials may not publish weights or a stop.
    let secrets = bus::Secrets::open(&run.join("secrets")).unwrap();
    let id = proto::keys::RunId::new("tiny".to_string()).unwrap();
    let viewer = bus::Session::open_bounded(
        &member
            .clone()
            .with_security(secrets.client("viewer", false).unwrap()),
        Duration::from_secs(10),
    )
    .expect("the viewer joins");
    let captured: proto::Weights = viewer
        .fetch_latest(proto::keys::weights_latest(&id), Duration::from_secs(10))
        .expect("the learner answers the viewer");
    let insider = bus::Session::open_bounded(
        &member.with_security(secrets.client("actor-0", false).unwrap()),
        Duration::from_secs(10),
    )
    .expect("actor 0's credentials join");
    // With the learner's own epoch: only the access-control list can refuse these.
    let forged = proto::Weights::new(1 << 30, captured.updates, 0, captured.record.clone())
        .by(captured.learner);
    let weights = insider
        .sender::<proto::Weights>(proto::keys::weights(&id), bus::Qos::RELIABLE)
        .unwrap();
    let control = insider
        .sender::<proto::Control>(proto::keys::control(&id), bus::Qos::RELIABLE)
        .unwrap();
    for _ in 0..5 {
        weights.put(&forged).unwrap();
        control
            .put(&proto::Control::Stop {
                learner: captured.learner,
                reason: "insider".into(),
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    // The run goes on: the launcher is up and the learner keeps writing metrics.
    let before = metrics_len();
    let start = Instant::now();
    while metrics_len() == before {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "training stopped after the insider's stop"
        );
        assert!(
            launcher.try_wait().unwrap().is_none(),
            "the cluster ended on a stop only the learner may send"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // SAFETY: kill(2) on the child we spawned and have not reaped.
    unsafe {
        libc::kill(launcher.id() as libc::pid_t, libc::SIGINT);
    }
    let start = Instant::now();
    while launcher.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(60) {
            let _ = launcher.kill();
            panic!("the cluster did not stop");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let log = std::fs::read_to_string(run.join("actor-0.log")).unwrap();
    let (version, applied, rejected) = actor_weights(&log);
    assert_eq!(rejected, 0, "the forged weights never reached the actor");
    assert!(
        version < 1 << 30 && applied > 1,
        "the actor applied the learner's weights only: v{version}, {applied} applied"
    );
}

/// The env steps and updates of `runs/<name>/summary.json`.
fn summary_counts(run: &Path) -> (u64, u64) {
    let text = std::fs::read_to_string(run.join("summary.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    (
        v["env_steps"].as_u64().unwrap(),
        v["updates"].as_u64().unwrap(),
    )
}

/// A baseline run (`agent.algo`, with its own section appended) trained for 400 env steps,
/// then resumed with twice the budget: it says so and counts on from its checkpoint; a cut
/// checkpoint is then refused with the file named, and the run is left as it was.
fn a_baseline_run_resumes(algo: &str, section: &str) {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let name = format!("tiny-{algo}");
    let cfg = TINY
        .replace("name = \"tiny\"", &format!("name = \"{name}\""))
        .replace("[agent]\n", &format!("[agent]\nalgo = \"{algo}\"\n"))
        + section;
    std::fs::write(d.join("tiny.toml"), cfg).unwrap();
    let limit = Duration::from_secs(120);
    let args = |extra: &[&str]| -> Vec<String> {
        ["train", "--local", "--quiet"]
            .iter()
            .chain(extra)
            .map(|s| s.to_string())
            .collect()
    };
    let run_arg = format!("runs/{name}");
    let bounded = |a: Vec<String>| {
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        comix_bounded(d, &a, limit)
    };
    let first = bounded(args(&[
        "--config",
        "tiny.toml",
        "--set",
        "train.env_steps=400",
    ]));
    let err = String::from_utf8_lossy(&first.stderr);
    assert!(first.status.success(), "{algo}: {err}");
    let run = d.join(&run_arg);
    assert!(run.join("checkpoint.bin").exists(), "{algo}");
    let (steps_first, updates_first) = summary_counts(&run);
    assert!(steps_first >= 400 && updates_first > 0, "{algo}");
    let records_first = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .count();

    let second = bounded(args(&[
        "--resume",
        &run_arg,
        "--set",
        "train.env_steps=800",
    ]));
    let (out, err) = (
        String::from_utf8_lossy(&second.stdout),
        String::from_utf8_lossy(&second.stderr),
    );
    assert!(second.status.success(), "{algo}: {out}\n{err}");
    assert!(err.contains("resumed from checkpoint"), "{algo}: {err}");
    let (steps, updates) = summary_counts(&run);
    assert!(
        steps >= 800 && steps > steps_first,
        "{algo}: {steps} after {steps_first}"
    );
    assert!(
        updates > updates_first,
        "{algo}: {updates} after {updates_first}"
    );
    let records = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert!(records.lines().count() > records_first, "{algo}");

    let ck = run.join("checkpoint.bin");
    let bytes = std::fs::read(&ck).unwrap();
    std::fs::write(&ck, &bytes[..bytes.len() / 2]).unwrap();
    let third = bounded(args(&["--resume", &run_arg]));
    let err = String::from_utf8_lossy(&third.stderr);
    assert!(!third.status.success(), "{algo}");
    assert!(err.contains("checkpoint.bin"), "{algo}: {err}");
    assert_eq!(summary_counts(&run), (steps, updates), "{algo}");
}

#[test]
fn an_ic3net_run_resumes_from_its_checkpoint_with_a_larger_budget() {
    a_baseline_run_resumes("ic3net", "[ic3net]\nhidden = 8\n");
}

#[test]
fn an_atoc_run_resumes_from_its_checkpoint_with_a_larger_budget() {
    a_baseline_run_resumes(
        "atoc",
        "[atoc]\nthought = 8\nwarmup_steps = 100\nbatch_size = 4\nchunk_len = 4\nratio = 0.1\n",
    );
}

/// IC3Net through the cluster (docs/design.md "IC3Net through the cluster"): two actors share
/// the update's `train.n_envs` episodes, their agents' messages over the bus; every batch the
/// learner takes is of the version it published last, every update publishes a new version
/// that both actors act with, and the run ends with its final evaluation.
#[test]
fn ic3net_trains_through_the_cluster_on_policy() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg = TINY
        .replace("name = \"tiny\"", "name = \"tiny-ic3-cluster\"")
        .replace("[agent]\n", "[agent]\nalgo = \"ic3net\"\n")
        + "[ic3net]\nhidden = 8\n";
    std::fs::write(d.join("tiny.toml"), &cfg).unwrap();
    let ep = free_endpoint();
    let run = comix_bounded(
        d,
        &[
            "train",
            "--actors",
            "2",
            "--config",
            "tiny.toml",
            "--listen",
            &ep,
            "--quiet",
        ],
        Duration::from_secs(180),
    );
    let (out, err) = (
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr),
    );
    assert!(run.status.success(), "{out}\n{err}");
    assert!(env_steps_done(&out) >= 800, "{out}");
    let run_dir = d.join("runs/tiny-ic3-cluster");
    let (steps, updates) = summary_counts(&run_dir);
    // Each update is two whole episodes of ≤ 20 steps: at least 20 updates for 800 steps.
    assert!(
        steps >= 800 && updates >= 20,
        "{steps} env steps, {updates} updates"
    );
    let ingest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("ingest.json")).unwrap())
            .unwrap();
    let used = ingest["chunks_used"].as_u64().unwrap();
    assert!(
        used >= 2 * updates,
        "two batches (one per actor) an update: {ingest}"
    );
    for k in [
        "decode_errors",
        "shape_errors",
        "unknown_epoch",
        "future_version",
    ] {
        assert_eq!(ingest[k].as_u64(), Some(0), "{k}: {ingest}");
    }
    // Every update's episodes reach the learner; the reports of the batches behind its last
    // update may still be in flight when the run ends (one of them was, once, in CI).
    assert!(
        ingest["episodes_received"].as_u64().unwrap() >= 2 * (updates - 1),
        "{ingest}"
    );
    for k in 0..2 {
        let log = std::fs::read_to_string(run_dir.join(format!("actor-{k}.log"))).unwrap();
        let (_, applied, rejected) = actor_weights(&log);
        assert!(applied + 5 >= updates && rejected == 0, "actor {k}: {log}");
    }
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    assert!(
        metrics.contains("ic3net/talk_rate") && metrics.contains("\"eval\""),
        "{metrics}"
    );
    assert!(out.contains("final policy"), "{out}");
    // `--resume` continues the cluster run from its checkpoint with a larger budget.
    let resumed = comix_bounded(
        d,
        &[
            "train",
            "--actors",
            "2",
            "--resume",
            "runs/tiny-ic3-cluster",
            "--listen",
            &ep,
            "--quiet",
            "--set",
            "train.env_steps=1200",
        ],
        Duration::from_secs(120),
    );
    let err = String::from_utf8_lossy(&resumed.stderr);
    assert!(resumed.status.success(), "{err}");
    assert!(err.contains("resumed from checkpoint"), "{err}");
    let (steps_resumed, updates_resumed) = summary_counts(&run_dir);
    assert!(
        steps_resumed >= 1200 && updates_resumed > updates,
        "{steps_resumed} env steps, {updates_resumed} updates after {updates}"
    );
    // `--overwrite` starts the run over (the learner replaces the checkpoint it finds).
    let again = comix_bounded(
        d,
        &[
            "train",
            "--actors",
            "2",
            "--config",
            "tiny.toml",
            "--listen",
            &ep,
            "--quiet",
            "--overwrite",
            "--set",
            "train.env_steps=200",
        ],
        Duration::from_secs(120),
    );
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success(), "{err}");
    let (steps, _) = summary_counts(&run_dir);
    assert!(
        (200..800).contains(&steps),
        "a new run of 200 env steps: {steps}"
    );
}

/// ATOC through the cluster from the launcher (docs/design.md "ATOC through the cluster"): the
/// actor's agents announce thoughts, attention and cells over the bus, chunks with their groups
/// and the episodes' labelled thoughts go to the learner, which updates off-policy and publishes
/// weights the actor applies; every chunk fits, the attention unit is trained, the run ends with
/// its final evaluation and `--resume` continues it. One actor: a run this short ends before a
/// second one has joined on a fast build; two actors, one killed and restarted, are
/// tests/tests/cluster.rs's.
#[test]
fn atoc_trains_through_the_cluster_with_its_groups_and_labels() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg = TINY
        .replace("name = \"tiny\"", "name = \"tiny-atoc-cluster\"")
        .replace("[agent]\n", "[agent]\nalgo = \"atoc\"\n")
        + "[atoc]\nthought = 8\ngroup_every = 3\nthreshold = 0.0\nbatch_size = 4\n\
           chunk_len = 4\nwarmup_steps = 100\nratio = 0.05\nattention_batch = 8\n";
    std::fs::write(d.join("tiny.toml"), &cfg).unwrap();
    let ep = free_endpoint();
    let run = comix_bounded(
        d,
        &[
            "train",
            "--actors",
            "1",
            "--config",
            "tiny.toml",
            "--listen",
            &ep,
            "--quiet",
        ],
        Duration::from_secs(180),
    );
    let (out, err) = (
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr),
    );
    assert!(run.status.success(), "{out}\n{err}");
    let run_dir = d.join("runs/tiny-atoc-cluster");
    let (steps, updates) = summary_counts(&run_dir);
    // 0.05 updates per env step after 100: about 35 for 800 steps.
    assert!(
        steps >= 800 && updates >= 20,
        "{steps} env steps, {updates} updates"
    );
    let ingest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("ingest.json")).unwrap())
            .unwrap();
    // Chunks of ≤ 4 steps: at least 200 of them for 800 env steps.
    assert!(ingest["chunks_used"].as_u64().unwrap() >= 200, "{ingest}");
    for k in [
        "decode_errors",
        "shape_errors",
        "unknown_epoch",
        "future_version",
    ] {
        assert_eq!(ingest[k].as_u64(), Some(0), "{k}: {ingest}");
    }
    let log = std::fs::read_to_string(run_dir.join("actor-0.log")).unwrap();
    let (_, applied, rejected) = actor_weights(&log);
    assert!(applied >= 1 && rejected == 0, "{log}");
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    assert!(
        metrics.contains("losses/attention_bce") && metrics.contains("\"eval\""),
        "{metrics}"
    );
    // Threshold 0: every alive agent initiates at every decision, so the episodes' agents
    // listened to each other (pairs in a common group, as the actors counted them).
    let listened = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "episode")
        .filter_map(|v| v["coord/episode_rate"].as_f64())
        .collect::<Vec<_>>();
    assert!(
        !listened.is_empty() && listened.iter().all(|&r| r > 0.5),
        "{listened:?}"
    );
    assert!(out.contains("final policy"), "{out}");
    let resumed = comix_bounded(
        d,
        &[
            "train",
            "--actors",
            "1",
            "--resume",
            "runs/tiny-atoc-cluster",
            "--listen",
            &ep,
            "--quiet",
            "--set",
            "train.env_steps=1200",
        ],
        Duration::from_secs(120),
    );
    let err = String::from_utf8_lossy(&resumed.stderr);
    assert!(resumed.status.success(), "{err}");
    assert!(err.contains("resumed from checkpoint"), "{err}");
    let (steps_resumed, updates_resumed) = summary_counts(&run_dir);
    assert!(
        steps_resumed >= 1200 && updates_resumed > updates,
        "{steps_resumed} env steps, {updates_resumed} updates after {updates}"
    );
}
