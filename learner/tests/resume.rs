//! Checkpoint and resume through the single-process trainer, on a tiny config.

use std::path::Path;
use std::sync::atomic::AtomicBool;

use comix::config::Config;
use learner::checkpoint::Checkpoint;
use learner::local::{LocalOptions, train};

fn tiny(budget: u64) -> Config {
    let text = format!(
        r#"
name = "resume"
seed = 3
[env]
kind = "switch"
n_agents = 2
horizon = 20
[agent]
hidden = 16
coord_hidden = 16
mixer_hidden = 8
[train]
env_steps = {budget}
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
episodes = 2
"#
    );
    Config::from_toml_str(&text, Path::new("tiny.toml"), &[]).expect("tiny config")
}

#[test]
fn training_resumes_where_it_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("resume");
    let stop = AtomicBool::new(false);
    let first = train(
        &tiny(600),
        &LocalOptions {
            run_dir: run_dir.clone(),
            resume: false,
            progress: false,
        },
        &stop,
    )
    .unwrap();
    assert!(!first.interrupted);
    assert!(first.updates > 10, "{first:?}");
    let ck = Checkpoint::load(&run_dir).unwrap();
    assert_eq!(ck.trainer.updates, first.updates);
    assert_eq!(ck.trainer.env_steps, first.env_steps);
    let policy_before = ck.policy.clone();

    // Resume with a larger budget: counters continue from the checkpoint, weights move on.
    let second = train(
        &tiny(1400),
        &LocalOptions {
            run_dir: run_dir.clone(),
            resume: true,
            progress: false,
        },
        &stop,
    )
    .unwrap();
    assert!(second.env_steps >= 1400 && second.env_steps > first.env_steps);
    assert!(second.updates > first.updates, "{second:?} vs {first:?}");
    let ck2 = Checkpoint::load(&run_dir).unwrap();
    assert_eq!(ck2.trainer.resumes, 1);
    assert_ne!(
        ck2.policy, policy_before,
        "weights did not change after resuming"
    );
    // The metrics file was continued, not replaced.
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    assert!(metrics.lines().any(|l| l.contains("\"kind\":\"train\"")));

    // A corrupted checkpoint is refused with an error naming the file.
    let path = run_dir.join("checkpoint.bin");
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&path, &bytes).unwrap();
    let err = train(
        &tiny(2000),
        &LocalOptions {
            run_dir,
            resume: true,
            progress: false,
        },
        &stop,
    )
    .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("checkpoint.bin") && msg.contains("checksum"),
        "{msg}"
    );
}

#[test]
fn the_best_evaluated_policy_is_kept_and_reproduces_its_score() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("best");
    let mut cfg = tiny(1500);
    cfg.eval.every_episodes = 10;
    cfg.eval.episodes = 3;
    let stop = AtomicBool::new(false);
    let opts = LocalOptions {
        run_dir: run_dir.clone(),
        resume: false,
        progress: false,
    };
    train(&cfg, &opts, &stop).unwrap();

    // Every evaluation of the run, from its metrics.
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let evals: Vec<f64> = metrics
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|r| r["kind"] == "eval")
        .map(|r| r["eval/team_return"].as_f64().unwrap())
        .collect();
    assert!(evals.len() >= 3, "{evals:?}");
    let best = evals.iter().copied().fold(f64::MIN, f64::max);

    let best_dir = run_dir.join(learner::record::BEST_DIR);
    let record: learner::record::BestRecord =
        serde_json::from_str(&std::fs::read_to_string(best_dir.join("best.json")).unwrap())
            .unwrap();
    assert_eq!(record.eval.mean_team_return, best, "{evals:?}");

    // The kept policy, evaluated again on the same seed, scores exactly that (greedy).
    let best_cfg = Config::from_toml_str(
        &std::fs::read_to_string(best_dir.join("config.toml")).unwrap(),
        &best_dir.join("config.toml"),
        &[],
    )
    .unwrap();
    let info = best_cfg.env.info();
    let bytes = learner::checkpoint::load_policy(&best_dir).unwrap();
    let policy = comix::model::Policy::from_bytes(&best_cfg.agent, &info, &bytes).unwrap();
    let again = learner::eval::evaluate(
        &best_cfg,
        &policy,
        cfg.eval.episodes,
        learner::core::eval_seed(&cfg),
        None,
    )
    .unwrap();
    assert_eq!(again.mean_team_return, best);
}

#[test]
fn with_keep_policies_every_evaluation_is_kept_and_reproduces_its_score() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("evals");
    let mut cfg = tiny(1500);
    cfg.eval.every_episodes = 10;
    cfg.eval.episodes = 3;
    cfg.eval.keep_policies = true;
    let stop = AtomicBool::new(false);
    let opts = LocalOptions {
        run_dir: run_dir.clone(),
        resume: false,
        progress: false,
    };
    train(&cfg, &opts, &stop).unwrap();

    // Every evaluation of the run, from its metrics: (env steps, team return).
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let evals: Vec<(u64, f64)> = metrics
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|r| r["kind"] == "eval")
        .map(|r| {
            (
                r["env_steps"].as_u64().unwrap(),
                r["eval/team_return"].as_f64().unwrap(),
            )
        })
        .collect();
    assert!(evals.len() >= 3, "{evals:?}");
    let kept = std::fs::read_dir(run_dir.join(learner::record::EVALS_DIR))
        .unwrap()
        .count();
    assert_eq!(kept, evals.len(), "one directory per evaluation");
    for (steps, score) in evals {
        let at = run_dir
            .join(learner::record::EVALS_DIR)
            .join(steps.to_string());
        let kept_cfg = Config::from_toml_str(
            &std::fs::read_to_string(at.join("config.toml")).unwrap(),
            &at.join("config.toml"),
            &[],
        )
        .unwrap();
        let info = kept_cfg.env.info();
        let bytes = learner::checkpoint::load_policy(&at).unwrap();
        let policy = comix::model::Policy::from_bytes(&kept_cfg.agent, &info, &bytes).unwrap();
        let again = learner::eval::evaluate(
            &kept_cfg,
            &policy,
            cfg.eval.episodes,
            learner::core::eval_seed(&cfg),
            None,
        )
        .unwrap();
        assert_eq!(
            again.mean_team_return, score,
            "evaluation at {steps} env steps"
        );
    }
}

/// Acting and updates overlap in the trainer's loop; the updates it owes are still made, all
/// of them, by the end: one per 1 / replay_ratio env steps after warm-up (2 envs × 0.05 = 0.1
/// update earned per vectorised step).
#[test]
fn the_trainer_holds_the_replay_ratio_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("ratio");
    let cfg = tiny(600);
    let done = train(
        &cfg,
        &LocalOptions {
            run_dir: run_dir.clone(),
            resume: false,
            progress: false,
        },
        &AtomicBool::new(false),
    )
    .unwrap();
    let st = Checkpoint::load(&run_dir).unwrap().trainer;
    let since = st.learning_since.expect("learning began");
    // The step that ended the warm-up earns its own updates too.
    let earned = (st.env_steps - since + cfg.train.n_envs as u64) as f64 * cfg.train.replay.ratio;
    assert!(st.update_credit < 1.0, "updates left owed: {st:?}");
    assert!(
        (st.updates as f64 + st.update_credit - earned).abs() < 1e-6,
        "{} updates + {} owed vs {earned} earned",
        st.updates,
        st.update_credit
    );
    assert_eq!(done.updates, st.updates);
    assert!(st.updates >= 10, "{st:?}");
}
