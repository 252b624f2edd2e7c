//! Random rollouts of every env preset, traced by `comix::play::rollout_random` and replayed by the
//! independent rule checker in `comix_tests::trace_check`.
//!
//! The trace streams from the rollout to the checker through a bounded channel (a 16-agent
//! Predator-Prey trace is hundreds of MB), so generation and checking overlap and memory stays
//! flat. Each test also holds the `PlaySummary` to the numbers recomputed from the trace.

use std::io::{self, BufReader, Read, Write};
use std::path::Path;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread;

use anyhow::{Context, Result, anyhow, ensure};
use comix::env::{EnvConfig, PredatorStart, PreyStart, SwitchStarts};
use comix::play::{PlaySummary, RolloutOptions, rollout_random};
use comix_tests::trace_check::{Check, Expect, SWITCH_FIXED_STARTS, TraceReport, check_trace};

/// The `[env]` table of `configs/<rel>`.
fn load(rel: &str) -> Result<EnvConfig> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../configs")
        .join(rel);
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {path:?}"))?;
    let table: toml::Table = toml::from_str(&text).with_context(|| format!("parsing {path:?}"))?;
    let env = table
        .get("env")
        .with_context(|| format!("{path:?} has no [env]"))?;
    env.clone()
        .try_into()
        .with_context(|| format!("{path:?}: [env] is not an EnvConfig"))
}

/// What the checker should hold the trace of `cfg` to, read off the config's fields.
fn expect_for(cfg: &EnvConfig) -> Expect {
    match cfg {
        EnvConfig::Switch(c) => {
            let mut e = Expect::switch(c.n_agents, c.horizon as u64);
            e.step_cost = f64::from(c.step_cost);
            match c.starts {
                SwitchStarts::PerRun => e.same_starts = true,
                SwitchStarts::PerEpisode => e.same_starts = false,
                SwitchStarts::Fixed => {
                    e.same_starts = true;
                    e.fixed_starts = Some(SWITCH_FIXED_STARTS[..c.n_agents].to_vec());
                }
            }
            e
        }
        EnvConfig::PredatorPrey(c) => {
            let side = c.grid as i64;
            let mut e = Expect::predator_prey(
                c.n_agents,
                (side, side),
                c.n_prey,
                c.view as i64,
                c.horizon as u64,
            );
            e.step_cost = f64::from(c.step_cost);
            e.tag_reward = f64::from(c.tag_reward);
            e.capture_reward = f64::from(c.capture_reward);
            e.central_wall = c.central_wall;
            e.stacked_start = c.predator_start == PredatorStart::Stacked;
            e.spawn_excludes_last = c.prey_start == PreyStart::Release;
            e
        }
    }
}

/// `Write` end of the trace pipe: sends 64 KiB chunks.
struct PipeWriter {
    tx: SyncSender<Vec<u8>>,
    buf: Vec<u8>,
}

const CHUNK: usize = 1 << 16;

impl Write for PipeWriter {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        self.buf.extend_from_slice(data);
        if self.buf.len() >= CHUNK {
            self.flush()?;
        }
        Ok(data.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let chunk = std::mem::replace(&mut self.buf, Vec::with_capacity(CHUNK));
        self.tx
            .send(chunk)
            .map_err(|_| io::Error::new(io::ErrorKind::BrokenPipe, "trace checker stopped"))
    }
}

/// `Read` end of the trace pipe: end of input once the writer is dropped.
struct PipeReader {
    rx: Receiver<Vec<u8>>,
    chunk: Vec<u8>,
    pos: usize,
}

impl Read for PipeReader {
    fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
        while self.pos == self.chunk.len() {
            match self.rx.recv() {
                Ok(chunk) => (self.chunk, self.pos) = (chunk, 0),
                Err(_) => return Ok(0),
            }
        }
        let n = out.len().min(self.chunk.len() - self.pos);
        out[..n].copy_from_slice(&self.chunk[self.pos..self.pos + n]);
        self.pos += n;
        Ok(n)
    }
}

/// Plays `episodes` random episodes of `cfg` and checks their trace as it is written.
fn traced_rollout(
    name: &str,
    cfg: &EnvConfig,
    episodes: usize,
    seed: u64,
) -> Result<(PlaySummary, TraceReport)> {
    let expect = expect_for(cfg);
    let (tx, rx) = sync_channel(64);
    let checker = thread::spawn(move || {
        let reader = PipeReader {
            rx,
            chunk: Vec::new(),
            pos: 0,
        };
        check_trace(BufReader::with_capacity(CHUNK, reader), &expect)
    });
    let mut writer = PipeWriter {
        tx,
        buf: Vec::with_capacity(CHUNK),
    };
    let opts = RolloutOptions { episodes, seed };
    let rolled = rollout_random(cfg, &opts, Some(&mut writer as &mut dyn Write), None)
        .and_then(|summary| writer.flush().map(|()| summary));
    drop(writer);
    let checked = checker
        .join()
        .map_err(|_| anyhow!("{name}: trace checker panicked"))?;
    // A checker error explains a broken pipe in the rollout, so it comes first.
    let report = checked.map_err(|e| anyhow!("{name} (seed {seed}): env broke a rule: {e}"))?;
    let summary = rolled.with_context(|| format!("{name}: rollout failed"))?;
    ensure!(
        report.episodes == episodes,
        "{name}: trace has {} episodes, asked for {episodes}",
        report.episodes
    );
    check_summary(name, &summary, &report)?;
    Ok((summary, report))
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * a.abs().max(b.abs()).max(1.0)
}

/// The rollout's summary must be what the trace says.
fn check_summary(name: &str, s: &PlaySummary, r: &TraceReport) -> Result<()> {
    let n = r.returns.len() as f64;
    let mean = r.mean_return();
    let std = (r.returns.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    ensure!(
        s.episodes == r.episodes,
        "{name}: summary episodes {} vs trace {}",
        s.episodes,
        r.episodes
    );
    ensure!(
        close(s.mean_team_return, mean, 1e-4),
        "{name}: summary mean team return {} vs trace {mean}",
        s.mean_team_return
    );
    ensure!(
        close(s.std_team_return, std, 1e-3),
        "{name}: summary std team return {} vs trace {std}",
        s.std_team_return
    );
    ensure!(
        close(s.mean_length, r.mean_length(), 1e-9),
        "{name}: summary mean length {} vs trace {}",
        s.mean_length,
        r.mean_length()
    );
    if r.episode_captures.is_empty() {
        // Switch: success = every agent home = the episode terminated.
        let want = r.success_rate();
        ensure!(
            s.success_rate.is_some_and(|got| close(got, want, 1e-9)),
            "{name}: summary success rate {:?} vs trace {want}",
            s.success_rate
        );
        ensure!(
            s.mean_captures.is_none(),
            "{name}: Switch summary has captures"
        );
    } else {
        let want = r.episode_captures.iter().sum::<usize>() as f64 / n;
        ensure!(
            s.mean_captures.is_some_and(|got| close(got, want, 1e-9)),
            "{name}: summary mean captures {:?} vs trace {want}",
            s.mean_captures
        );
    }
    Ok(())
}

fn switch_run(rel: &str, horizon: usize, episodes: usize) -> Result<()> {
    let cfg = load(rel)?;
    let EnvConfig::Switch(c) = &cfg else {
        anyhow::bail!("{rel} is not a Switch config");
    };
    ensure!(
        c.n_agents == 4 && c.horizon == horizon,
        "{rel}: preset differs from SPEC §1: {c:?}"
    );
    let (summary, report) = traced_rollout(rel, &cfg, episodes, 7)?;
    // y_c is redrawn uniformly at every reset: all three rows show up, none rarely.
    ensure!(
        report.corridor_rows.iter().all(|&k| 4 * k > episodes),
        "{rel}: corridor rows drawn {:?} times over {episodes} episodes",
        report.corridor_rows
    );
    // Random play gets some agents home (docs/design.md "Evaluation and the random floor": ≈ 3 of 4 at T = 500).
    ensure!(report.arrivals > 0, "{rel}: no agent ever arrived");
    eprintln!(
        "{rel}: {} episodes, {} steps, {} arrivals, success {:.3}, mean team return {:.2}, \
         corridor rows {:?}",
        report.episodes,
        report.steps,
        report.arrivals,
        report.success_rate(),
        summary.mean_team_return,
        report.corridor_rows
    );
    Ok(())
}

#[test]
fn switch_thesis_random_episodes_follow_the_rules() -> Result<()> {
    switch_run("switch.toml", 250, 1000)
}

#[test]
fn switch_reference_random_episodes_follow_the_rules() -> Result<()> {
    switch_run("reference/switch.toml", 500, 300)
}

#[test]
fn switch_start_options_follow_the_rules() -> Result<()> {
    let EnvConfig::Switch(base) = load("switch.toml")? else {
        anyhow::bail!("switch.toml is not a Switch config");
    };
    // Per-episode starts: checked without the same-start rule, and they do change.
    let mut c = base.clone();
    c.starts = SwitchStarts::PerEpisode;
    let (_, report) = traced_rollout("switch per_episode", &EnvConfig::Switch(c), 100, 3)?;
    let distinct: std::collections::BTreeSet<_> = report.starts.iter().collect();
    ensure!(
        distinct.len() > 1,
        "per_episode starts never changed over 100 episodes"
    );
    // Fixed starts.
    let mut c = base.clone();
    c.starts = SwitchStarts::Fixed;
    traced_rollout("switch fixed", &EnvConfig::Switch(c), 50, 3)?;
    // Per-run starts come from the seed: different seeds give different cells.
    let mut per_seed = std::collections::BTreeSet::new();
    for seed in 0..8 {
        let (_, report) =
            traced_rollout("switch per_run", &EnvConfig::Switch(base.clone()), 2, seed)?;
        per_seed.insert(report.starts[0].clone());
    }
    ensure!(per_seed.len() > 1, "per_run starts identical for 8 seeds");
    // Fewer agents and a step cost.
    let mut c = base.clone();
    c.n_agents = 2;
    c.step_cost = -0.01;
    traced_rollout("switch 2 agents, step cost", &EnvConfig::Switch(c), 100, 5)?;
    Ok(())
}

#[test]
fn rollouts_are_deterministic_per_seed() -> Result<()> {
    let cfg = load("switch.toml")?;
    let pp = load("predator_prey_4.toml")?;
    for (name, cfg) in [("switch", cfg), ("predator_prey_4", pp)] {
        let opts = RolloutOptions {
            episodes: 3,
            seed: 11,
        };
        let mut a = Vec::new();
        let mut b = Vec::new();
        rollout_random(&cfg, &opts, Some(&mut a as &mut dyn Write), None)?;
        rollout_random(&cfg, &opts, Some(&mut b as &mut dyn Write), None)?;
        ensure!(
            !a.is_empty() && a == b,
            "{name}: same seed gave different traces"
        );
    }
    Ok(())
}

/// docs/design.md "Environments" presets: (file, agents, grid, view, central wall, spawn rule).
const PP_PRESETS: [(&str, usize, usize, usize, bool, PreyStart); 6] = [
    ("predator_prey_4.toml", 4, 16, 3, false, PreyStart::Uniform),
    ("predator_prey_8.toml", 8, 18, 3, false, PreyStart::Uniform),
    (
        "predator_prey_16.toml",
        16,
        20,
        3,
        false,
        PreyStart::Uniform,
    ),
    (
        "reference/predator_prey_4.toml",
        4,
        12,
        2,
        true,
        PreyStart::Release,
    ),
    (
        "reference/predator_prey_8.toml",
        8,
        14,
        2,
        true,
        PreyStart::Release,
    ),
    (
        "reference/predator_prey_16.toml",
        16,
        16,
        2,
        true,
        PreyStart::Release,
    ),
];

fn pp_run(index: usize, episodes: usize) -> Result<()> {
    let (rel, n_agents, grid, view, central_wall, prey_start) = PP_PRESETS[index];
    let cfg = load(rel)?;
    let EnvConfig::PredatorPrey(c) = &cfg else {
        anyhow::bail!("{rel} is not a Predator-Prey config");
    };
    ensure!(
        (c.n_agents, c.grid, c.view, c.central_wall, c.prey_start)
            == (n_agents, grid, view, central_wall, prey_start)
            && (c.n_prey, c.horizon, c.predator_start) == (16, 500, PredatorStart::Stacked),
        "{rel}: preset differs from SPEC §1: {c:?}"
    );
    let (summary, report) = traced_rollout(rel, &cfg, episodes, 1 + index as u64)?;
    ensure!(
        report.captures > 0 && report.tags > 0,
        "{rel}: no capture or no tag in {episodes} episodes"
    );
    // The stacked start cell is redrawn every reset.
    let cells: std::collections::BTreeSet<_> = report.starts.iter().map(|s| s[0]).collect();
    ensure!(
        cells.len() > 1,
        "{rel}: the predators started on one cell in every episode"
    );
    // Uniform spawns reach the last row/column; release spawns never do (checked per line).
    let last = (grid - 1) as i64;
    let edge = report
        .prey_starts
        .iter()
        .flatten()
        .any(|&(x, y)| x == last || y == last);
    ensure!(
        edge == (prey_start == PreyStart::Uniform),
        "{rel}: prey start on the last row/column: {edge}, spawn rule {prey_start:?}"
    );
    // Prey move uniformly over the 5 actions (checked where none is blocked).
    let moves = report.prey_open_moves;
    let total: usize = moves.iter().sum();
    ensure!(
        total >= 10_000
            && moves
                .iter()
                .all(|&k| (k as f64 / total as f64 - 0.2).abs() < 0.02),
        "{rel}: prey moves in the open by action {moves:?} are not uniform"
    );
    eprintln!(
        "{rel}: {} episodes, {} steps, captures {} ({:.2}/episode), tags {}, mean team return {:.1}",
        report.episodes,
        report.steps,
        report.captures,
        summary.mean_captures.unwrap_or(f64::NAN),
        report.tags,
        summary.mean_team_return
    );
    Ok(())
}

#[test]
fn predator_prey_4_random_episodes_follow_the_rules() -> Result<()> {
    pp_run(0, 50)
}

#[test]
fn predator_prey_8_random_episodes_follow_the_rules() -> Result<()> {
    pp_run(1, 50)
}

#[test]
fn predator_prey_16_random_episodes_follow_the_rules() -> Result<()> {
    pp_run(2, 50)
}

#[test]
fn reference_predator_prey_4_random_episodes_follow_the_rules() -> Result<()> {
    pp_run(3, 50)
}

#[test]
fn reference_predator_prey_8_random_episodes_follow_the_rules() -> Result<()> {
    pp_run(4, 50)
}

#[test]
fn reference_predator_prey_16_random_episodes_follow_the_rules() -> Result<()> {
    pp_run(5, 50)
}

#[test]
fn predator_prey_options_follow_the_rules() -> Result<()> {
    let EnvConfig::PredatorPrey(base) = load("predator_prey_4.toml")? else {
        anyhow::bail!("predator_prey_4.toml is not a Predator-Prey config");
    };
    let mut c = base.clone();
    c.predator_start = PredatorStart::Scattered;
    c.central_wall = true;
    c.step_cost = -0.01;
    c.tag_reward = 0.01;
    c.capture_reward = 3.0;
    c.horizon = 200;
    traced_rollout(
        "predator_prey_4 scattered, wall, step cost, other rewards",
        &EnvConfig::PredatorPrey(c),
        20,
        9,
    )?;
    // A small crowded map where captures and full clear-outs happen.
    let mut c = base;
    c.grid = 6;
    c.n_agents = 8;
    c.n_prey = 3;
    c.view = 1;
    c.horizon = 300;
    let (_, report) = traced_rollout("predator_prey 6×6", &EnvConfig::PredatorPrey(c), 40, 4)?;
    ensure!(
        report.terminated > 0,
        "no 6×6 episode cleared all prey ({} captures)",
        report.captures
    );
    Ok(())
}

/// A real trace of `cfg`, as lines.
fn trace_lines(cfg: &EnvConfig, episodes: usize, seed: u64) -> Result<Vec<String>> {
    let mut buf = Vec::new();
    let opts = RolloutOptions { episodes, seed };
    rollout_random(cfg, &opts, Some(&mut buf as &mut dyn Write), None)?;
    Ok(String::from_utf8(buf)?.lines().map(str::to_owned).collect())
}

/// Line `line` (1-based) of `lines` edited by `edit`; the checker must reject it there with `want`.
fn assert_caught(
    name: &str,
    cfg: &EnvConfig,
    lines: &[String],
    line: usize,
    want: Check,
    edit: impl FnOnce(&mut serde_json::Value),
) -> Result<()> {
    let mut bad = lines.to_vec();
    let mut v: serde_json::Value = serde_json::from_str(&bad[line - 1])?;
    edit(&mut v);
    bad[line - 1] = v.to_string();
    match check_trace(bad.join("\n").as_bytes(), &expect_for(cfg)) {
        Err(e) if e.line == line && e.check == want => Ok(()),
        other => Err(anyhow!(
            "{name}: corrupted line {line} ({want:?}) gave {other:?}"
        )),
    }
}

#[test]
fn corrupted_real_traces_are_rejected() -> Result<()> {
    let sw = load("switch.toml")?;
    let lines = trace_lines(&sw, 2, 21)?;
    check_trace(lines.join("\n").as_bytes(), &expect_for(&sw))?;
    let line = 12;
    assert_caught("switch", &sw, &lines, line, Check::Obs, |v| {
        v["obs"][3][4] = serde_json::json!(v["obs"][3][4].as_f64().unwrap_or(0.0) + 0.5)
    })?;
    assert_caught("switch", &sw, &lines, line, Check::Reward, |v| {
        v["rewards"][1] = serde_json::json!(v["rewards"][1].as_f64().unwrap_or(0.0) + 1.0)
    })?;
    assert_caught("switch", &sw, &lines, line, Check::Done, |v| {
        v["done"][2] = serde_json::json!(!v["done"][2].as_bool().unwrap_or(false))
    })?;
    assert_caught("switch", &sw, &lines, line, Check::Position, |v| {
        v["agents"][0] = serde_json::json!([3, 3])
    })?;
    assert_caught("switch", &sw, &lines, 1, Check::Walls, |v| {
        v["walls"] = serde_json::json!([])
    })?;

    let pp = load("reference/predator_prey_4.toml")?;
    let lines = trace_lines(&pp, 1, 22)?;
    check_trace(lines.join("\n").as_bytes(), &expect_for(&pp))?;
    let line = 40;
    let v: serde_json::Value = serde_json::from_str(&lines[line - 1])?;
    let p = (0..16)
        .find(|&p| !v["prey"][p].is_null())
        .context("no live prey")?;
    let (x, y) = (
        v["prey"][p][0].as_i64().unwrap_or(0),
        v["prey"][p][1].as_i64().unwrap_or(0),
    );
    // Two cells away along the free ring (x or y ∈ {0,1,2,9,10,11} keeps it off the wall block).
    let far = if x <= 2 {
        [x, (y + 2) % 12]
    } else {
        [(x + 2) % 12, y]
    };
    assert_caught("pp", &pp, &lines, line, Check::PreyMove, |v| {
        v["prey"][p] = serde_json::json!(far)
    })?;
    assert_caught("pp", &pp, &lines, line, Check::Obs, |v| {
        let o = &mut v["obs"][2][2 + 25 + 12];
        *o = serde_json::json!(1.0 - o.as_f64().unwrap_or(0.0))
    })?;
    assert_caught("pp", &pp, &lines, line, Check::Reward, |v| {
        v["rewards"][0] = serde_json::json!(v["rewards"][0].as_f64().unwrap_or(0.0) + 0.1)
    })?;
    assert_caught("pp", &pp, &lines, line, Check::Done, |v| {
        v["done"][3] = serde_json::json!(!v["done"][3].as_bool().unwrap_or(false))
    })?;
    assert_caught("pp", &pp, &lines, line, Check::Position, |v| {
        v["agents"][1] = serde_json::json!([12, 0])
    })?;
    Ok(())
}
