//! `comix sweep`: configs × `--set-grid` values × seeds, each run one `comix train` child
//! process, at most `--jobs` at once (docs/design.md "Sweeps"). What a run needs is read from
//! its directory alone — finished: skipped; a checkpoint: resumed; nothing: started — so the
//! same command continues a sweep that was stopped. It ends with the seeds table of
//! `comix summarize`.

use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::Context;
use comix::config::Config;
use learner::checkpoint::{CHECKPOINT_FILE, POLICY_FILE};
use learner::core::TrainSummary;
use learner::summarize::{SummarizeOptions, Target, group_runs, summarize_run};

use crate::cli::SweepArgs;
use crate::cmd::cluster::{interrupt, spawn_logged};
use crate::cmd::common::stop_flag;
use crate::cmd::summarize::{print_group, print_heading, print_run};

/// The most runs one sweep plans (a typo in a grid should not start ten thousand).
const MAX_RUNS: usize = 1000;

/// The log each run's `comix train` writes into its directory (appended on resume).
const LOG_FILE: &str = "sweep.log";

/// One `--set-grid key=a,b,c`.
#[derive(Clone, Debug, PartialEq)]
struct Grid {
    key: String,
    values: Vec<String>,
}

/// `0..3`, `1..=5` or `0,4,7`.
fn parse_seeds(text: &str) -> anyhow::Result<Vec<u64>> {
    let bad =
        || format!("--seeds {text}: expected a range like 0..3 or 1..=5, or a list like 0,4,7");
    let seeds: Vec<u64> = if let Some((a, b)) = text.split_once("..=") {
        let (a, b): (u64, u64) = (
            a.trim().parse().with_context(bad)?,
            b.trim().parse().with_context(bad)?,
        );
        (a..=b).collect()
    } else if let Some((a, b)) = text.split_once("..") {
        let (a, b): (u64, u64) = (
            a.trim().parse().with_context(bad)?,
            b.trim().parse().with_context(bad)?,
        );
        (a..b).collect()
    } else {
        text.split(',')
            .map(|s| s.trim().parse::<u64>())
            .collect::<Result<_, _>>()
            .with_context(bad)?
    };
    anyhow::ensure!(!seeds.is_empty(), "--seeds {text}: no seed in it");
    let mut unique = seeds.clone();
    unique.sort_unstable();
    unique.dedup();
    anyhow::ensure!(unique.len() == seeds.len(), "--seeds {text}: a seed twice");
    Ok(seeds)
}

/// `key=a,b,c`; `seed` and `name` belong to `--seeds` and to the configs.
fn parse_grid(text: &str) -> anyhow::Result<Grid> {
    let (key, values) = text
        .split_once('=')
        .with_context(|| format!("--set-grid {text}: expected KEY=A,B,..."))?;
    let key = key.trim().to_string();
    anyhow::ensure!(
        key != "seed" && key != "name",
        "--set-grid {text}: use --seeds for seeds; run names come from the configs"
    );
    let values: Vec<String> = values.split(',').map(|v| v.trim().to_string()).collect();
    anyhow::ensure!(
        !key.is_empty() && values.iter().all(|v| !v.is_empty()),
        "--set-grid {text}: an empty key or value"
    );
    Ok(Grid { key, values })
}

/// Every combination of the grids' values, as `(key, value)` lists in grid order; one empty
/// combination without grids.
fn grid_points(grids: &[Grid]) -> Vec<Vec<(String, String)>> {
    grids.iter().fold(vec![Vec::new()], |points, g| {
        points
            .iter()
            .flat_map(|p| {
                g.values.iter().map(move |v| {
                    let mut q = p.clone();
                    q.push((g.key.clone(), v.clone()));
                    q
                })
            })
            .collect()
    })
}

/// A combination's part of a run name (run names are `[A-Za-z0-9_-]`): `_td-advantage_alpha-0p5`
/// per grid key, the key without a leading `train.` and with `-` for `.`, the value with `p`
/// for `.` and `-` for any other character outside the set.
fn point_tag(point: &[(String, String)]) -> String {
    let clean = |s: &str, dot: char| -> String {
        s.chars()
            .map(|c| match c {
                '.' => dot,
                c if c.is_ascii_alphanumeric() || c == '_' || c == '-' => c,
                _ => '-',
            })
            .collect()
    };
    point
        .iter()
        .map(|(k, v)| {
            let key = k.strip_prefix("train.").unwrap_or(k);
            format!("_{}-{}", clean(key, '-'), clean(v, 'p'))
        })
        .collect()
}

/// One run of the sweep.
#[derive(Clone, Debug)]
struct Planned {
    /// `<config name><grid tag>_s<seed>`: `comix summarize` groups by the part before `_s`.
    name: String,
    dir: PathBuf,
    config_file: Option<PathBuf>,
    /// `--set`s of the sweep and the combination (not the seed and name).
    set: Vec<String>,
    seed: u64,
    /// The resolved config, to check a directory holds this run and no other.
    config: Config,
}

/// What a run's directory says is left to do.
#[derive(Clone, Debug, PartialEq)]
enum State {
    /// `summary.json` of a run that spent its budget, and its `policy.bin`.
    Done,
    /// A checkpoint to continue from.
    Resume,
    /// Nothing yet (or only a run that never reached a checkpoint).
    Start,
    /// The directory holds a run of another config: left alone.
    Conflict(String),
}

impl State {
    fn of(run: &Planned) -> Self {
        let cfg_path = run.dir.join("config.toml");
        if let Ok(text) = std::fs::read_to_string(&cfg_path) {
            match Config::from_toml_str(&text, &cfg_path, &[]) {
                Ok(held) if held == run.config => {}
                Ok(_) => {
                    return State::Conflict(format!(
                        "{} holds a run of another config (remove it, or give the sweep other --set values)",
                        run.dir.display()
                    ));
                }
                Err(e) => return State::Conflict(format!("{e:#}")),
            }
        }
        let summary = std::fs::read_to_string(run.dir.join("summary.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<TrainSummary>(&t).ok());
        match summary {
            Some(s) if !s.interrupted && run.dir.join(POLICY_FILE).exists() => State::Done,
            _ if run.dir.join(CHECKPOINT_FILE).exists() => State::Resume,
            _ => State::Start,
        }
    }

    fn word(&self) -> &'static str {
        match self {
            State::Done => "finished, skipped",
            State::Resume => "resume",
            State::Start => "start",
            State::Conflict(_) => "conflict, left alone",
        }
    }
}

/// Configs × grid combinations × seeds, each resolved (so that a bad key fails before any run
/// starts) and named.
fn plan(args: &SweepArgs) -> anyhow::Result<Vec<Planned>> {
    let seeds = parse_seeds(&args.seeds)?;
    let grids: Vec<Grid> = args
        .set_grid
        .iter()
        .map(|g| parse_grid(g))
        .collect::<Result<_, _>>()?;
    let configs: Vec<Option<PathBuf>> = if args.config.is_empty() {
        vec![None]
    } else {
        args.config.iter().cloned().map(Some).collect()
    };
    let points = grid_points(&grids);
    let total = configs.len() * points.len() * seeds.len();
    anyhow::ensure!(
        total <= MAX_RUNS,
        "the sweep has {total} runs, more than {MAX_RUNS}: fewer configs, values or seeds"
    );
    let mut runs: Vec<Planned> = Vec::with_capacity(total);
    for file in &configs {
        for point in &points {
            let mut set = args.set.clone();
            set.extend(point.iter().map(|(k, v)| format!("{k}={v}")));
            let base = crate::load_config(file.as_deref(), &set)?;
            for &seed in &seeds {
                let name = format!("{}{}_s{seed}", base.name, point_tag(point));
                let mut full = set.clone();
                full.push(format!("seed={seed}"));
                full.push(format!("name={name}"));
                let config = crate::load_config(file.as_deref(), &full)?;
                if let Some(other) = runs.iter().find(|r| r.name == name) {
                    anyhow::bail!(
                        "two runs of the sweep are both named {name} ({} and {}): give the configs different names",
                        other
                            .config_file
                            .as_deref()
                            .map_or("the default".into(), |p| p.display().to_string()),
                        file.as_deref()
                            .map_or("the default".into(), |p| p.display().to_string()),
                    );
                }
                runs.push(Planned {
                    dir: args.runs.join(&name),
                    name,
                    config_file: file.clone(),
                    set: set.clone(),
                    seed,
                    config,
                });
            }
        }
    }
    Ok(runs)
}

/// A loopback endpoint with a port nobody holds now (a cluster run's learner).
fn free_endpoint() -> anyhow::Result<String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(format!("tcp/127.0.0.1:{}", l.local_addr()?.port()))
}

/// The `comix train` arguments that start or resume `run`.
fn train_args(run: &Planned, state: &State, args: &SweepArgs) -> anyhow::Result<Vec<String>> {
    let mut a: Vec<String> = vec!["train".into(), "--quiet".into()];
    match args.actors {
        Some(n) => a.extend([
            "--actors".into(),
            n.to_string(),
            "--listen".into(),
            free_endpoint()?,
        ]),
        None => a.push("--local".into()),
    }
    if *state == State::Resume {
        a.extend(["--resume".into(), run.dir.to_string_lossy().into_owned()]);
        return Ok(a);
    }
    if let Some(f) = &run.config_file {
        a.extend(["--config".into(), f.to_string_lossy().into_owned()]);
    }
    for s in &run.set {
        a.extend(["--set".into(), s.clone()]);
    }
    a.extend([
        "--set".into(),
        format!("name={}", run.name),
        "--seed".into(),
        run.seed.to_string(),
        "--runs".into(),
        args.runs.to_string_lossy().into_owned(),
        // Only a run that never reached a checkpoint is started in a directory that exists.
        "--overwrite".into(),
    ]);
    Ok(a)
}

/// One run in progress.
struct Running {
    index: usize,
    child: Child,
    started: Instant,
}

/// How the runs went.
#[derive(Default)]
struct Tally {
    finished: Vec<usize>,
    failed: Vec<(usize, String)>,
    interrupted: Vec<usize>,
}

/// The sweep's loop: start runs while slots are free, reap the ones that end, stop cleanly on
/// Ctrl-C (every run in progress leaves a checkpoint).
struct Sweep<'a> {
    runs: &'a [Planned],
    args: &'a SweepArgs,
    exe: PathBuf,
    queue: std::collections::VecDeque<(usize, State)>,
    running: Vec<Running>,
    tally: Tally,
}

impl<'a> Sweep<'a> {
    fn launch(&mut self, index: usize, state: &State) -> anyhow::Result<()> {
        let run = &self.runs[index];
        std::fs::create_dir_all(&run.dir)
            .with_context(|| format!("creating {}", run.dir.display()))?;
        let log_path = run.dir.join(LOG_FILE);
        let log = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?;
        let a = train_args(run, state, self.args)?;
        let child = spawn_logged(&self.exe, &a, Some(log), true)?;
        println!(
            "{}: {} (log {})",
            run.name,
            state.word(),
            log_path.display()
        );
        self.running.push(Running {
            index,
            child,
            started: Instant::now(),
        });
        Ok(())
    }

    /// Reap every child that has ended; report each.
    fn reap(&mut self) -> anyhow::Result<()> {
        let mut k = 0;
        while k < self.running.len() {
            let Some(status) = self.running[k].child.try_wait()? else {
                k += 1;
                continue;
            };
            let r = self.running.swap_remove(k);
            let run = &self.runs[r.index];
            let secs = r.started.elapsed().as_secs_f64();
            if status.success() {
                println!(
                    "{}: finished in {secs:.0} s{}",
                    run.name,
                    final_line(&run.dir)
                );
                self.tally.finished.push(r.index);
            } else if status.code() == Some(i32::from(crate::EXIT_INTERRUPTED)) {
                println!(
                    "{}: interrupted after {secs:.0} s (a checkpoint to resume from)",
                    run.name
                );
                self.tally.interrupted.push(r.index);
            } else {
                let why = format!(
                    "exited with {status} (see {})",
                    run.dir.join(LOG_FILE).display()
                );
                println!("{}: {why}", run.name);
                self.tally.failed.push((r.index, why));
            }
        }
        Ok(())
    }

    fn drive(mut self) -> anyhow::Result<Tally> {
        let stop = stop_flag()?;
        let mut forwarded = false;
        loop {
            if stop.load(Ordering::Relaxed) && !forwarded {
                forwarded = true;
                self.queue.clear();
                for r in &self.running {
                    interrupt(&r.child);
                }
            }
            while self.running.len() < self.args.jobs.max(1)
                && let Some((index, state)) = self.queue.pop_front()
            {
                if let Err(e) = self.launch(index, &state) {
                    println!("{}: could not start: {e:#}", self.runs[index].name);
                    self.tally.failed.push((index, format!("{e:#}")));
                }
            }
            self.reap()?;
            if self.running.is_empty() && self.queue.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        Ok(self.tally)
    }
}

/// `, final R / H % home` from a finished run's `summary.json`.
fn final_line(dir: &Path) -> String {
    let summary = std::fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<TrainSummary>(&t).ok());
    match summary.and_then(|s| s.final_eval) {
        Some(ev) => format!(
            ", final {:.2}{}",
            ev.mean_team_return,
            ev.success_rate
                .map_or(String::new(), |s| format!(" / {:.0} % home", 100.0 * s))
        ),
        None => String::new(),
    }
}

pub(crate) fn run(args: SweepArgs) -> anyhow::Result<()> {
    let runs = plan(&args)?;
    let states: Vec<State> = runs.iter().map(State::of).collect();
    let count = |f: fn(&State) -> bool| states.iter().filter(|s| f(s)).count();
    println!(
        "sweep: {} runs ({} to start, {} to resume, {} finished), {} at once, {}",
        runs.len(),
        count(|s| *s == State::Start),
        count(|s| *s == State::Resume),
        count(|s| *s == State::Done),
        args.jobs.max(1),
        args.actors.map_or("one process each".into(), |n| format!(
            "a cluster of {n} actors each"
        )),
    );
    for (run, state) in runs.iter().zip(&states) {
        if args.dry_run || matches!(state, State::Conflict(_) | State::Done) {
            println!("  {}: {}", run.name, state.word());
        }
        if let State::Conflict(why) = state {
            println!("    {why}");
        }
    }
    if args.dry_run {
        return Ok(());
    }
    let sweep = Sweep {
        runs: &runs,
        args: &args,
        exe: std::env::current_exe().context("locating the comix binary")?,
        queue: states
            .iter()
            .enumerate()
            .filter(|(_, s)| matches!(s, State::Start | State::Resume))
            .map(|(i, s)| (i, s.clone()))
            .collect(),
        running: Vec::new(),
        tally: Tally::default(),
    };
    let tally = sweep.drive()?;
    let conflicts = count(|s| matches!(s, State::Conflict(_)));
    if !args.no_summary {
        summarize(&runs, &args);
    }
    if !tally.interrupted.is_empty() {
        println!(
            "{} runs interrupted: the same command resumes them",
            tally.interrupted.len()
        );
        return Err(crate::Interrupted.into());
    }
    anyhow::ensure!(
        tally.failed.is_empty() && conflicts == 0,
        "{} runs failed and {conflicts} were left alone: {}",
        tally.failed.len(),
        tally
            .failed
            .iter()
            .map(|(i, why)| format!("{}: {why}", runs[*i].name))
            .collect::<Vec<_>>()
            .join("; ")
    );
    Ok(())
}

/// The seeds table over the sweep's finished runs.
fn summarize(runs: &[Planned], args: &SweepArgs) {
    let opts = SummarizeOptions {
        episodes: args.episodes,
        seed: args.eval_seed,
        target: Target {
            team_return: args.target_return,
            success: args.target_success,
        },
    };
    let reports: Vec<_> = runs
        .iter()
        .filter(|r| State::of(r) == State::Done)
        .filter_map(|r| match summarize_run(&r.dir, &opts) {
            Ok(rep) => Some(rep),
            Err(e) => {
                eprintln!("skipping {}: {:#}", r.dir.display(), anyhow::Error::from(e));
                None
            }
        })
        .collect();
    if reports.is_empty() {
        return;
    }
    match group_runs(reports, &opts) {
        Ok(groups) => {
            print_heading(&opts);
            for g in &groups {
                print_group(g);
                for r in &g.runs {
                    print_run(r);
                }
            }
        }
        Err(e) => eprintln!("the seeds table: {:#}", anyhow::Error::from(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_parse_as_ranges_and_lists_and_bad_ones_are_named() {
        assert_eq!(parse_seeds("0..3").unwrap(), vec![0, 1, 2]);
        assert_eq!(parse_seeds("1..=3").unwrap(), vec![1, 2, 3]);
        assert_eq!(parse_seeds("4, 0,7").unwrap(), vec![4, 0, 7]);
        for bad in ["3..3", "a..b", "1,,2", "1,1", ""] {
            let err = parse_seeds(bad).unwrap_err().to_string();
            assert!(err.contains("--seeds"), "{bad}: {err}");
        }
    }

    #[test]
    fn grids_multiply_and_tag_run_names() {
        let grids = vec![
            parse_grid("train.coord.loss=optout,inverse").unwrap(),
            parse_grid("agent.share = none, all ,coord").unwrap(),
        ];
        let points = grid_points(&grids);
        assert_eq!(points.len(), 6);
        assert_eq!(
            point_tag(&points[5]),
            "_coord-loss-inverse_agent-share-coord"
        );
        assert_eq!(
            point_tag(&[("train.td.n_step".into(), "0.5/b c".into())]),
            "_td-n_step-0p5-b-c"
        );
        assert_eq!(grid_points(&[]), vec![Vec::<(String, String)>::new()]);
        for bad in ["seed=1,2", "name=a", "x", "k=a,,b", "=a"] {
            assert!(parse_grid(bad).is_err(), "{bad}");
        }
    }
}
