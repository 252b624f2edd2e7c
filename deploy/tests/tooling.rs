//! What a user meets around a run, through the binary: the end-of-run report, watching a
//! policy (terminal frames, GIF), `policy.safetensors` and the example that acts from it, the
//! version line, help text, `--set` typos, causes printed once, `NO_COLOR` in a pseudo-terminal,
//! Ctrl-C's exit code, plots with reference lines, the stripped release binary, and the seeds
//! table of a Predator-Prey run (judged on captures).

use std::io::Read;
use std::os::fd::{FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn comix_in(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_comix"))
        .args(args)
        .current_dir(dir)
        .env_remove("NO_COLOR")
        .output()
        .expect("run comix")
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// A Switch config small enough to train in seconds.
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
every_episodes = 10
episodes = 4
"#;

/// A trained tiny run in `dir/runs/tiny` (and its config at `dir/tiny.toml`).
fn trained(dir: &Path) -> PathBuf {
    std::fs::write(dir.join("tiny.toml"), TINY).unwrap();
    let o = comix_in(
        dir,
        &["train", "--local", "--config", "tiny.toml", "--quiet"],
    );
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    // The end-of-run report: final beside best beside the random floor.
    assert!(out.contains("final policy, greedy"), "{out}");
    assert!(out.contains("best (at "), "{out}");
    assert!(out.contains("random policy"), "{out}");
    assert!(out.contains("best policy: runs/tiny/best"), "{out}");
    dir.join("runs/tiny")
}

#[test]
fn a_trained_policy_can_be_watched_exported_and_replayed_without_the_trainer() {
    let dir = tempfile::tempdir().unwrap();
    let run = trained(dir.path());
    for f in ["policy.safetensors", "best/policy.safetensors"] {
        assert!(run.join(f).exists(), "{f}");
    }

    // eval says which policy it loaded.
    let o = comix_in(
        dir.path(),
        &[
            "eval",
            "--checkpoint",
            "runs/tiny",
            "--episodes",
            "6",
            "--seed",
            "77",
            "--json",
        ],
    );
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        out.contains("policy: the final one of runs/tiny ("),
        "{out}"
    );
    let json: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    let o = comix_in(
        dir.path(),
        &["eval", "--checkpoint", "runs/tiny/best", "--episodes", "1"],
    );
    assert!(
        text(&o).0.contains("policy: the best of its run"),
        "{}",
        text(&o).0
    );

    // The example loads policy.safetensors alone and gets the same return on the same seed.
    let example = examples_dir().join("act");
    let o = Command::new(&example)
        .args([run.join("policy.safetensors").to_str().unwrap(), "6", "77"])
        .output()
        .unwrap_or_else(|e| panic!("{}: {e}", example.display()));
    let (ex_out, ex_err) = text(&o);
    assert!(o.status.success(), "{ex_err}");
    let want = format!(
        "team return   {:.3} ± {:.3}",
        json["mean_team_return"].as_f64().unwrap(),
        json["std_team_return"].as_f64().unwrap()
    );
    assert!(ex_out.contains(&want), "want {want:?} in\n{ex_out}");

    // Terminal frames with the legend and who listened to whom; a GIF of the episode.
    let o = comix_in(
        dir.path(),
        &[
            "eval",
            "--checkpoint",
            "runs/tiny",
            "--render",
            "--gif",
            "ep.gif",
        ],
    );
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(out.contains("legend: 0-9 agents"), "{out}");
    assert!(out.contains("listening: "), "{out}");
    assert!(out.contains("episode 0 t=1 actions="), "{out}");
    let gif = std::fs::read(dir.path().join("ep.gif")).unwrap();
    assert_eq!(&gif[..6], b"GIF89a");
    let frames = out
        .lines()
        .filter(|l| l.starts_with("episode 0 t="))
        .count();
    assert!(
        out.contains(&format!("({frames} frames)")),
        "one GIF frame per text frame:\n{out}"
    );

    // env render takes a checkpoint as its policy.
    let o = comix_in(dir.path(), &["env", "render", "--checkpoint", "runs/tiny"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        out.contains("the run's policy") && out.contains("listening: "),
        "{out}"
    );
}

/// Where cargo put the examples of this build (`target/<profile>/examples`).
fn examples_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    // target/<profile>/deps/tooling-<hash>
    exe.parent().unwrap().parent().unwrap().join("examples")
}

#[test]
fn version_names_the_commit_and_the_backend() {
    let o = comix_in(Path::new("."), &["--version"]);
    let (out, _) = text(&o);
    assert!(o.status.success());
    assert!(out.starts_with("comix 0."), "{out}");
    assert!(
        out.contains("(commit ") && out.contains(", backend flex)"),
        "{out}"
    );
}

#[test]
fn every_option_of_every_command_has_help_text() {
    let commands: &[&[&str]] = &[
        &[],
        &["env", "rollout"],
        &["env", "render"],
        &["config", "show"],
        &["train"],
        &["eval"],
        &["learner"],
        &["actor"],
        &["plot"],
        &["bench", "env"],
        &["bench", "bus"],
        &["bench", "train"],
        &["probe"],
        &["summarize"],
    ];
    for cmd in commands {
        let mut args = cmd.to_vec();
        args.push("-h");
        let o = comix_in(Path::new("."), &args);
        let (out, _) = text(&o);
        assert!(o.status.success(), "{cmd:?}");
        let lines: Vec<&str> = out.lines().collect();
        let mut section = "";
        for (i, line) in lines.iter().enumerate() {
            if !line.starts_with(' ') && line.ends_with(':') {
                section = line;
                continue;
            }
            let spec = line.trim_start();
            let is_entry = !spec.is_empty()
                && (spec.starts_with('-') || spec.starts_with('<') || section == "Commands:");
            let indent = line.len() - spec.len();
            if !matches!(section, "Options:" | "Arguments:" | "Commands:")
                || !is_entry
                || indent > 6
            {
                continue;
            }
            // "  -c, --config <CONFIG>  Experiment config …" (the text after two spaces), or the
            // text on the next line, indented deeper (clap's layout when the text is long).
            let same_line = spec
                .split_once("  ")
                .is_some_and(|(_, t)| !t.trim().is_empty());
            let next_line = lines.get(i + 1).is_some_and(|n| {
                let t = n.trim_start();
                n.len() - t.len() > indent && !t.is_empty() && !t.starts_with('-')
            });
            assert!(
                same_line || next_line,
                "{cmd:?}: no help text on {line:?}\n{out}"
            );
        }
    }
}

#[test]
fn set_typos_are_blamed_on_set_all_at_once_with_suggestions() {
    let o = comix_in(
        Path::new("."),
        &[
            "config",
            "show",
            "--set",
            "train.td.gama=0.9",
            "--set",
            "agent.hiden=8",
            "--set",
            "env.horizon=30",
        ],
    );
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--set is invalid"), "{err}");
    assert!(
        !err.contains("embedded configs/switch.toml is invalid"),
        "the file is fine: {err}"
    );
    assert!(
        err.contains("--set train.td.gama: unknown key (did you mean train.td.gamma?)"),
        "{err}"
    );
    assert!(
        err.contains("--set agent.hiden: unknown key (did you mean agent.hidden?)"),
        "{err}"
    );

    // In a file, every unknown key at once, with the file named.
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("typos.toml");
    std::fs::write(
        &f,
        "[agent]\nhiden = 8\n[train.optim]\nlr_q = 0.1\nweight_decai = 0.0\n",
    )
    .unwrap();
    let o = comix_in(
        Path::new("."),
        &["config", "show", "--config", f.to_str().unwrap()],
    );
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("typos.toml is invalid"), "{err}");
    for needle in [
        "agent.hiden: unknown key (did you mean agent.hidden?)",
        "train.optim.lr_q: unknown key (did you mean train.optim.lr?)",
        "train.optim.weight_decai: unknown key (did you mean train.optim.weight_decay?)",
    ] {
        assert!(err.contains(needle), "{needle:?} in\n{err}");
    }
}

#[test]
fn an_io_error_prints_its_cause_once() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("config.toml"), "").unwrap();
    let o = comix_in(dir.path(), &["eval", "--checkpoint", "."]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("policy.bin"), "{err}");
    assert_eq!(err.matches("No such file or directory").count(), 1, "{err}");
}

#[test]
fn ctrl_c_stops_a_run_cleanly_with_exit_130_and_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_comix"))
        .args([
            "train",
            "--local",
            "--config",
            "tiny.toml",
            "--quiet",
            "--set",
            "train.env_steps=100000000",
        ])
        .current_dir(dir.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let metrics = dir.path().join("runs/tiny/metrics.jsonl");
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::fs::metadata(&metrics).map_or(true, |m| m.len() == 0) {
        assert!(Instant::now() < deadline, "the run never wrote metrics");
        std::thread::sleep(Duration::from_millis(100));
    }
    // SAFETY: kill(2) on the child we spawned and have not reaped.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < deadline, "no clean stop within 60 s");
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut out = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    assert_eq!(status.code(), Some(130), "{out}");
    assert!(out.contains("interrupted; resume with --resume"), "{out}");
    assert!(dir.path().join("runs/tiny/checkpoint.bin").exists());
}

#[test]
fn sigterm_and_a_doubled_sigint_both_stop_cleanly_with_a_checkpoint() {
    // SIGTERM alone (docker stop); two SIGINTs 20 ms apart (a terminal's Ctrl-C reaching the
    // process group, then the launcher's forwarded one).
    for signals in [&[libc::SIGTERM][..], &[libc::SIGINT, libc::SIGINT][..]] {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_comix"))
            .args([
                "train",
                "--local",
                "--config",
                "tiny.toml",
                "--quiet",
                "--set",
                "train.env_steps=100000000",
            ])
            .current_dir(dir.path())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let metrics = dir.path().join("runs/tiny/metrics.jsonl");
        let deadline = Instant::now() + Duration::from_secs(60);
        while std::fs::metadata(&metrics).map_or(true, |m| m.len() == 0) {
            assert!(Instant::now() < deadline, "the run never wrote metrics");
            std::thread::sleep(Duration::from_millis(100));
        }
        for &sig in signals {
            // SAFETY: kill(2) on the child we spawned and have not reaped.
            unsafe {
                libc::kill(child.id() as libc::pid_t, sig);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        let status = loop {
            if let Some(st) = child.try_wait().unwrap() {
                break st;
            }
            assert!(Instant::now() < deadline, "no clean stop within 60 s");
            std::thread::sleep(Duration::from_millis(50));
        };
        let mut out = String::new();
        child
            .stdout
            .take()
            .unwrap()
            .read_to_string(&mut out)
            .unwrap();
        assert_eq!(status.code(), Some(130), "{signals:?}: {out}");
        assert!(
            out.contains("interrupted; resume with --resume"),
            "{signals:?}: {out}"
        );
        assert!(
            dir.path().join("runs/tiny/checkpoint.bin").exists(),
            "{signals:?}: a checkpoint"
        );
    }
}

/// Run comix on a pseudo-terminal (80 columns) and return everything it wrote there.
fn on_a_terminal(dir: &Path, args: &[&str], no_color: bool) -> String {
    let (mut master, mut slave) = (0, 0);
    let size = libc::winsize {
        ws_row: 24,
        ws_col: 80,
        ws_xpixel: 0,
        ws_ypixel: 0,
    };
    // SAFETY: openpty writes two fds into the given ints; the size struct outlives the call.
    let rc = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            std::ptr::null_mut(),
            std::ptr::null(),
            &size,
        )
    };
    assert_eq!(rc, 0, "openpty");
    // SAFETY: both fds were just opened by openpty and are owned here alone.
    let (master, slave) = unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_comix"));
    cmd.args(args)
        .current_dir(dir)
        .stdin(Stdio::null())
        .stdout(slave.try_clone().unwrap())
        .stderr(slave);
    if no_color {
        cmd.env("NO_COLOR", "1");
    } else {
        cmd.env_remove("NO_COLOR");
    }
    let mut child = cmd.spawn().unwrap();
    drop(cmd);
    let mut reader = std::fs::File::from(master);
    let mut out = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut buf = [0u8; 4096];
    loop {
        match reader.read(&mut buf) {
            Ok(0) | Err(_) => break, // EIO once the child and every copy of the slave are gone
            Ok(k) => out.extend_from_slice(&buf[..k]),
        }
        assert!(Instant::now() < deadline, "no end within 120 s");
    }
    let status = child.wait().unwrap();
    let text = String::from_utf8_lossy(&out).into_owned();
    assert!(status.success(), "{text}");
    text
}

#[test]
fn on_a_terminal_logs_are_coloured_unless_no_color_and_the_bar_stays_one_line() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
    let sgr = |s: &str| {
        s.contains("\x1b[")
            && s.split("\x1b[").skip(1).any(|t| {
                let code: String = t
                    .chars()
                    .take_while(|c| c.is_ascii_digit() || *c == ';')
                    .collect();
                t[code.len()..].starts_with('m')
            })
    };
    let coloured = on_a_terminal(
        dir.path(),
        &[
            "train",
            "--local",
            "--config",
            "tiny.toml",
            "--set",
            "name=a",
        ],
        false,
    );
    assert!(sgr(&coloured), "colours on a terminal:\n{coloured:?}");
    let plain = on_a_terminal(
        dir.path(),
        &[
            "train",
            "--local",
            "--config",
            "tiny.toml",
            "--set",
            "name=b",
        ],
        true,
    );
    assert!(!sgr(&plain), "NO_COLOR: no colour codes:\n{plain:?}");
    // Replay what the terminal got: every INFO line whole, one bar line, nothing wider than 80.
    let mut screen = vt100::Parser::new(200, 80, 0);
    screen.process(plain.as_bytes());
    let contents = screen.screen().contents();
    let lines: Vec<&str> = contents.lines().collect();
    let bars: Vec<&&str> = lines
        .iter()
        .filter(|l| l.starts_with("b ") && l.contains('%'))
        .collect();
    assert_eq!(bars.len(), 1, "one bar line:\n{contents}");
    let evals = lines
        .iter()
        .filter(|l| l.contains("INFO") && l.contains("evaluation"))
        .count();
    assert!(evals >= 1, "{contents}");
    for l in lines.iter().filter(|l| l.contains("INFO")) {
        assert!(
            l.trim_start().starts_with(|c: char| c.is_ascii_digit()),
            "a log line torn: {l:?}\n{contents}"
        );
    }
}

#[test]
fn plots_take_reference_lines_and_group_runs_of_different_lengths() {
    let dir = tempfile::tempdir().unwrap();
    for (name, steps) in [("r_s0", 3), ("r_s1", 5)] {
        let run = dir.path().join(name);
        std::fs::create_dir_all(&run).unwrap();
        let lines: String = (0..steps)
            .map(|i| format!("{{\"kind\":\"eval\",\"env_steps\":{},\"updates\":{i},\"eval/team_return\":{}}}\n", i * 100, i * 10))
            .collect();
        std::fs::write(run.join("metrics.jsonl"), lines).unwrap();
    }
    let o = comix_in(
        dir.path(),
        &[
            "plot",
            "r_s0",
            "r_s1",
            "--group",
            "--x",
            "env-steps",
            "--hline",
            "36",
            "--out",
            "p.png",
        ],
    );
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(out.contains("wrote p.png"), "{out}");
    let png = std::fs::read(dir.path().join("p.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
}

/// The release binary carries no debug info (it was 253 MB unstripped).
#[test]
#[cfg_attr(debug_assertions, ignore = "checks the release profile's binary")]
fn the_release_binary_is_stripped_of_debug_info() {
    let bin = std::fs::read(env!("CARGO_BIN_EXE_comix")).unwrap();
    let names = elf_section_names(&bin);
    assert!(names.iter().any(|n| n == ".text"), "{names:?}");
    // (`.debug_gdb_scripts` is std's pretty-printer hook, not debug info.)
    for debug in [".debug_info", ".debug_line", ".debug_str"] {
        assert!(!names.iter().any(|n| n == debug), "{debug} in {names:?}");
    }
    assert!(bin.len() < 80 << 20, "{} MB", bin.len() >> 20);
}

/// The section names of a 64-bit little-endian ELF file.
fn elf_section_names(elf: &[u8]) -> Vec<String> {
    assert_eq!(&elf[..4], b"\x7fELF");
    let u16_at = |o: usize| u16::from_le_bytes([elf[o], elf[o + 1]]) as usize;
    let u32_at = |o: usize| u32::from_le_bytes(elf[o..o + 4].try_into().unwrap()) as usize;
    let u64_at = |o: usize| u64::from_le_bytes(elf[o..o + 8].try_into().unwrap()) as usize;
    let (shoff, shentsize, shnum, shstrndx) =
        (u64_at(0x28), u16_at(0x3a), u16_at(0x3c), u16_at(0x3e));
    let header = |i: usize| shoff + i * shentsize;
    // sh_name at +0 (u32), sh_offset at +0x18 (u64).
    let strtab = u64_at(header(shstrndx) + 0x18);
    (0..shnum)
        .map(|i| {
            let start = strtab + u32_at(header(i));
            let end = start + elf[start..].iter().position(|&b| b == 0).unwrap();
            String::from_utf8_lossy(&elf[start..end]).into_owned()
        })
        .collect()
}

/// A Predator-Prey config small enough to train in seconds (corner prey: two agents capture).
const TINY_PP: &str = r#"
name = "tinypp"
seed = 3
[env]
kind = "predator_prey"
n_agents = 2
grid = 5
n_prey = 2
view = 1
central_wall = false
horizon = 30
[agent]
hidden = 16
coord_hidden = 16
mixer_hidden = 8
layer_norm = false
[train]
env_steps = 600
n_envs = 2
[train.replay]
batch_size = 4
chunk_len = 2
capacity = 1000
warmup_steps = 100
ratio = 0.05
[eval]
every_episodes = 10
episodes = 4
"#;

#[test]
fn the_seeds_table_judges_predator_prey_on_captures_against_the_random_floor() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("tinypp.toml"), TINY_PP).unwrap();
    let o = comix_in(
        dir.path(),
        &["train", "--local", "--config", "tinypp.toml", "--quiet"],
    );
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    let o = comix_in(
        dir.path(),
        &[
            "summarize",
            "runs/tinypp",
            "--episodes",
            "20",
            "--seed",
            "9",
        ],
    );
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    // "… | random 1.23 (-), 0.40 caught; target ≥ 2.40 caught": SPEC §5, max(4r, r + 2).
    let group_line = out
        .lines()
        .find(|l| l.starts_with("tinypp: "))
        .unwrap_or_else(|| panic!("{out}"));
    let (_, tail) = group_line
        .split_once("| random ")
        .unwrap_or_else(|| panic!("{out}"));
    let number = |s: &str| -> f64 {
        s.trim_start_matches(|c: char| !c.is_ascii_digit())
            .split(|c: char| !(c.is_ascii_digit() || c == '.'))
            .next()
            .and_then(|t| t.parse().ok())
            .unwrap_or_else(|| panic!("no number in {s:?}:\n{out}"))
    };
    let (_, caught) = tail.split_once("), ").unwrap_or_else(|| panic!("{out}"));
    let random = number(caught);
    let target = number(caught.split_once("target ≥").unwrap().1);
    assert!(
        (target - (4.0 * random).max(random + 2.0)).abs() < 0.011,
        "{out}"
    );
    // The final policy's captures are on its own line, and it is judged on them.
    let run_line = out
        .lines()
        .find(|l| l.trim_start().starts_with("seed   3:"))
        .unwrap_or_else(|| panic!("{out}"));
    let final_caught = number(
        run_line
            .split(" / ")
            .nth(2)
            .unwrap_or_else(|| panic!("{out}")),
    );
    assert!(run_line.contains(" caught |"), "{out}");
    let met = out.contains("final at target 1/1");
    assert_eq!(met, final_caught >= target - 0.005, "{out}");
}
