//! The `comix` binary as a user runs it: configs, error messages and exit codes, rollouts.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn comix(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_comix"))
        .args(args)
        .current_dir(repo())
        .output()
        .expect("run comix")
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

const PRESETS: &[&str] = &[
    "configs/switch.toml",
    "configs/switch-thesis.toml",
    "configs/predator_prey_4.toml",
    "configs/predator_prey_8.toml",
    "configs/predator_prey_16.toml",
    "configs/predator_prey_4-thesis.toml",
    "configs/predator_prey_8-thesis.toml",
    "configs/predator_prey_16-thesis.toml",
    "configs/reference/switch.toml",
    "configs/reference/predator_prey_4.toml",
    "configs/reference/predator_prey_8.toml",
    "configs/reference/predator_prey_16.toml",
    "configs/baselines/smoke-ic3net.toml",
    "configs/baselines/switch-ic3net.toml",
    "configs/baselines/predator_prey_4-ic3net.toml",
    "configs/baselines/smoke-atoc.toml",
    "configs/baselines/switch-atoc.toml",
    "configs/baselines/predator_prey_4-atoc.toml",
];

#[test]
fn every_preset_resolves_and_round_trips() {
    for preset in PRESETS {
        let o = comix(&["config", "show", "--config", preset]);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{preset}: {err}");
        let resolved: toml::Table = out
            .parse()
            .unwrap_or_else(|e| panic!("{preset}: {e}\n{out}"));
        assert!(
            resolved.contains_key("env") && resolved.contains_key("train"),
            "{preset}"
        );
        // The printed config is itself a valid config file that resolves to the same thing.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("resolved.toml");
        std::fs::write(&path, &out).unwrap();
        let again = comix(&["config", "show", "--config", path.to_str().unwrap()]);
        assert_eq!(text(&again).0, out, "{preset}");
    }
}

/// configs/switch.toml (the embedded default) is the thesis preset (configs/switch-thesis.toml)
/// with the `--set` list docs/results.md records for the 450 k runs: same environment and
/// networks, those training values, nothing else.
#[test]
fn the_switch_preset_is_the_thesis_preset_with_the_recorded_overrides() {
    let show = |args: &[&str]| -> toml::Table {
        let o = comix(args);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{args:?}: {err}");
        out.parse().unwrap()
    };
    let recorded = [
        "train.td.loss=mse",
        "train.td.bootstrap_truncation=false",
        "train.replay.chunk_len=20",
        "train.replay.batch_size=16",
        "agent.eps_end=0.0",
        "agent.eps_anneal_frac=0.4",
        "train.env_steps=450000",
        "train.td.n_step=5",
        "train.td.n_step_cut=true",
        "train.coord.batch=4",
        "agent.coord_sampling=argmax",
        "train.n_envs=4",
        "cluster.weights_every=2",
        "cluster.step_deadline_ms=200",
        "train.coord.lr_decay_start=0.6",
        "train.coord.lr_decay_end=0.85",
        "train.coord.lr_final_frac=0.0",
        "train.td.advantage_alpha=0.8",
        "train.optim.weight_decay=0.0",
        "train.coord.mask_flip=0.1",
        "agent.eps_floor=0.05",
        "train.optim.ema_tau=0.005",
        "train.optim.ema_for=evaluation",
        "train.optim.ema_start=0.4",
        "name=switch",
    ];
    let mut args = vec!["config", "show", "--config", "configs/switch-thesis.toml"];
    for kv in &recorded {
        args.extend(["--set", kv]);
    }
    let tuned = show(&["config", "show", "--config", "configs/switch.toml"]);
    assert_eq!(tuned, show(&args));
    assert_eq!(tuned, show(&["config", "show"]), "the embedded default");
    let thesis = show(&["config", "show", "--config", "configs/switch-thesis.toml"]);
    assert_eq!(tuned["env"], thesis["env"]);
    assert_eq!(tuned["agent"]["hidden"], thesis["agent"]["hidden"]);
    assert_eq!(thesis["train"]["td"]["loss"].as_str(), Some("l1"));
    assert_eq!(tuned["train"]["td"]["loss"].as_str(), Some("mse"));
}

/// configs/predator_prey_N.toml is the thesis's network shape (configs/predator_prey_N-thesis.toml)
/// with the options docs/results.md "Predator-Prey" compares against it (shared weights, own
/// heads, a 64-wide Coordinator, L_C on 4 chunks, targets under the stored masks) and the
/// training values with which PP-4 captures (tag 0.01, ELU mixer, Huber, 4-step cut targets,
/// Adam 2.5e-4 without decay): the same environment otherwise, nothing else; the thesis files
/// keep the thesis's values.
#[test]
fn each_predator_prey_preset_is_its_thesis_shape_with_the_recorded_options() {
    let show = |args: &[&str]| -> toml::Table {
        let o = comix(args);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{args:?}: {err}");
        out.parse().unwrap()
    };
    for n in [4, 8, 16] {
        let (preset, thesis) = (
            format!("configs/predator_prey_{n}.toml"),
            format!("configs/predator_prey_{n}-thesis.toml"),
        );
        let name = format!("name=predator_prey_{n}");
        let mut args = vec!["config", "show", "--config", &thesis];
        for kv in [
            "agent.share=all",
            "agent.own_heads=true",
            "agent.coord_hidden=64",
            "train.coord.batch=4",
            "env.tag_reward=0.01",
            "agent.mixer_act=elu",
            "train.td.loss=huber",
            "train.td.n_step=4",
            "train.td.n_step_cut=true",
            "train.td.target_masks=stored",
            "train.optim.lr=2.5e-4",
            "train.optim.weight_decay=0",
            &name,
        ] {
            args.extend(["--set", kv]);
        }
        let tuned = show(&["config", "show", "--config", &preset]);
        assert_eq!(tuned, show(&args), "{preset}");
        let thesis = show(&["config", "show", "--config", &thesis]);
        assert_eq!(thesis["agent"]["share"].as_str(), Some("none"), "{n}");
        assert_eq!(thesis["train"]["td"]["loss"].as_str(), Some("l1"), "{n}");
        assert_eq!(
            thesis["train"]["td"]["target_masks"].as_str(),
            Some("own"),
            "{n}"
        );
        assert_eq!(thesis["train"]["optim"]["lr"].as_float(), Some(7e-4), "{n}");
        assert_eq!(
            thesis["agent"]["coord_hidden"].as_integer(),
            Some(256),
            "{n}"
        );
    }
}

/// Every ablation preset (configs/ablations/) is its base preset with exactly the one key
/// of its variant changed (and its name): the thesis's §4.4 comparisons differ in nothing else.
#[test]
fn each_ablation_preset_is_its_base_with_one_key_changed() {
    fn flat(prefix: &str, t: &toml::Table, out: &mut Vec<(String, toml::Value)>) {
        for (k, v) in t {
            let key = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            match v {
                toml::Value::Table(inner) => flat(&key, inner, out),
                v => out.push((key, v.clone())),
            }
        }
    }
    let show = |preset: &str| -> Vec<(String, toml::Value)> {
        let o = comix(&["config", "show", "--config", preset]);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{preset}: {err}");
        let mut v = Vec::new();
        flat("", &out.parse().unwrap(), &mut v);
        v
    };
    let variants = [
        ("nocomm", "agent.comm", toml::Value::Boolean(false)),
        (
            "noweights",
            "train.coord.weights",
            toml::Value::Boolean(false),
        ),
        (
            "true",
            "train.coord.loss",
            toml::Value::String("true".into()),
        ),
        (
            "inverse",
            "train.coord.loss",
            toml::Value::String("inverse".into()),
        ),
    ];
    for base in ["switch", "predator_prey_4", "smoke"] {
        let of_base = show(&format!("configs/{base}.toml"));
        for (variant, key, value) in &variants {
            let preset = format!("configs/ablations/{base}-{variant}.toml");
            let of_variant = show(&preset);
            let mut differ: Vec<&str> = of_variant
                .iter()
                .filter(|kv| !of_base.contains(kv))
                .map(|(k, _)| k.as_str())
                .collect();
            differ.sort_unstable();
            let mut want = vec!["name", *key];
            want.sort_unstable();
            assert_eq!(differ, want, "{preset}");
            assert!(
                of_variant.contains(&(key.to_string(), value.clone())),
                "{preset}"
            );
            assert!(
                of_variant.contains(&(
                    "name".into(),
                    toml::Value::String(format!("{base}-{variant}"))
                )),
                "{preset}"
            );
        }
    }
}

#[test]
fn overrides_apply_and_the_embedded_default_is_switch() {
    let o = comix(&[
        "config",
        "show",
        "--set",
        "env.horizon=100",
        "--set",
        "agent.combine=gated",
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    let t: toml::Table = out.parse().unwrap();
    assert_eq!(t["env"]["kind"].as_str(), Some("switch"));
    assert_eq!(t["env"]["horizon"].as_integer(), Some(100));
    assert_eq!(t["agent"]["combine"].as_str(), Some("gated"));
}

/// Files and `--set` overrides written before `[train]` had sections still load, each old key
/// read under its new name with a warning that says so; an old key beside its new name is refused.
#[test]
fn old_flat_train_keys_load_under_their_new_names() {
    let dir = tempfile::tempdir().unwrap();
    let old = dir.path().join("old.toml");
    std::fs::write(&old, "[train]\ngamma = 0.9\nbatch_size = 8\n").unwrap();
    let o = comix(&[
        "config",
        "show",
        "--config",
        old.to_str().unwrap(),
        "--set",
        "train.lr_q=0.001",
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    let t: toml::Table = out.parse().unwrap();
    assert_eq!(t["train"]["td"]["gamma"].as_float(), Some(0.9));
    assert_eq!(t["train"]["replay"]["batch_size"].as_integer(), Some(8));
    assert_eq!(t["train"]["optim"]["lr"].as_float(), Some(0.001));
    assert!(t["train"].get("gamma").is_none(), "{out}");
    for needle in [
        "train.gamma is now train.td.gamma",
        "train.batch_size is now train.replay.batch_size",
        "--set train.lr_q: now train.optim.lr",
    ] {
        assert!(err.contains(needle), "expected {needle:?} in:\n{err}");
    }
    let both = dir.path().join("both.toml");
    std::fs::write(&both, "[train]\ngamma = 0.9\n[train.td]\ngamma = 0.8\n").unwrap();
    let o = comix(&["config", "show", "--config", both.to_str().unwrap()]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("train.gamma and train.td.gamma are both given"),
        "{err}"
    );
}

#[test]
fn bad_configs_exit_2_naming_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&str, &str, &[&str])] = &[
        (
            "unknown.toml",
            "[env]\nkind = \"switch\"\nhorizn = 5\n",
            &["unknown.toml", "horizn"],
        ),
        (
            "wrongtype.toml",
            "[train.replay]\nbatch_size = \"big\"\n",
            &["wrongtype.toml", "batch_size"],
        ),
        (
            "choice.toml",
            "[agent]\ncombine = \"multiplicative\"\n",
            &["choice.toml", "multiplicative"],
        ),
        (
            "many.toml",
            "[env]\nkind = \"switch\"\nn_agents = 17\n[train.td]\ngamma = 1.5\n[train.replay]\nchunk_len = 0\n",
            &[
                "many.toml",
                "env.n_agents",
                "17",
                "train.td.gamma",
                "train.replay.chunk_len",
            ],
        ),
        ("syntax.toml", "[env\n", &["syntax.toml"]),
    ];
    for (name, body, needles) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, body).unwrap();
        let o = comix(&["config", "show", "--config", path.to_str().unwrap()]);
        let (_, err) = text(&o);
        assert_eq!(o.status.code(), Some(2), "{name}: {err}");
        for n in *needles {
            assert!(err.contains(n), "{name}: expected {n:?} in:\n{err}");
        }
        assert!(!err.contains("panicked"), "{name}: {err}");
    }
    let o = comix(&["config", "show", "--config", "does/not/exist.toml"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("does/not/exist.toml"));
    let o = comix(&["config", "show", "--set", "train.n_envs=0", "--set", "oops"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("oops"), "{}", text(&o).1);
}

#[test]
fn rollout_prints_a_summary_and_writes_the_trace() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("t.jsonl");
    let o = comix(&[
        "env",
        "rollout",
        "--config",
        "configs/predator_prey_4.toml",
        "--episodes",
        "2",
        "--seed",
        "3",
        "--trace",
        trace.to_str().unwrap(),
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        out.contains("team return") && out.contains("captures"),
        "{out}"
    );
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&trace)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let resets = lines.iter().filter(|l| l["kind"] == "reset").count();
    assert_eq!(resets, 2);
    assert_eq!(lines[0]["env"], "predator_prey");
    assert_eq!(lines[1]["t"], 1);
    // Same seed, same trace.
    let trace2 = dir.path().join("t2.jsonl");
    let o = comix(&[
        "env",
        "rollout",
        "--config",
        "configs/predator_prey_4.toml",
        "--episodes",
        "2",
        "--seed",
        "3",
        "--trace",
        trace2.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    assert_eq!(
        std::fs::read(&trace).unwrap(),
        std::fs::read(&trace2).unwrap()
    );
}

#[test]
fn render_prints_frames_and_help_explains_commands() {
    let o = comix(&["env", "render", "--set", "env.horizon=3"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(out.lines().count() > 6, "{out}");
    let o = comix(&["--help"]);
    let (out, _) = text(&o);
    for cmd in ["env", "config", "train", "eval", "plot", "bench"] {
        assert!(out.contains(cmd), "help lacks {cmd}:\n{out}");
    }
}
