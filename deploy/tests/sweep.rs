//! `comix sweep` through the binary: configs × a grid × seeds, two runs at once; run again it
//! skips what finished and resumes what has a checkpoint but no result; a directory holding a
//! run of another config is left alone and named; Ctrl-C leaves every run resumable and the
//! same command finishes them. Loopback only, every wait bounded.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A Switch config that trains in seconds (`BUDGET` replaced by the test).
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
env_steps = BUDGET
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

/// An ablation of TINY, as the presets under configs/ablations/ are made.
const TINY_NOCOMM: &str =
    "extends = \"tiny.toml\"\nname = \"tiny-nocomm\"\n[agent]\ncomm = false\n";

const LIMIT: Duration = Duration::from_secs(240);

fn write_configs(d: &Path, budget: u64) {
    std::fs::write(
        d.join("tiny.toml"),
        TINY.replace("BUDGET", &budget.to_string()),
    )
    .unwrap();
    std::fs::write(d.join("tiny-nocomm.toml"), TINY_NOCOMM).unwrap();
}

fn spawn(dir: &Path, args: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_comix"))
        .args(args)
        .current_dir(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run comix")
}

/// Wait for `child` at most `limit`, then kill it; its output.
fn finish(mut child: std::process::Child, limit: Duration) -> Output {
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

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

const SWEEP: &[&str] = &[
    "sweep",
    "--config",
    "tiny.toml",
    "--config",
    "tiny-nocomm.toml",
    "--set-grid",
    "train.td.advantage_alpha=0,0.5",
    "--seeds",
    "0..2",
    "--jobs",
    "2",
    "--episodes",
    "5",
];

#[test]
fn a_sweep_runs_every_combination_then_skips_and_resumes_from_the_directories() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_configs(d, 800);
    let names = [
        "tiny_td-advantage_alpha-0_s0",
        "tiny_td-advantage_alpha-0p5_s1",
        "tiny-nocomm_td-advantage_alpha-0_s1",
        "tiny-nocomm_td-advantage_alpha-0p5_s0",
    ];

    let o = finish(spawn(d, SWEEP), LIMIT);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(
        out.contains("sweep: 8 runs (8 to start, 0 to resume, 0 finished), 2 at once"),
        "{out}"
    );
    for name in names {
        assert!(
            out.contains(&format!("{name}: finished in")),
            "{name}: {out}"
        );
        let run = d.join("runs").join(name);
        assert!(run.join("summary.json").exists(), "{name}");
        assert!(run.join("sweep.log").exists(), "{name}");
    }
    // The seed and the grid value reached each run's config.
    let cfg =
        std::fs::read_to_string(d.join("runs/tiny-nocomm_td-advantage_alpha-0p5_s0/config.toml"))
            .unwrap();
    let cfg: toml::Table = cfg.parse().unwrap();
    assert_eq!(cfg["seed"].as_integer(), Some(0));
    assert_eq!(cfg["agent"]["comm"].as_bool(), Some(false));
    assert_eq!(cfg["train"]["td"]["advantage_alpha"].as_float(), Some(0.5));
    // The seeds table: one line per config and grid value, two seeds in each.
    for group in [
        "tiny_td-advantage_alpha-0:",
        "tiny-nocomm_td-advantage_alpha-0p5:",
    ] {
        assert!(out.contains(&format!("{group} 2 runs")), "{group}: {out}");
    }

    // Again: everything finished is skipped; a run without its result is resumed.
    std::fs::remove_file(d.join("runs").join(names[1]).join("summary.json")).unwrap();
    // A directory holding a run of another config is left alone and named.
    let other = d.join("runs").join(names[2]).join("config.toml");
    let changed = std::fs::read_to_string(&other)
        .unwrap()
        .replace("horizon = 20", "horizon = 21");
    std::fs::write(&other, changed).unwrap();
    let o = finish(spawn(d, SWEEP), LIMIT);
    let (out, err) = text(&o);
    assert!(!o.status.success(), "{out}\n{err}");
    assert!(
        out.contains("(0 to start, 1 to resume, 6 finished)"),
        "{out}"
    );
    assert!(out.contains(&format!("{}: resume", names[1])), "{out}");
    assert!(out.contains(&format!("{}: finished in", names[1])), "{out}");
    assert!(
        out.contains(&format!("{}: conflict, left alone", names[2])),
        "{out}"
    );
    assert!(err.contains("1 were left alone"), "{err}");
    assert!(d.join("runs").join(names[1]).join("summary.json").exists());

    // A bad grid key fails before any run starts, naming it.
    let o = finish(
        spawn(
            d,
            &[
                "sweep",
                "--config",
                "tiny.toml",
                "--set-grid",
                "train.nope=1,2",
                "--seeds",
                "7",
            ],
        ),
        LIMIT,
    );
    let (out, err) = text(&o);
    assert!(!o.status.success());
    assert!(err.contains("train.nope"), "{out}\n{err}");
    assert!(!d.join("runs/tiny_nope-1_s7").exists());
}

#[test]
fn ctrl_c_leaves_every_run_resumable_and_the_same_command_finishes_them() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_configs(d, 40_000);
    let args = [
        "sweep",
        "--config",
        "tiny.toml",
        "--seeds",
        "0,1",
        "--jobs",
        "2",
        "--no-summary",
    ];
    let child = spawn(d, &args);
    // Both runs have a checkpoint: stop the sweep as a terminal's Ctrl-C would.
    let start = Instant::now();
    let ckpt = |s: u32| d.join(format!("runs/tiny_s{s}/checkpoint.bin"));
    while !(ckpt(0).exists() && ckpt(1).exists()) && start.elapsed() < LIMIT {
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        ckpt(0).exists() && ckpt(1).exists(),
        "no checkpoints after {LIMIT:?}"
    );
    // SAFETY: kill(2) on the child we spawned and have not reaped.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let o = finish(child, LIMIT);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(130), "{out}\n{err}");
    assert!(
        out.contains("2 runs interrupted: the same command resumes them"),
        "{out}"
    );

    let o = finish(spawn(d, &args), LIMIT);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(
        out.contains("(0 to start, 2 to resume, 0 finished)"),
        "{out}"
    );
    for s in [0, 1] {
        let summary =
            std::fs::read_to_string(d.join(format!("runs/tiny_s{s}/summary.json"))).unwrap();
        let v: serde_json::Value = serde_json::from_str(&summary).unwrap();
        assert_eq!(v["interrupted"].as_bool(), Some(false), "{summary}");
        assert!(v["env_steps"].as_u64().unwrap() >= 40_000, "{summary}");
    }
}

#[test]
fn a_sweep_trains_each_run_as_a_local_cluster_with_actors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_configs(d, 800);
    let args = [
        "sweep",
        "--config",
        "tiny.toml",
        "--seeds",
        "5",
        "--actors",
        "1",
        "--episodes",
        "5",
    ];
    let o = finish(spawn(d, &args), LIMIT);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("a cluster of 1 actors each"), "{out}");
    assert!(out.contains("tiny_s5: finished in"), "{out}");
    let run = d.join("runs/tiny_s5");
    // A learner and an actor process trained it: the actor's log is there.
    assert!(run.join("actor-0.log").exists());
    let log = std::fs::read_to_string(run.join("sweep.log")).unwrap();
    assert!(log.contains("learner done:"), "{log}");
    let o = finish(spawn(d, &args), LIMIT);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("tiny_s5: finished, skipped"), "{out}");
}

#[test]
fn a_finished_ic3net_run_is_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_configs(d, 800);
    std::fs::write(
        d.join("tiny-ic3net.toml"),
        "extends = \"tiny.toml\"\nname = \"tiny-ic3net\"\n[agent]\nalgo = \"ic3net\"\n[ic3net]\nhidden = 8\n",
    )
    .unwrap();
    let args = [
        "sweep",
        "--config",
        "tiny-ic3net.toml",
        "--seeds",
        "2",
        "--episodes",
        "5",
    ];
    let o = finish(spawn(d, &args), LIMIT);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("tiny-ic3net_s2: finished in"), "{out}");
    assert!(
        out.contains("tiny-ic3net: 1 runs"),
        "the seeds table evaluates it: {out}"
    );
    let o = finish(spawn(d, &args), LIMIT);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("tiny-ic3net_s2: finished, skipped"), "{out}");
}
