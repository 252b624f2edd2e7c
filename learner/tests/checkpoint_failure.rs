//! A checkpoint that cannot be written (a full disk, here a directory in its place) does not
//! end the run: training goes on to its budget, no temp file is left, and the final one's
//! failure is an error naming the file.

use std::path::Path;
use std::sync::atomic::AtomicBool;

use comix::config::Config;
use learner::local::{LocalOptions, train};

fn tiny() -> Config {
    let text = r#"
name = "ckfail"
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
env_steps = 600
n_envs = 2
log_every = 5
checkpoint_every = 5
[train.replay]
batch_size = 4
chunk_len = 2
capacity = 1000
warmup_steps = 100
ratio = 0.05
[eval]
every_episodes = 0
episodes = 2
"#;
    Config::from_toml_str(text, Path::new("ckfail.toml"), &[]).unwrap()
}

#[test]
fn a_checkpoint_that_cannot_be_written_keeps_the_run_going_and_leaves_no_temp_file() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("ckfail");
    // A non-empty directory where the checkpoint goes: every rename onto it fails.
    let blocker = run_dir.join(learner::checkpoint::CHECKPOINT_FILE);
    std::fs::create_dir_all(blocker.join("keep")).unwrap();
    let opts = LocalOptions {
        run_dir: run_dir.clone(),
        resume: false,
        progress: false,
    };
    let err = train(&tiny(), &opts, &AtomicBool::new(false))
        .expect_err("the final checkpoint cannot be written");
    assert!(
        err.to_string()
            .contains(learner::checkpoint::CHECKPOINT_FILE),
        "the error names the checkpoint: {err}"
    );
    // The run went on past the periodic checkpoints (every 5 updates) to its budget.
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let last_env_steps = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v.get("env_steps").and_then(|x| x.as_u64()))
        .max()
        .unwrap();
    assert!(
        last_env_steps >= 500,
        "training stopped at {last_env_steps} env steps"
    );
    let updates = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v.get("updates").and_then(|x| x.as_u64()))
        .max()
        .unwrap();
    assert!(
        updates >= 10,
        "more than one checkpoint period passed: {updates} updates"
    );
    assert!(
        !run_dir.join("checkpoint.tmp").exists(),
        "no temp file is left behind"
    );
    assert!(blocker.join("keep").exists(), "what was there is untouched");
}
