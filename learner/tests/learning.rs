//! Learning smoke test (issue 3): the single-process trainer on `configs/smoke.toml` (2-agent
//! Switch, horizon 100, full CoMix) must lift the greedy team return far above the uniform
//! random policy's, measured on the same config by the same evaluation episodes count.

use std::path::Path;
use std::sync::atomic::AtomicBool;

use comix::config::Config;
use comix::env::{RolloutOptions, rollout_random};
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
    let eval = summary.final_eval.expect("final evaluation");
    eprintln!(
        "random {:.2} (home {:?}); trained {:.2} (home {:?}) after {} updates",
        random.mean_team_return,
        random.success_rate,
        eval.mean_team_return,
        eval.success_rate,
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
