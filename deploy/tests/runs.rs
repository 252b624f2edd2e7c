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
