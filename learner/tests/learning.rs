//! Learning smoke test (issue 3): the single-process trainer on `configs/smoke.toml` (2-agent
//! Switch, horizon 100, full CoMix) must produce a policy whose greedy team return is far above
//! the uniform random policy's.
//!
//! The policy judged is the run's best-evaluated one (`runs/<name>/best/`), re-evaluated here on
//! 100 episodes of env seeds that neither training nor the run's evaluations used. The final
//! policy is not a stable measure on this config: the greedy return oscillates between
//! evaluations late in the run, and which side the last one lands on changes with the float
//! rounding of the CPU's gemm kernels (measured: 17.7 / 100 % home on an AVX-512 machine,
//! 8.4 / 24 % on an AVX2 one, whose best evaluation was 18.7 / 100 %).

use std::path::Path;
use std::sync::atomic::AtomicBool;

use comix::config::Config;
use comix::env::{RolloutOptions, rollout_random};
use comix::model::Policy;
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

    // The best-evaluated policy, on fresh episodes.
    let best_dir = dir.path().join("smoke").join(learner::core::BEST_DIR);
    let bytes = learner::checkpoint::load_policy(&best_dir).expect("best policy");
    let policy = Policy::from_bytes(&cfg.agent, &cfg.env.info(), &bytes).unwrap();
    let fresh_seed = learner::core::eval_seed(&cfg) ^ 0x5eed_f00d;
    let eval = evaluate(&cfg, &policy, 100, fresh_seed, None).unwrap();
    eprintln!(
        "random {:.2} (home {:?}); best policy on fresh seeds {:.2} (home {:?}); final evaluation {:.2} (home {:?}); {} updates",
        random.mean_team_return,
        random.success_rate,
        eval.mean_team_return,
        eval.success_rate,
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
        home >= 0.5,
        "both agents home in only {:.0} %",
        home * 100.0
    );
}
