//! Learning smoke test (issue 3, judged as issue 26 asks): the single-process trainer on
//! `configs/smoke.toml` (2-agent Switch, horizon 100, full CoMix) must end with a **final**
//! policy whose greedy team return is far above the uniform random policy's and that brings
//! both agents home in most episodes.
//!
//! The policy judged is the run's last one (what a user gets), re-evaluated here on 100
//! episodes of env seeds that neither training nor the run's evaluations used; the
//! best-evaluated policy (`best/`) is printed beside it, not judged. The preset's settings that
//! make the final policy hold are recorded in docs/results.md ("Learning that holds"). The
//! baselines (IC3Net, ATOC) are judged the same way against the random floor.

use std::path::Path;
use std::sync::atomic::AtomicBool;

use comix::config::Config;
use comix::model::Policy;
use comix::play::{RolloutOptions, rollout_random};
use learner::eval::evaluate;
use learner::local::{LocalOptions, train};

#[test]
fn comix_learns_two_agent_switch() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml");
    let cfg = Config::load(&path, &[]).expect("smoke config");
    let random = rollout_random(
        &cfg.env,
        &RolloutOptions {
            episodes: 1000,
            seed: cfg.seed,
        },
        None,
        None,
    )
    .unwrap();

    let dir = tempfile::tempdir().unwrap();
    let stop = AtomicBool::new(false);
    let summary = train(
        &cfg,
        &LocalOptions {
            run_dir: dir.path().join("smoke"),
            resume: false,
            progress: false,
        },
        &stop,
    )
    .unwrap();
    let last = summary.final_eval.expect("final evaluation");

    // The final policy and the best-evaluated one, on the same fresh episodes.
    let fresh_seed = learner::core::eval_seed(&cfg) ^ 0x5eed_f00d;
    let run = dir.path().join("smoke");
    let on_fresh = |policy_dir: &Path| {
        let bytes = learner::checkpoint::load_policy(policy_dir).expect("policy");
        let policy = Policy::from_bytes(&cfg.agent, &cfg.env.info(), &bytes).unwrap();
        evaluate(&cfg, &policy, 100, fresh_seed, None).unwrap()
    };
    let eval = on_fresh(&run);
    let best = on_fresh(&run.join(learner::record::BEST_DIR));
    eprintln!(
        "random {:.2} (home {:?}); final policy on fresh seeds {:.2} (home {:?}); best policy on fresh seeds {:.2} (home {:?}); the run's final evaluation {:.2} (home {:?}); {} updates",
        random.mean_team_return,
        random.success_rate,
        eval.mean_team_return,
        eval.success_rate,
        best.mean_team_return,
        best.success_rate,
        last.mean_team_return,
        last.success_rate,
        summary.updates
    );
    assert!(
        eval.mean_team_return >= 4.0 * random.mean_team_return.max(1.0),
        "greedy return {:.2} is not well above random {:.2}",
        eval.mean_team_return,
        random.mean_team_return
    );
    let home = eval.success_rate.expect("Switch reports success");
    assert!(
        home >= 0.8,
        "both agents home in only {:.0} %",
        home * 100.0
    );
}

/// The IC3Net baseline (configs/baselines/smoke-ic3net.toml, 150 updates of 8 episodes) learns
/// the same env above the uniform random policy: its final policy, loaded back from the run's
/// `policy.bin` and played on fresh env seeds with moves and gates sampled as its authors act,
/// earns at least twice the random team return; the run leaves the files of a CoMix run.
#[test]
fn ic3net_learns_two_agent_switch_above_random() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/baselines/smoke-ic3net.toml");
    let cfg = Config::load(&path, &["train.env_steps=120000".into()]).expect("ic3net smoke config");
    let random = rollout_random(
        &cfg.env,
        &RolloutOptions {
            episodes: 1000,
            seed: cfg.seed,
        },
        None,
        None,
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("ic3");
    let summary = train(
        &cfg,
        &LocalOptions {
            run_dir: run.clone(),
            resume: false,
            progress: false,
        },
        &AtomicBool::new(false),
    )
    .unwrap();
    assert!(
        !summary.interrupted && summary.env_steps >= 120_000,
        "{summary:?}"
    );
    assert!(summary.final_eval.is_some());
    let policy = learner::eval::RunPolicy::load(&cfg, &run).expect("the run's policy.bin");
    assert!(matches!(policy, learner::eval::RunPolicy::Ic3net(_)));
    let out = comix::play::Outputs {
        trace: None,
        render: None,
        frames: None,
    };
    let fresh_seed = learner::core::eval_seed(&cfg) ^ 0x5eed_f00d;
    let eval = learner::eval::evaluate_run_to(&cfg, &policy, 100, fresh_seed, out).unwrap();
    eprintln!(
        "random {:.2}; IC3Net final policy on fresh seeds {:.2} (home {:?}); {} updates",
        random.mean_team_return, eval.mean_team_return, eval.success_rate, summary.updates
    );
    assert!(
        eval.mean_team_return >= 2.0 * random.mean_team_return,
        "IC3Net {:.2} vs random {:.2}",
        eval.mean_team_return,
        random.mean_team_return
    );
    // What a CoMix run leaves: metrics with evaluations and the best policy.
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert!(
        metrics.contains("\"kind\":\"eval\""),
        "no evaluation record"
    );
    assert!(metrics.contains("ic3net/talk_rate"));
    assert!(
        run.join(learner::record::BEST_DIR)
            .join("policy.bin")
            .exists()
    );
}

/// The ATOC baseline (configs/baselines/smoke-atoc.toml, 30 k env steps of off-policy
/// Q-learning, 20–35 s in a release build on 2 busy cores) learns the same env above the uniform random policy:
/// its final policy, loaded back from the run's `policy.bin` and played greedily on fresh env
/// seeds, earns at least twice the random team return; the run leaves the files of a CoMix run
/// and logs the attention unit's figures.
#[test]
fn atoc_learns_two_agent_switch_above_random() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/baselines/smoke-atoc.toml");
    let cfg = Config::load(&path, &[]).expect("atoc smoke config");
    let random = rollout_random(
        &cfg.env,
        &RolloutOptions {
            episodes: 1000,
            seed: cfg.seed,
        },
        None,
        None,
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("atoc");
    let started = std::time::Instant::now();
    let summary = train(
        &cfg,
        &LocalOptions {
            run_dir: run.clone(),
            resume: false,
            progress: false,
        },
        &AtomicBool::new(false),
    )
    .unwrap();
    let wall = started.elapsed().as_secs_f64();
    assert!(
        !summary.interrupted && summary.env_steps >= cfg.train.env_steps,
        "{summary:?}"
    );
    assert!(summary.final_eval.is_some());
    let policy = learner::eval::RunPolicy::load(&cfg, &run).expect("the run's policy.bin");
    assert!(matches!(policy, learner::eval::RunPolicy::Atoc(_)));
    let fresh_seed = learner::core::eval_seed(&cfg) ^ 0x5eed_f00d;
    let eval = learner::eval::evaluate_run_to(
        &cfg,
        &policy,
        100,
        fresh_seed,
        comix::play::Outputs::default(),
    )
    .unwrap();
    eprintln!(
        "random {:.2}; ATOC final policy on fresh seeds {:.2} (home {:?}, coord rate {:.3}); {} updates in {wall:.1} s",
        random.mean_team_return,
        eval.mean_team_return,
        eval.success_rate,
        eval.coord_rate,
        summary.updates
    );
    assert!(
        eval.mean_team_return >= 2.0 * random.mean_team_return,
        "ATOC {:.2} vs random {:.2}",
        eval.mean_team_return,
        random.mean_team_return
    );
    // What a CoMix run leaves: metrics with evaluations and the best policy; and ATOC's own.
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert!(
        metrics.contains("\"kind\":\"eval\""),
        "no evaluation record"
    );
    for key in [
        "atoc/initiator_rate",
        "atoc/group_size",
        "atoc/delta_q",
        "losses/attention_bce",
    ] {
        assert!(metrics.contains(key), "{key} not logged");
    }
    assert!(
        run.join(learner::record::BEST_DIR)
            .join("policy.bin")
            .exists()
    );
}
