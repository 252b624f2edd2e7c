//! Independent replay of JSON-lines episode traces against the Switch and Predator-Prey rules.
//!
//! The rules are re-derived from docs/design.md "Environments", "Switch", "Predator-Prey", not from the
//! code in `comix::env`, so that a bug there shows up as a disagreement here. [`check_trace`]
//! reads a trace line by line, re-simulates every step from the previous line's state and the
//! logged actions, and stops at the first line that disagrees, naming the line, episode, step,
//! the quantity and the expected and logged values ([`TraceError`]). Randomness (corridor row,
//! start cells, prey moves) cannot be replayed, so for those the checker verifies that the
//! logged outcome is one the rules allow and then continues from it.
//!
//! Trace schema (one JSON object per line):
//! * reset: `{"kind":"reset","episode":e,"env":"switch"|"predator_prey","t":0,"horizon":T,
//!   "grid":[W,H],"walls":[[x,y],…],"agents":[[x,y],…],"obs":[[…],…]}` plus `"goals"` (Switch)
//!   or `"prey"` (Predator-Prey);
//! * step: `{"kind":"step","episode":e,"t":t,"actions":[…],"agents":[[x,y],…],"rewards":[…],
//!   "done":[…],"terminated":b,"truncated":b,"obs":[[…],…]}` plus `"prey":[[x,y] or null,…]`
//!   (Predator-Prey). `t` counts the steps taken, positions are after the step.

use std::fmt;
use std::io::BufRead;

use serde::Deserialize;

/// A grid cell `(x, y)`; signed so that a logged position outside the grid can be reported.
pub type Cell = (i64, i64);

/// Switch goals ("switches") of agents 0..3 (docs/design.md "Switch"): each agent must cross to the other room.
pub const SWITCH_GOALS: [Cell; 4] = [(6, 0), (0, 0), (6, 2), (0, 2)];

/// Switch start cells of agents 0..3 when starts are not random (`random_init=False`, docs/design.md "Switch").
pub const SWITCH_FIXED_STARTS: [Cell; 4] = [(1, 0), (5, 0), (1, 2), (5, 2)];

/// Switch grid: 7 columns × 3 rows.
pub const SWITCH_GRID: (i64, i64) = (7, 3);

/// Capture reward paid to every agent on a neighbour cell of a captured prey, by default (docs/design.md "Predator-Prey").
pub const CAPTURE_REWARD: f64 = 5.0;

/// Tag reward paid to every agent standing on a live prey at its turn, by default (docs/design.md "Predator-Prey").
pub const TAG_REWARD: f64 = 0.1;

/// Displacement of an action (docs/design.md "Environments"): 0 = x+1, 1 = y−1, 2 = x−1, 3 = y+1, 4 = stay.
pub fn action_delta(action: i64) -> Option<Cell> {
    match action {
        0 => Some((1, 0)),
        1 => Some((0, -1)),
        2 => Some((-1, 0)),
        3 => Some((0, 1)),
        4 => Some((0, 0)),
        _ => None,
    }
}

/// Python's `round(v, 2)` on a double.
///
/// Python rounds the *exact* binary value half-to-even at the second decimal and converts the
/// result back to the nearest double. Here `v = m·2^e` exactly, `100·v` is rounded half-even on
/// the integers and `q / 100` is one correctly rounded IEEE division, which is the same double.
/// Exact for |v| < 2^46 (far beyond any value an env produces).
pub fn round2(v: f64) -> f64 {
    if !v.is_finite() || v == 0.0 {
        return v;
    }
    let bits = v.to_bits();
    let biased_exp = ((bits >> 52) & 0x7ff) as i32;
    let fraction = bits & ((1u64 << 52) - 1);
    let (mantissa, exp) = if biased_exp == 0 {
        (fraction, -1074)
    } else {
        (fraction | (1u64 << 52), biased_exp - 1075)
    };
    if exp >= 0 {
        // |v| ≥ 2^52: already an integer.
        return v;
    }
    let shift = exp.unsigned_abs();
    let scaled = u128::from(mantissa) * 100; // 100·|v| = scaled / 2^shift, scaled < 2^60
    let q = if shift >= 127 {
        0
    } else {
        let q = scaled >> shift;
        let rem = scaled & ((1u128 << shift) - 1);
        let half = 1u128 << (shift - 1);
        if rem > half || (rem == half && q & 1 == 1) {
            q + 1
        } else {
            q
        }
    };
    // q < 2^53 in the documented range, so the conversion is exact.
    let r = q as f64 / 100.0;
    if v < 0.0 { -r } else { r }
}

/// Which environment a trace comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EnvKind {
    /// Switch (docs/design.md "Switch"), `"env":"switch"`.
    Switch,
    /// Predator-Prey (docs/design.md "Predator-Prey"), `"env":"predator_prey"`.
    PredatorPrey,
}

impl EnvKind {
    /// The `"env"` string of a reset line.
    pub fn trace_name(self) -> &'static str {
        match self {
            EnvKind::Switch => "switch",
            EnvKind::PredatorPrey => "predator_prey",
        }
    }
}

/// What the preset promises; the checker holds the trace to it.
#[derive(Debug, Clone, PartialEq)]
pub struct Expect {
    /// The environment the trace must come from.
    pub env: EnvKind,
    /// Number of agents n: the length of every per-agent array of a line.
    pub n_agents: usize,
    /// Grid width W and height H (Switch: always 7×3).
    pub grid: (i64, i64),
    /// Episode limit T.
    pub horizon: u64,
    /// Reward of every not-done agent on a step without arrival (Switch) / added to every agent
    /// every step (Predator-Prey).
    pub step_cost: f64,
    /// Switch: the start cells are the same in every episode of the trace (per-run starts).
    pub same_starts: bool,
    /// Switch: the start cells must be exactly these (non-random starts).
    pub fixed_starts: Option<Vec<Cell>>,
    /// Predator-Prey: paid per agent on a live prey (`env.tag_reward`).
    pub tag_reward: f64,
    /// Predator-Prey: paid per agent around a captured prey (`env.capture_reward`).
    pub capture_reward: f64,
    /// Predator-Prey: number of prey.
    pub n_prey: usize,
    /// Predator-Prey: view radius v (view side 2v+1).
    pub view: i64,
    /// Predator-Prey: solid block `3 ≤ x < W−3, 3 ≤ y < H−3` of walls (release rule: only when
    /// W ≥ 8 and H ≥ 8).
    pub central_wall: bool,
    /// Predator-Prey: all agents start on one cell; otherwise (scattered) on distinct cells.
    pub stacked_start: bool,
    /// Predator-Prey: agent and prey start cells are drawn from `0..W−1 × 0..H−1` (the
    /// release's draw never picks the last column or row).
    pub spawn_excludes_last: bool,
}

impl Expect {
    /// Switch with per-run random starts and no step cost.
    pub fn switch(n_agents: usize, horizon: u64) -> Self {
        Self {
            env: EnvKind::Switch,
            n_agents,
            grid: SWITCH_GRID,
            horizon,
            step_cost: 0.0,
            same_starts: true,
            fixed_starts: None,
            tag_reward: TAG_REWARD,
            capture_reward: CAPTURE_REWARD,
            n_prey: 0,
            view: 0,
            central_wall: false,
            stacked_start: false,
            spawn_excludes_last: false,
        }
    }

    /// Predator-Prey with stacked starts, no central wall and no step cost.
    pub fn predator_prey(
        n_agents: usize,
        grid: (i64, i64),
        n_prey: usize,
        view: i64,
        horizon: u64,
    ) -> Self {
        Self {
            env: EnvKind::PredatorPrey,
            n_agents,
            grid,
            horizon,
            step_cost: 0.0,
            same_starts: false,
            fixed_starts: None,
            tag_reward: TAG_REWARD,
            capture_reward: CAPTURE_REWARD,
            n_prey,
            view,
            central_wall: false,
            stacked_start: true,
            spawn_excludes_last: false,
        }
    }

    /// Observation length per agent.
    pub fn obs_dim(&self) -> usize {
        match self.env {
            EnvKind::Switch => 5,
            EnvKind::PredatorPrey => {
                let s = (2 * self.view + 1) as usize;
                2 + 3 * s * s
            }
        }
    }

    fn validate(&self) -> Result<(), String> {
        if self.horizon == 0 {
            return Err("horizon must be ≥ 1".into());
        }
        if self.n_agents == 0 {
            return Err("n_agents must be ≥ 1".into());
        }
        match self.env {
            EnvKind::Switch => {
                if self.grid != SWITCH_GRID {
                    return Err(format!("Switch grid is 7×3, not {:?}", self.grid));
                }
                if self.n_agents > SWITCH_GOALS.len() {
                    return Err(format!(
                        "Switch has at most 4 agents, not {}",
                        self.n_agents
                    ));
                }
                if let Some(f) = &self.fixed_starts
                    && f.len() != self.n_agents
                {
                    return Err(format!(
                        "{} fixed starts for {} agents",
                        f.len(),
                        self.n_agents
                    ));
                }
            }
            EnvKind::PredatorPrey => {
                if self.grid.0 < 2 || self.grid.1 < 2 {
                    return Err(format!("grid {:?} too small", self.grid));
                }
                if self.view < 0 {
                    return Err(format!("view radius {} < 0", self.view));
                }
            }
        }
        Ok(())
    }
}

/// What a valid trace contained.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TraceReport {
    /// Reset lines seen.
    pub episodes: usize,
    /// Step lines seen.
    pub steps: usize,
    /// Episode number of the first reset (the following ones count up by one).
    pub first_episode: Option<u64>,
    /// Episodes that ended terminated / truncated.
    pub terminated: usize,
    /// Episodes that ended truncated (at the horizon, not terminated).
    pub truncated: usize,
    /// Per episode: the agents' start cells.
    pub starts: Vec<Vec<Cell>>,
    /// Predator-Prey, per episode: the prey start cells.
    pub prey_starts: Vec<Vec<Cell>>,
    /// Per finished episode: team return (sum over agents and steps of the logged rewards).
    pub returns: Vec<f64>,
    /// Per finished episode: number of steps.
    pub lengths: Vec<u64>,
    /// Switch: agents that reached their goal, in total and per finished episode.
    pub arrivals: usize,
    /// Switch: agents that reached their goal, per finished episode.
    pub episode_arrivals: Vec<usize>,
    /// Switch: how often each corridor row was drawn.
    pub corridor_rows: [usize; 3],
    /// Predator-Prey: prey captured, in total and per finished episode.
    pub captures: usize,
    /// Predator-Prey: prey captured, per finished episode.
    pub episode_captures: Vec<usize>,
    /// Predator-Prey: moves of live prey whose four neighbours are all free, by the action that
    /// explains them (index as in [`action_delta`]); uniform prey moves give ~1/5 each.
    pub prey_open_moves: [usize; 5],
    /// Predator-Prey: tag payments (one per agent standing on a live prey at its turn).
    pub tags: usize,
}

impl TraceReport {
    /// Mean team return over finished episodes (0 when none).
    pub fn mean_return(&self) -> f64 {
        mean(self.returns.iter().copied())
    }

    /// Mean episode length over finished episodes (0 when none).
    pub fn mean_length(&self) -> f64 {
        mean(self.lengths.iter().map(|&l| l as f64))
    }

    /// Fraction of finished episodes that ended terminated (0 when none).
    pub fn success_rate(&self) -> f64 {
        let finished = self.terminated + self.truncated;
        if finished == 0 {
            0.0
        } else {
            self.terminated as f64 / finished as f64
        }
    }
}

fn mean(values: impl ExactSizeIterator<Item = f64>) -> f64 {
    let n = values.len();
    if n == 0 {
        0.0
    } else {
        values.sum::<f64>() / n as f64
    }
}

/// Which rule a trace broke.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Check {
    /// The `Expect` itself is inconsistent (line 0).
    Expect,
    /// Reading the input failed.
    Io,
    /// A line is not a JSON object of the schema.
    Json,
    /// Line order: reset/step succession, episode numbers, `t`, trace ending mid-episode.
    Sequence,
    /// Reset header: env name, `t`, horizon, grid.
    Header,
    /// An array has the wrong length.
    Length,
    /// Wall layout (Switch corridor, Predator-Prey central block).
    Walls,
    /// Switch goals.
    Goals,
    /// Start cells of agents or prey at reset.
    Start,
    /// An action outside 0..=4.
    Action,
    /// An agent position after a step.
    Position,
    /// A prey position after a step (illegal move, resurrection).
    PreyMove,
    /// A prey captured when it must not be, or not captured when it must.
    Capture,
    /// A per-agent reward.
    Reward,
    /// A per-agent done flag.
    Done,
    /// `terminated` / `truncated`.
    Flags,
    /// An observation entry.
    Obs,
}

/// The first disagreement between a trace and the rules.
#[derive(Debug, Clone, PartialEq)]
pub struct TraceError {
    /// 1-based line number (0: before the first line).
    pub line: usize,
    /// Episode number of that line (`None` for an `Expect`, read or JSON error).
    pub episode: Option<u64>,
    /// The line's `t`, the steps taken in its episode (`None` as for `episode`).
    pub t: Option<u64>,
    /// The rule that was broken.
    pub check: Check,
    /// The quantity that disagreed, e.g. `reward of agent 2`.
    pub what: String,
    /// What the rules give, as text.
    pub expected: String,
    /// What the trace logged, as text.
    pub got: String,
}

impl fmt::Display for TraceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "line {}", self.line)?;
        if let Some(e) = self.episode {
            write!(f, ", episode {e}")?;
        }
        if let Some(t) = self.t {
            write!(f, ", t {t}")?;
        }
        write!(
            f,
            ": {:?}: {}: expected {}, got {}",
            self.check, self.what, self.expected, self.got
        )
    }
}

impl std::error::Error for TraceError {}

/// Checks a whole trace against `expect`; returns what it contained or the first disagreement.
pub fn check_trace(reader: impl BufRead, expect: &Expect) -> Result<TraceReport, TraceError> {
    let at_start = Ctx {
        line: 0,
        episode: None,
        t: None,
    };
    expect
        .validate()
        .map_err(|e| at_start.err(Check::Expect, "Expect", "a consistent preset", e))?;
    let mut checker = Checker::new(expect);
    let mut last_line = 0;
    for (i, line) in reader.lines().enumerate() {
        last_line = i + 1;
        let ctx = Ctx {
            line: last_line,
            ..at_start
        };
        let line = line.map_err(|e| ctx.err(Check::Io, "read", "a line", e))?;
        if line.trim().is_empty() {
            continue;
        }
        let raw: RawLine = serde_json::from_str(&line)
            .map_err(|e| ctx.err(Check::Json, "line", "a trace object", e))?;
        checker.line(last_line, raw)?;
    }
    checker.finish(last_line)
}

/// Where in the trace a check happens.
#[derive(Debug, Clone, Copy)]
struct Ctx {
    line: usize,
    episode: Option<u64>,
    t: Option<u64>,
}

impl Ctx {
    fn err(
        self,
        check: Check,
        what: impl Into<String>,
        expected: impl fmt::Display,
        got: impl fmt::Display,
    ) -> TraceError {
        TraceError {
            line: self.line,
            episode: self.episode,
            t: self.t,
            check,
            what: what.into(),
            expected: expected.to_string(),
            got: got.to_string(),
        }
    }

    fn len(self, what: &str, expected: usize, got: usize) -> Result<(), TraceError> {
        if expected == got {
            Ok(())
        } else {
            Err(self.err(Check::Length, format!("length of {what}"), expected, got))
        }
    }

    fn field<T>(self, name: &str, value: Option<T>) -> Result<T, TraceError> {
        value.ok_or_else(|| self.err(Check::Json, format!("field `{name}`"), "present", "missing"))
    }
}

/// One trace line, either kind; fields of the other kind are `None`.
#[derive(Debug, Deserialize)]
struct RawLine {
    kind: String,
    episode: u64,
    t: u64,
    env: Option<String>,
    horizon: Option<u64>,
    grid: Option<[i64; 2]>,
    walls: Option<Vec<[i64; 2]>>,
    agents: Vec<[i64; 2]>,
    obs: Vec<Vec<f64>>,
    goals: Option<Vec<[i64; 2]>>,
    prey: Option<Vec<Option<[i64; 2]>>>,
    actions: Option<Vec<i64>>,
    rewards: Option<Vec<f64>>,
    done: Option<Vec<bool>>,
    terminated: Option<bool>,
    truncated: Option<bool>,
}

fn cell(c: [i64; 2]) -> Cell {
    (c[0], c[1])
}

fn show(c: Cell) -> String {
    format!("({}, {})", c.0, c.1)
}

fn show_cells(cells: &[Cell]) -> String {
    let parts: Vec<String> = cells.iter().map(|&c| show(c)).collect();
    format!("[{}]", parts.join(", "))
}

/// Static map: bounds and walls.
#[derive(Debug, Clone)]
struct Grid {
    w: i64,
    h: i64,
    wall: Vec<bool>,
}

impl Grid {
    fn new(w: i64, h: i64, walls: impl IntoIterator<Item = Cell>) -> Self {
        let mut grid = Self {
            w,
            h,
            wall: vec![false; (w * h) as usize],
        };
        for c in walls {
            let i = grid.idx(c);
            grid.wall[i] = true;
        }
        grid
    }

    fn in_bounds(&self, c: Cell) -> bool {
        (0..self.w).contains(&c.0) && (0..self.h).contains(&c.1)
    }

    /// Row-major index of an in-bounds cell.
    fn idx(&self, c: Cell) -> usize {
        (c.0 * self.h + c.1) as usize
    }

    /// In bounds and not a wall.
    fn free(&self, c: Cell) -> bool {
        self.in_bounds(c) && !self.wall[self.idx(c)]
    }
}
/// A reset's header: env name, t = 0, horizon and grid as expected.
fn check_header(expect: &Expect, ctx: Ctx, raw: &RawLine) -> Result<(), TraceError> {
    let env = ctx.field("env", raw.env.clone())?;
    if env != expect.env.trace_name() {
        return Err(ctx.err(Check::Header, "env", expect.env.trace_name(), env));
    }
    if raw.t != 0 {
        return Err(ctx.err(Check::Header, "t at reset", 0, raw.t));
    }
    let horizon = ctx.field("horizon", raw.horizon)?;
    if horizon != expect.horizon {
        return Err(ctx.err(Check::Header, "horizon", expect.horizon, horizon));
    }
    let grid = ctx.field("grid", raw.grid)?;
    if (grid[0], grid[1]) != expect.grid {
        return Err(ctx.err(
            Check::Header,
            "grid",
            format!("{:?}", expect.grid),
            format!("{:?}", (grid[0], grid[1])),
        ));
    }
    Ok(())
}

/// A reset's walls: inside the grid and exactly the expected ones (Switch: with the one open
/// corridor row they show). Returns the grid with its walls and that row (0 for
/// Predator-Prey).
fn check_walls(
    expect: &Expect,
    ctx: Ctx,
    walls: Option<Vec<[i64; 2]>>,
) -> Result<(Grid, i64), TraceError> {
    let (w, h) = expect.grid;
    let bounds = Grid::new(w, h, []);
    let mut walls: Vec<Cell> = ctx.field("walls", walls)?.into_iter().map(cell).collect();
    if let Some(&c) = walls.iter().find(|&&c| !bounds.in_bounds(c)) {
        return Err(ctx.err(Check::Walls, "wall cell", "inside the grid", show(c)));
    }
    walls.sort_unstable();
    let corridor_row = match expect.env {
        EnvKind::Switch => {
            let open: Vec<i64> = (0..h)
                .filter(|&y| (2..=4).all(|x| walls.binary_search(&(x, y)).is_err()))
                .collect();
            if open.len() != 1 {
                return Err(ctx.err(
                    Check::Walls,
                    "open corridor rows (cells (2..=4, y) all free)",
                    "exactly one",
                    format!("{open:?}"),
                ));
            }
            open[0]
        }
        EnvKind::PredatorPrey => 0,
    };
    let want_walls = expected_walls(expect, corridor_row);
    if walls != want_walls {
        return Err(ctx.err(
            Check::Walls,
            "walls",
            show_cells(&want_walls),
            show_cells(&walls),
        ));
    }
    let grid = Grid::new(w, h, walls.iter().copied());
    Ok((grid, corridor_row))
}

/// Expected wall cells of a preset, sorted.
fn expected_walls(expect: &Expect, corridor_row: i64) -> Vec<Cell> {
    let (w, h) = expect.grid;
    match expect.env {
        EnvKind::Switch => (2..=4)
            .flat_map(|x| {
                (0..h)
                    .filter(move |&y| y != corridor_row)
                    .map(move |y| (x, y))
            })
            .collect(),
        EnvKind::PredatorPrey if expect.central_wall && w >= 8 && h >= 8 => (3..w - 3)
            .flat_map(|x| (3..h - 3).map(move |y| (x, y)))
            .collect(),
        EnvKind::PredatorPrey => Vec::new(),
    }
}

/// State of the episode being replayed, as of the last line.
#[derive(Debug, Clone)]
struct Episode {
    number: u64,
    t: u64,
    ended: bool,
    grid: Grid,
    agents: Vec<Cell>,
    /// Switch: agent has reached its goal.
    done: Vec<bool>,
    /// Switch: goal per agent.
    goals: Vec<Cell>,
    /// Predator-Prey: live prey positions.
    prey: Vec<Option<Cell>>,
    team_return: f64,
    arrivals: usize,
    captures: usize,
}

struct Checker<'a> {
    expect: &'a Expect,
    report: TraceReport,
    episode: Option<Episode>,
    first_starts: Option<Vec<Cell>>,
}

impl<'a> Checker<'a> {
    fn new(expect: &'a Expect) -> Self {
        Self {
            expect,
            report: TraceReport::default(),
            episode: None,
            first_starts: None,
        }
    }

    fn line(&mut self, line: usize, raw: RawLine) -> Result<(), TraceError> {
        let ctx = Ctx {
            line,
            episode: Some(raw.episode),
            t: Some(raw.t),
        };
        match raw.kind.as_str() {
            "reset" => self.reset(ctx, raw),
            "step" => self.step(ctx, raw),
            other => Err(ctx.err(Check::Json, "field `kind`", "\"reset\" or \"step\"", other)),
        }
    }

    fn finish(self, last_line: usize) -> Result<TraceReport, TraceError> {
        if let Some(ep) = &self.episode
            && !ep.ended
        {
            let ctx = Ctx {
                line: last_line,
                episode: Some(ep.number),
                t: Some(ep.t),
            };
            return Err(ctx.err(
                Check::Sequence,
                "end of trace",
                "the running episode to end (terminated or truncated) first",
                format!("end of input after t = {}", ep.t),
            ));
        }
        Ok(self.report)
    }

    fn reset(&mut self, ctx: Ctx, raw: RawLine) -> Result<(), TraceError> {
        let expect = self.expect;
        let n = expect.n_agents;
        // Succession: a reset only after the previous episode ended, numbers count up by one.
        if let Some(ep) = &self.episode {
            if !ep.ended {
                return Err(ctx.err(
                    Check::Sequence,
                    "line kind",
                    format!("a step of episode {} (t = {})", ep.number, ep.t + 1),
                    "a reset",
                ));
            }
            if raw.episode != ep.number + 1 {
                return Err(ctx.err(
                    Check::Sequence,
                    "episode number",
                    ep.number + 1,
                    raw.episode,
                ));
            }
        } else {
            self.report.first_episode = Some(raw.episode);
        }

        check_header(expect, ctx, &raw)?;
        let (grid, corridor_row) = check_walls(expect, ctx, raw.walls.clone())?;

        // Agents.
        ctx.len("agents", n, raw.agents.len())?;
        let agents: Vec<Cell> = raw.agents.iter().copied().map(cell).collect();
        for (i, &c) in agents.iter().enumerate() {
            if !grid.free(c) {
                return Err(ctx.err(
                    Check::Start,
                    format!("start of agent {i}"),
                    "an in-bounds non-wall cell",
                    show(c),
                ));
            }
        }

        let mut episode = Episode {
            number: raw.episode,
            t: 0,
            ended: false,
            grid,
            agents,
            done: vec![false; n],
            goals: Vec::new(),
            prey: Vec::new(),
            team_return: 0.0,
            arrivals: 0,
            captures: 0,
        };
        match expect.env {
            EnvKind::Switch => {
                self.switch_reset(ctx, &raw.goals, &mut episode)?;
                self.report.corridor_rows[corridor_row as usize] += 1;
            }
            EnvKind::PredatorPrey => pp_reset(expect, ctx, &raw.prey, &mut episode)?,
        }
        check_obs(expect, ctx, &raw.obs, &expected_obs(expect, &episode))?;
        self.report.episodes += 1;
        self.report.starts.push(episode.agents.clone());
        if expect.env == EnvKind::PredatorPrey {
            self.report
                .prey_starts
                .push(episode.prey.iter().flatten().copied().collect());
        }
        self.episode = Some(episode);
        Ok(())
    }

    fn switch_reset(
        &mut self,
        ctx: Ctx,
        goals: &Option<Vec<[i64; 2]>>,
        episode: &mut Episode,
    ) -> Result<(), TraceError> {
        let expect = self.expect;
        let n = expect.n_agents;
        let goals: Vec<Cell> = ctx
            .field("goals", goals.as_ref())?
            .iter()
            .copied()
            .map(cell)
            .collect();
        ctx.len("goals", n, goals.len())?;
        let want_goals = &SWITCH_GOALS[..n];
        if goals != want_goals {
            return Err(ctx.err(
                Check::Goals,
                "goals",
                show_cells(want_goals),
                show_cells(&goals),
            ));
        }
        let agents = &episode.agents;
        for (i, &c) in agents.iter().enumerate() {
            let (room, xs) = if i % 2 == 0 {
                ("left", [0, 1])
            } else {
                ("right", [5, 6])
            };
            if !xs.contains(&c.0) {
                return Err(ctx.err(
                    Check::Start,
                    format!("start of agent {i}"),
                    format!("a cell of the {room} room (x ∈ {xs:?})"),
                    show(c),
                ));
            }
            if let Some(j) = (0..i).find(|&j| agents[j] == c) {
                return Err(ctx.err(
                    Check::Start,
                    format!("start of agent {i}"),
                    format!("a cell distinct from agent {j}'s"),
                    show(c),
                ));
            }
        }
        if let Some(fixed) = &expect.fixed_starts
            && agents != fixed
        {
            return Err(ctx.err(
                Check::Start,
                "starts",
                show_cells(fixed),
                show_cells(agents),
            ));
        }
        if expect.same_starts {
            match &self.first_starts {
                Some(first) if first != agents => {
                    return Err(ctx.err(
                        Check::Start,
                        "starts (per-run: same in every episode)",
                        show_cells(first),
                        show_cells(agents),
                    ));
                }
                Some(_) => {}
                None => self.first_starts = Some(agents.clone()),
            }
        }
        episode.goals = goals;
        Ok(())
    }

    fn step(&mut self, ctx: Ctx, raw: RawLine) -> Result<(), TraceError> {
        let expect = self.expect;
        let n = expect.n_agents;
        let Some(ep) = self.episode.as_mut() else {
            return Err(ctx.err(Check::Sequence, "line kind", "a reset first", "a step"));
        };
        if ep.ended {
            return Err(ctx.err(
                Check::Sequence,
                "line kind",
                format!("a reset (episode {} ended at t = {})", ep.number, ep.t),
                "a step",
            ));
        }
        if raw.episode != ep.number {
            return Err(ctx.err(Check::Sequence, "episode number", ep.number, raw.episode));
        }
        if raw.t != ep.t + 1 {
            return Err(ctx.err(Check::Sequence, "t", ep.t + 1, raw.t));
        }
        let step = StepLine {
            actions: ctx.field("actions", raw.actions)?,
            agents: raw.agents.into_iter().map(cell).collect(),
            rewards: ctx.field("rewards", raw.rewards)?,
            done: ctx.field("done", raw.done)?,
            terminated: ctx.field("terminated", raw.terminated)?,
            truncated: ctx.field("truncated", raw.truncated)?,
            obs: raw.obs,
            prey: raw.prey,
        };
        ctx.len("actions", n, step.actions.len())?;
        ctx.len("agents", n, step.agents.len())?;
        ctx.len("rewards", n, step.rewards.len())?;
        ctx.len("done", n, step.done.len())?;
        ctx.len("obs", n, step.obs.len())?;
        if let Some((i, &a)) = step
            .actions
            .iter()
            .enumerate()
            .find(|(_, a)| action_delta(**a).is_none())
        {
            return Err(ctx.err(Check::Action, format!("action of agent {i}"), "0..=4", a));
        }
        let t = ep.t + 1;
        let (expected_rewards, terminated) = match expect.env {
            EnvKind::Switch => switch_step(expect, ctx, ep, &step)?,
            EnvKind::PredatorPrey => pp_step(expect, ctx, ep, &step, &mut self.report)?,
        };
        for (i, (&e, &g)) in expected_rewards.iter().zip(&step.rewards).enumerate() {
            let (e32, g32) = (e as f32, g as f32);
            if (e32 - g32).abs() > 1e-5 * e32.abs().max(1.0) {
                return Err(ctx.err(Check::Reward, format!("reward of agent {i}"), e32, g32));
            }
        }
        let truncated = t == expect.horizon && !terminated;
        if step.terminated != terminated {
            return Err(ctx.err(Check::Flags, "terminated", terminated, step.terminated));
        }
        if step.truncated != truncated {
            return Err(ctx.err(Check::Flags, "truncated", truncated, step.truncated));
        }
        let ended = terminated || truncated;
        let expected_done: Vec<bool> = match expect.env {
            EnvKind::Switch => ep.done.iter().map(|&d| d || t >= expect.horizon).collect(),
            EnvKind::PredatorPrey => vec![ended; n],
        };
        if let Some(i) = (0..n).find(|&i| expected_done[i] != step.done[i]) {
            return Err(ctx.err(
                Check::Done,
                format!("done of agent {i}"),
                expected_done[i],
                step.done[i],
            ));
        }

        ep.t = t;
        ep.ended = ended;
        check_obs(expect, ctx, &step.obs, &expected_obs(expect, ep))?;

        ep.team_return += step.rewards.iter().sum::<f64>();
        self.report.steps += 1;
        if ended {
            let r = &mut self.report;
            if terminated {
                r.terminated += 1;
            } else {
                r.truncated += 1;
            }
            r.returns.push(ep.team_return);
            r.lengths.push(t);
            match expect.env {
                EnvKind::Switch => {
                    r.arrivals += ep.arrivals;
                    r.episode_arrivals.push(ep.arrivals);
                }
                EnvKind::PredatorPrey => r.episode_captures.push(ep.captures),
            }
        }
        Ok(())
    }
}

/// A step line whose common fields are present.
struct StepLine {
    actions: Vec<i64>,
    agents: Vec<Cell>,
    rewards: Vec<f64>,
    done: Vec<bool>,
    terminated: bool,
    truncated: bool,
    obs: Vec<Vec<f64>>,
    prey: Option<Vec<Option<[i64; 2]>>>,
}

/// Sequential moves in index order (docs/design.md "Environments"): each agent sees the new positions of lower-index
/// agents; `blocked_by_agents` makes any other agent's cell a blocker (Switch).
fn move_agents(
    grid: &Grid,
    from: &[Cell],
    actions: &[i64],
    skip: &[bool],
    blocked_by_agents: bool,
) -> Vec<Cell> {
    let mut pos = from.to_vec();
    for i in 0..pos.len() {
        if skip.get(i).copied().unwrap_or(false) {
            continue;
        }
        let (dx, dy) = action_delta(actions[i]).unwrap_or((0, 0));
        let target = (pos[i].0 + dx, pos[i].1 + dy);
        let occupied =
            blocked_by_agents && pos.iter().enumerate().any(|(j, &c)| j != i && c == target);
        if grid.free(target) && !occupied {
            pos[i] = target;
        }
    }
    pos
}

fn check_positions(
    ctx: Ctx,
    ep: &Episode,
    step: &StepLine,
    expected: &[Cell],
) -> Result<(), TraceError> {
    for (i, (&e, &g)) in expected.iter().zip(&step.agents).enumerate() {
        if e != g {
            return Err(ctx.err(
                Check::Position,
                format!(
                    "position of agent {i} after action {} from {}",
                    step.actions[i],
                    show(ep.agents[i])
                ),
                show(e),
                show(g),
            ));
        }
    }
    Ok(())
}

/// Switch step (docs/design.md "Switch"). Updates positions and done flags; returns expected rewards and
/// `terminated`.
fn switch_step(
    expect: &Expect,
    ctx: Ctx,
    ep: &mut Episode,
    step: &StepLine,
) -> Result<(Vec<f64>, bool), TraceError> {
    let n = expect.n_agents;
    let big_t = expect.horizon;
    let t = ep.t + 1;
    // Finished agents do not move but keep blocking.
    let pos = move_agents(&ep.grid, &ep.agents, &step.actions, &ep.done, true);
    check_positions(ctx, ep, step, &pos)?;
    // Arrival: 5 + round2(5·(T − t)/T) with t the step counter after increment.
    let arrival = 5.0 + round2((5 * (big_t - t)) as f64 / big_t as f64);
    let mut rewards = vec![0.0; n];
    for i in 0..n {
        if ep.done[i] {
            continue;
        }
        if pos[i] == ep.goals[i] {
            rewards[i] = arrival;
            ep.done[i] = true;
            ep.arrivals += 1;
        } else {
            rewards[i] = expect.step_cost;
        }
    }
    ep.agents = pos;
    let terminated = ep.done.iter().all(|&d| d);
    Ok((rewards, terminated))
}

fn pp_reset(
    expect: &Expect,
    ctx: Ctx,
    prey: &Option<Vec<Option<[i64; 2]>>>,
    ep: &mut Episode,
) -> Result<(), TraceError> {
    let (w, h) = expect.grid;
    let spawn_range = |c: Cell| !expect.spawn_excludes_last || (c.0 < w - 1 && c.1 < h - 1);
    let spawn_rule = if expect.spawn_excludes_last {
        format!("a non-wall cell in 0..{} × 0..{}", w - 1, h - 1)
    } else {
        "an in-bounds non-wall cell".to_string()
    };
    for (i, &c) in ep.agents.iter().enumerate() {
        if !spawn_range(c) {
            return Err(ctx.err(
                Check::Start,
                format!("start of agent {i}"),
                &spawn_rule,
                show(c),
            ));
        }
        if expect.stacked_start && c != ep.agents[0] {
            return Err(ctx.err(
                Check::Start,
                format!("start of agent {i} (stacked start)"),
                show(ep.agents[0]),
                show(c),
            ));
        }
        if !expect.stacked_start
            && let Some(j) = (0..i).find(|&j| ep.agents[j] == c)
        {
            return Err(ctx.err(
                Check::Start,
                format!("start of agent {i} (scattered start)"),
                format!("a cell distinct from agent {j}'s"),
                show(c),
            ));
        }
    }
    let prey = ctx.field("prey", prey.as_ref())?;
    ctx.len("prey", expect.n_prey, prey.len())?;
    let mut cells = Vec::with_capacity(prey.len());
    for (p, c) in prey.iter().enumerate() {
        let Some(c) = c.map(cell) else {
            return Err(ctx.err(Check::Start, format!("start of prey {p}"), "a cell", "null"));
        };
        if !ep.grid.free(c) || !spawn_range(c) {
            return Err(ctx.err(
                Check::Start,
                format!("start of prey {p}"),
                &spawn_rule,
                show(c),
            ));
        }
        if let Some(i) = ep.agents.iter().position(|&a| a == c) {
            return Err(ctx.err(
                Check::Start,
                format!("start of prey {p}"),
                "a cell without agents",
                format!("{} (agent {i} is there)", show(c)),
            ));
        }
        cells.push(Some(c));
    }
    ep.prey = cells;
    Ok(())
}

/// Predator-Prey step (docs/design.md "Predator-Prey"): agents move (walls and edge block, stacking allowed), then each
/// live prey in index order is captured, or tags the agents on it and moves. Prey moves are
/// random, so the logged position is taken once it is shown legal; later prey see it.
fn pp_step(
    expect: &Expect,
    ctx: Ctx,
    ep: &mut Episode,
    step: &StepLine,
    report: &mut TraceReport,
) -> Result<(Vec<f64>, bool), TraceError> {
    let n = expect.n_agents;
    let pos = move_agents(&ep.grid, &ep.agents, &step.actions, &[], false);
    check_positions(ctx, ep, step, &pos)?;
    let logged = ctx.field("prey", step.prey.as_ref())?;
    ctx.len("prey", expect.n_prey, logged.len())?;

    let mut agents_at = vec![0u32; ep.grid.wall.len()];
    for &c in &pos {
        agents_at[ep.grid.idx(c)] += 1;
    }
    let mut rewards = vec![expect.step_cost; n];
    for (p, logged_p) in logged.iter().enumerate() {
        let new = logged_p.map(cell);
        let Some(cur) = ep.prey[p] else {
            if let Some(c) = new {
                return Err(ctx.err(
                    Check::PreyMove,
                    format!("prey {p} (captured earlier)"),
                    "null",
                    show(c),
                ));
            }
            continue;
        };
        let neighbours: Vec<Cell> = [(1, 0), (0, -1), (-1, 0), (0, 1)]
            .iter()
            .map(|&(dx, dy)| (cur.0 + dx, cur.1 + dy))
            .filter(|&c| ep.grid.free(c))
            .collect();
        let empty = neighbours
            .iter()
            .copied()
            .find(|&c| agents_at[ep.grid.idx(c)] == 0);
        match (empty, new) {
            (None, Some(c)) => {
                return Err(ctx.err(
                    Check::Capture,
                    format!(
                        "prey {p} at {} with every free neighbour {} occupied by agents",
                        show(cur),
                        show_cells(&neighbours)
                    ),
                    "null (captured)",
                    show(c),
                ));
            }
            (None, None) => {
                for (i, &c) in pos.iter().enumerate() {
                    if neighbours.contains(&c) {
                        rewards[i] += expect.capture_reward;
                    }
                }
                ep.prey[p] = None;
                ep.captures += 1;
                report.captures += 1;
            }
            (Some(free), None) => {
                return Err(ctx.err(
                    Check::Capture,
                    format!(
                        "prey {p} at {} (neighbour {} has no agent)",
                        show(cur),
                        show(free)
                    ),
                    format!("alive (at {} or a free 4-neighbour)", show(cur)),
                    "null (captured)",
                ));
            }
            (Some(_), Some(c)) => {
                for (i, &a) in pos.iter().enumerate() {
                    if a == cur {
                        rewards[i] += expect.tag_reward;
                        report.tags += 1;
                    }
                }
                let dist = (c.0 - cur.0).abs() + (c.1 - cur.1).abs();
                if dist > 1 || !ep.grid.free(c) {
                    return Err(ctx.err(
                        Check::PreyMove,
                        format!("position of prey {p} moving from {}", show(cur)),
                        format!("{} or a free 4-neighbour", show(cur)),
                        show(c),
                    ));
                }
                if neighbours.len() == 4 {
                    let d = (c.0 - cur.0, c.1 - cur.1);
                    if let Some(a) = (0..5).find(|&a| action_delta(a) == Some(d)) {
                        report.prey_open_moves[a as usize] += 1;
                    }
                }
                ep.prey[p] = Some(c);
            }
        }
    }
    ep.agents = pos;
    let terminated = ep.prey.iter().all(Option::is_none);
    Ok((rewards, terminated))
}

/// Observations of every agent in `ep`'s current state, built in f64 and cast like the release.
fn expected_obs(expect: &Expect, ep: &Episode) -> Vec<Vec<f32>> {
    let (w, h) = expect.grid;
    let (sx, sy) = ((w - 1) as f64, (h - 1) as f64);
    match expect.env {
        EnvKind::Switch => ep
            .agents
            .iter()
            .zip(&ep.goals)
            .map(|(&(x, y), &(gx, gy))| {
                let (nx, ny) = (round2(x as f64 / sx), round2(y as f64 / sy));
                let (ngx, ngy) = (round2(gx as f64 / sx), round2(gy as f64 / sy));
                let time = ep.t as f64 / expect.horizon as f64;
                [nx, ny, (ngx - nx).abs(), (ngy - ny).abs(), time]
                    .iter()
                    .map(|&v| v as f32)
                    .collect()
            })
            .collect(),
        EnvKind::PredatorPrey => {
            let grid = &ep.grid;
            let mut agents_at = vec![0u32; grid.wall.len()];
            for &c in &ep.agents {
                agents_at[grid.idx(c)] += 1;
            }
            let mut prey_at = vec![0u32; grid.wall.len()];
            for c in ep.prey.iter().flatten() {
                prey_at[grid.idx(*c)] += 1;
            }
            let v = expect.view;
            let s = (2 * v + 1) as usize;
            let area = s * s;
            ep.agents
                .iter()
                .map(|&(x, y)| {
                    let mut o = vec![0.0f32; 2 + 3 * area];
                    o[0] = round2(x as f64 / sx) as f32;
                    o[1] = round2(y as f64 / sy) as f32;
                    for dx in -v..=v {
                        for dy in -v..=v {
                            let k = s * (dx + v) as usize + (dy + v) as usize;
                            let c = (x + dx, y + dy);
                            if !grid.free(c) {
                                o[2 + 2 * area + k] = 1.0;
                                continue;
                            }
                            let i = grid.idx(c);
                            if prey_at[i] > 0 {
                                o[2 + k] = 1.0;
                            }
                            let others = agents_at[i] - u32::from(c == (x, y));
                            if others > 0 {
                                o[2 + area + k] = 1.0;
                            }
                        }
                    }
                    o
                })
                .collect()
        }
    }
}

/// Names observation entry `k` for error messages.
fn describe_obs(expect: &Expect, k: usize) -> String {
    match expect.env {
        EnvKind::Switch => ["x/6", "y/2", "|gx/6 − x/6|", "|gy/2 − y/2|", "t/T"]
            .get(k)
            .map_or_else(|| "?".to_string(), |s| s.to_string()),
        EnvKind::PredatorPrey => {
            if k < 2 {
                return ["x/(W−1)", "y/(H−1)"][k].to_string();
            }
            let s = (2 * expect.view + 1) as usize;
            let (view, rem) = ((k - 2) / (s * s), (k - 2) % (s * s));
            let name = ["prey", "agent", "obstacle"]
                .get(view)
                .copied()
                .unwrap_or("?");
            let dx = (rem / s) as i64 - expect.view;
            let dy = (rem % s) as i64 - expect.view;
            format!("{name} view at dx={dx}, dy={dy}")
        }
    }
}

fn check_obs(
    expect: &Expect,
    ctx: Ctx,
    got: &[Vec<f64>],
    expected: &[Vec<f32>],
) -> Result<(), TraceError> {
    ctx.len("obs", expected.len(), got.len())?;
    for (i, (e, g)) in expected.iter().zip(got).enumerate() {
        ctx.len(&format!("obs[{i}]"), e.len(), g.len())?;
        for (k, (&e, &g)) in e.iter().zip(g).enumerate() {
            // JSON carries the f32 value; its nearest f32 is exact.
            if e != g as f32 {
                return Err(ctx.err(
                    Check::Obs,
                    format!("obs[{i}][{k}] ({})", describe_obs(expect, k)),
                    e,
                    g as f32,
                ));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use serde_json::{Value, json};

    use super::*;

    fn to_lines(values: &[Value]) -> Vec<String> {
        values.iter().map(Value::to_string).collect()
    }

    fn run(lines: &[String], expect: &Expect) -> Result<TraceReport, TraceError> {
        check_trace(lines.join("\n").as_bytes(), expect)
    }

    /// Applies `f` to the JSON object on 1-based line `line`.
    fn mutate(lines: &[String], line: usize, f: impl FnOnce(&mut Value)) -> Vec<String> {
        let mut out = lines.to_vec();
        let mut v: Value = serde_json::from_str(&out[line - 1]).unwrap();
        f(&mut v);
        out[line - 1] = v.to_string();
        out
    }

    /// Asserts that the trace is rejected at `line` by `check`, and returns the error.
    fn rejected(lines: &[String], expect: &Expect, line: usize, check: Check) -> TraceError {
        let err = run(lines, expect).expect_err("trace must be rejected");
        assert_eq!((err.line, err.check), (line, check), "{err}");
        err
    }

    // ---- Switch -------------------------------------------------------------------------------

    /// One hand-written Switch step: t, actions, agent 0's cell and obs, rewards, done.
    type SwitchRow = (u64, [i64; 2], [i64; 2], [f64; 5], [f64; 2], [bool; 2]);

    /// Two agents, T = 8, corridor row 1. Agent 0 walks (1,1) → (6,1) → (6,0) and arrives at t = 6
    /// (reward 5 + round2(5·2/8) = 6.25); agent 1 waits at (6,2); the episode is truncated at t = 8.
    /// Every number below is worked out by hand from docs/design.md "Switch".
    fn switch_episode(e: u64) -> Vec<Value> {
        let mut lines = vec![json!({
            "kind": "reset", "episode": e, "env": "switch", "t": 0, "horizon": 8, "grid": [7, 3],
            "walls": [[2, 0], [3, 0], [4, 0], [2, 2], [3, 2], [4, 2]],
            "agents": [[1, 1], [6, 2]], "goals": [[6, 0], [0, 0]],
            "obs": [[0.17, 0.5, 0.83, 0.5, 0.0], [1.0, 1.0, 1.0, 1.0, 0.0]],
        })];
        // (t, actions, agent 0 cell, agent 0 obs, rewards, done)
        #[rustfmt::skip]
        let rows: [SwitchRow; 8] = [
            (1, [0, 4], [2, 1], [0.33, 0.5, 0.67, 0.5, 0.125], [0.0, 0.0], [false, false]),
            (2, [0, 4], [3, 1], [0.5, 0.5, 0.5, 0.5, 0.25], [0.0, 0.0], [false, false]),
            (3, [0, 4], [4, 1], [0.67, 0.5, 0.33, 0.5, 0.375], [0.0, 0.0], [false, false]),
            (4, [0, 4], [5, 1], [0.83, 0.5, 0.17, 0.5, 0.5], [0.0, 0.0], [false, false]),
            (5, [0, 4], [6, 1], [1.0, 0.5, 0.0, 0.5, 0.625], [0.0, 0.0], [false, false]),
            (6, [1, 4], [6, 0], [1.0, 0.0, 0.0, 0.0, 0.75], [6.25, 0.0], [true, false]),
            (7, [4, 4], [6, 0], [1.0, 0.0, 0.0, 0.0, 0.875], [0.0, 0.0], [true, false]),
            (8, [4, 4], [6, 0], [1.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.0], [true, true]),
        ];
        for (t, actions, cell0, obs0, rewards, done) in rows {
            lines.push(json!({
                "kind": "step", "episode": e, "t": t, "actions": actions,
                "agents": [cell0, [6, 2]], "rewards": rewards, "done": done,
                "terminated": false, "truncated": t == 8,
                "obs": [obs0, [1.0, 1.0, 1.0, 1.0, obs0[4]]],
            }));
        }
        lines
    }

    fn switch_trace() -> Vec<String> {
        let mut v = switch_episode(0);
        v.extend(switch_episode(1));
        to_lines(&v)
    }

    fn switch_expect() -> Expect {
        Expect::switch(2, 8)
    }

    #[test]
    fn valid_switch_trace_passes() {
        let report = run(&switch_trace(), &switch_expect()).unwrap();
        assert_eq!(report.episodes, 2);
        assert_eq!(report.steps, 16);
        assert_eq!(report.first_episode, Some(0));
        assert_eq!((report.terminated, report.truncated), (0, 2));
        assert_eq!(report.returns, vec![6.25, 6.25]);
        assert_eq!(report.lengths, vec![8, 8]);
        assert_eq!(report.arrivals, 2);
        assert_eq!(report.episode_arrivals, vec![1, 1]);
        assert_eq!(report.corridor_rows, [0, 2, 0]);
        assert_eq!(report.starts, vec![vec![(1, 1), (6, 2)]; 2]);
    }

    #[test]
    fn switch_agents_block_each_other_in_index_order() {
        let expect = switch_expect();
        // t = 5: agent 0 enters (6,1) first, so agent 1's move up from (6,2) is blocked.
        let blocked = mutate(&switch_trace(), 6, |v| v["actions"] = json!([0, 1]));
        run(&blocked, &expect).unwrap();
        let through = mutate(&blocked, 6, |v| v["agents"][1] = json!([6, 1]));
        let err = rejected(&through, &expect, 6, Check::Position);
        assert_eq!(
            (err.expected.as_str(), err.got.as_str()),
            ("(6, 2)", "(6, 1)")
        );
        assert_eq!((err.episode, err.t), (Some(0), Some(5)));
    }

    #[test]
    fn switch_agent_walking_through_a_wall_is_rejected() {
        let lines = mutate(&switch_trace(), 3, |v| {
            v["actions"] = json!([1, 4]);
            v["agents"][0] = json!([2, 0]);
        });
        rejected(&lines, &switch_expect(), 3, Check::Position);
    }

    #[test]
    fn switch_teleport_is_rejected() {
        let lines = mutate(&switch_trace(), 2, |v| v["agents"][0] = json!([3, 1]));
        let err = rejected(&lines, &switch_expect(), 2, Check::Position);
        assert_eq!(err.expected, "(2, 1)");
    }

    #[test]
    fn switch_wrong_arrival_reward_is_rejected() {
        let lines = mutate(&switch_trace(), 7, |v| v["rewards"][0] = json!(6.3));
        let err = rejected(&lines, &switch_expect(), 7, Check::Reward);
        assert_eq!(err.expected, "6.25");
        let lines = mutate(&switch_trace(), 8, |v| v["rewards"][0] = json!(6.25));
        rejected(&lines, &switch_expect(), 8, Check::Reward);
    }

    #[test]
    fn switch_step_cost_applies_to_moving_agents_only() {
        let mut expect = switch_expect();
        expect.step_cost = -0.1;
        let err = rejected(&switch_trace(), &expect, 2, Check::Reward);
        assert_eq!(err.what, "reward of agent 0");
    }

    #[test]
    fn switch_wrong_done_flags_are_rejected() {
        let lines = mutate(&switch_trace(), 7, |v| v["done"][0] = json!(false));
        rejected(&lines, &switch_expect(), 7, Check::Done);
        let lines = mutate(&switch_trace(), 9, |v| v["done"][1] = json!(false));
        rejected(&lines, &switch_expect(), 9, Check::Done);
        let lines = mutate(&switch_trace(), 5, |v| v["done"][1] = json!(true));
        rejected(&lines, &switch_expect(), 5, Check::Done);
    }

    #[test]
    fn switch_wrong_episode_flags_are_rejected() {
        let lines = mutate(&switch_trace(), 9, |v| v["truncated"] = json!(false));
        rejected(&lines, &switch_expect(), 9, Check::Flags);
        let lines = mutate(&switch_trace(), 4, |v| v["terminated"] = json!(true));
        rejected(&lines, &switch_expect(), 4, Check::Flags);
    }

    #[test]
    fn switch_wrong_obs_entry_is_rejected() {
        let lines = mutate(&switch_trace(), 4, |v| v["obs"][0][2] = json!(0.34));
        let err = rejected(&lines, &switch_expect(), 4, Check::Obs);
        assert!(err.what.starts_with("obs[0][2]"), "{err}");
        let lines = mutate(&switch_trace(), 4, |v| v["obs"][1][4] = json!(0.25));
        rejected(&lines, &switch_expect(), 4, Check::Obs);
        let lines = mutate(&switch_trace(), 1, |v| v["obs"][0][0] = json!(0.1666));
        rejected(&lines, &switch_expect(), 1, Check::Obs);
        let lines = mutate(&switch_trace(), 1, |v| {
            v["obs"][0] = json!([0.17, 0.5, 0.83, 0.5])
        });
        rejected(&lines, &switch_expect(), 1, Check::Length);
    }

    #[test]
    fn switch_sequence_errors_are_rejected() {
        let expect = switch_expect();
        let trace = switch_trace();
        // Trace ends mid-episode.
        rejected(&trace[..8], &expect, 8, Check::Sequence);
        // A step after the truncation.
        let mut extra = trace[..9].to_vec();
        extra.push(mutate(&trace, 9, |v| v["t"] = json!(9))[8].clone());
        rejected(&extra, &expect, 10, Check::Sequence);
        // A reset in the middle of an episode.
        let mut early = trace[..5].to_vec();
        early.extend_from_slice(&trace[9..]);
        rejected(&early, &expect, 6, Check::Sequence);
        // Skipped t, wrong episode numbers.
        rejected(
            &mutate(&trace, 3, |v| v["t"] = json!(3)),
            &expect,
            3,
            Check::Sequence,
        );
        rejected(
            &mutate(&trace, 3, |v| v["episode"] = json!(1)),
            &expect,
            3,
            Check::Sequence,
        );
        rejected(
            &mutate(&trace, 10, |v| v["episode"] = json!(2)),
            &expect,
            10,
            Check::Sequence,
        );
        // A step before any reset; a line that is not JSON.
        rejected(&trace[1..], &expect, 1, Check::Sequence);
        let mut junk = trace.clone();
        junk[2] = "{not json".into();
        rejected(&junk, &expect, 3, Check::Json);
    }

    #[test]
    fn switch_bad_actions_are_rejected() {
        let lines = mutate(&switch_trace(), 2, |v| v["actions"][1] = json!(5));
        rejected(&lines, &switch_expect(), 2, Check::Action);
    }

    #[test]
    fn switch_bad_layout_is_rejected() {
        let expect = switch_expect();
        let trace = switch_trace();
        // Two open corridor rows.
        let two = mutate(&trace, 1, |v| v["walls"] = json!([[2, 2], [3, 2], [4, 2]]));
        rejected(&two, &expect, 1, Check::Walls);
        // A wall inside a room.
        let room = mutate(&trace, 1, |v| {
            v["walls"].as_array_mut().unwrap().push(json!([0, 2]));
        });
        rejected(&room, &expect, 1, Check::Walls);
        // Swapped goals.
        let goals = mutate(&trace, 1, |v| v["goals"] = json!([[0, 0], [6, 0]]));
        rejected(&goals, &expect, 1, Check::Goals);
        // Agent 0 in the right room; both agents on one cell.
        let room = mutate(&trace, 1, |v| v["agents"][0] = json!([5, 1]));
        rejected(&room, &expect, 1, Check::Start);
        let mut four = Expect::switch(4, 8);
        four.same_starts = false;
        let same = mutate(&trace, 1, |v| {
            v["agents"] = json!([[1, 1], [6, 2], [1, 1], [5, 0]]);
            v["goals"] = json!([[6, 0], [0, 0], [6, 2], [0, 2]]);
        });
        let err = rejected(&same, &four, 1, Check::Start);
        assert!(err.what.contains("agent 2"), "{err}");
        // Wrong header values.
        rejected(
            &mutate(&trace, 1, |v| v["horizon"] = json!(9)),
            &expect,
            1,
            Check::Header,
        );
        rejected(
            &mutate(&trace, 1, |v| v["env"] = json!("predator_prey")),
            &expect,
            1,
            Check::Header,
        );
        rejected(
            &mutate(&trace, 1, |v| v["grid"] = json!([7, 4])),
            &expect,
            1,
            Check::Header,
        );
    }

    #[test]
    fn switch_start_rules_are_enforced() {
        let trace = switch_trace();
        // Per-run starts: episode 1 starting elsewhere is rejected.
        let moved = mutate(&trace, 10, |v| v["agents"][0] = json!([0, 1]));
        let err = rejected(&moved, &switch_expect(), 10, Check::Start);
        assert_eq!(
            (err.expected.as_str(), err.got.as_str()),
            ("[(1, 1), (6, 2)]", "[(0, 1), (6, 2)]")
        );
        // Per-episode starts: the same start is not rejected as a start (the obs then are wrong).
        let mut per_episode = switch_expect();
        per_episode.same_starts = false;
        rejected(&moved, &per_episode, 10, Check::Obs);
        // Fixed starts.
        let mut fixed = switch_expect();
        fixed.fixed_starts = Some(SWITCH_FIXED_STARTS[..2].to_vec());
        rejected(&trace, &fixed, 1, Check::Start);
    }

    // ---- Predator-Prey ------------------------------------------------------------------------

    /// One Predator-Prey observation with view radius 1: position, then 3×3 prey, agent and
    /// obstacle views, each listed with the x-offset major (dx = −1: dy = −1, 0, 1; dx = 0: …).
    fn ppo(pos: [f64; 2], prey: [u8; 9], agent: [u8; 9], obstacle: [u8; 9]) -> Value {
        let mut v: Vec<f64> = pos.to_vec();
        for view in [prey, agent, obstacle] {
            v.extend(view.iter().map(|&b| f64::from(b)));
        }
        json!(v)
    }

    const Z: [u8; 9] = [0; 9];

    /// 5×5, no walls, 2 agents, 2 prey, view 1, T = 3; hand-worked from docs/design.md "Predator-Prey".
    /// t = 1: agents (1,1) → (0,1) and (1,0) surround prey 0 in the corner (0,0): captured, +5
    ///        each; prey 1 (no agent on it) moves (2,2) → (2,1).
    /// t = 2: agent 1 → (2,0); prey 1 is not surrounded, untagged, moves onto (2,0).
    /// t = 3: agent 1 stays on prey 1: tag +0.1; prey 1 stays; truncated.
    #[rustfmt::skip]
    fn pp_lines() -> Vec<Value> {
        let step = |t: u64, actions: [i64; 2], agents: Value, rewards: [f64; 2], prey: Value,
                    obs: [Value; 2]| {
            json!({
                "kind": "step", "episode": 0, "t": t, "actions": actions, "agents": agents,
                "rewards": rewards, "done": [t == 3, t == 3], "terminated": false,
                "truncated": t == 3, "prey": prey, "obs": obs,
            })
        };
        let at_reset = ppo([0.25, 0.25], [1, 0, 0, 0, 0, 0, 0, 0, 1], [0, 0, 0, 0, 1, 0, 0, 0, 0], Z);
        let after1 = [
            ppo([0.0, 0.25], Z, [0, 0, 0, 0, 0, 0, 1, 0, 0], [1, 1, 1, 0, 0, 0, 0, 0, 0]),
            ppo([0.25, 0.0], [0, 0, 0, 0, 0, 0, 0, 0, 1], [0, 0, 1, 0, 0, 0, 0, 0, 0], [1, 0, 0, 1, 0, 0, 1, 0, 0]),
        ];
        let after2 = [
            ppo([0.0, 0.25], Z, Z, [1, 1, 1, 0, 0, 0, 0, 0, 0]),
            ppo([0.5, 0.0], [0, 0, 0, 0, 1, 0, 0, 0, 0], Z, [1, 0, 0, 1, 0, 0, 1, 0, 0]),
        ];
        vec![
            json!({
                "kind": "reset", "episode": 0, "env": "predator_prey", "t": 0, "horizon": 3,
                "grid": [5, 5], "walls": [], "agents": [[1, 1], [1, 1]], "prey": [[0, 0], [2, 2]],
                "obs": [at_reset.clone(), at_reset],
            }),
            step(1, [2, 1], json!([[0, 1], [1, 0]]), [5.0, 5.0], json!([null, [2, 1]]), after1),
            step(2, [4, 0], json!([[0, 1], [2, 0]]), [0.0, 0.0], json!([null, [2, 0]]), after2.clone()),
            step(3, [4, 4], json!([[0, 1], [2, 0]]), [0.0, 0.1], json!([null, [2, 0]]), after2),
        ]
    }

    fn pp_trace() -> Vec<String> {
        to_lines(&pp_lines())
    }

    fn pp_expect() -> Expect {
        Expect::predator_prey(2, (5, 5), 2, 1, 3)
    }

    #[test]
    fn valid_predator_prey_trace_passes() {
        let report = run(&pp_trace(), &pp_expect()).unwrap();
        assert_eq!((report.episodes, report.steps), (1, 3));
        assert_eq!((report.terminated, report.truncated), (0, 1));
        assert_eq!((report.captures, report.tags), (1, 1));
        assert_eq!(report.episode_captures, vec![1]);
        assert_eq!(report.starts, vec![vec![(1, 1), (1, 1)]]);
        assert_eq!(report.prey_starts, vec![vec![(0, 0), (2, 2)]]);
        // Prey 1 at (2,2) → (2,1) (action 1) and at (2,1) → (2,0) (action 1); at (2,0) it is on
        // the edge, so that stay is not counted.
        assert_eq!(report.prey_open_moves, [0, 2, 0, 0, 0]);
        assert_eq!(report.lengths, vec![3]);
        assert!((report.returns[0] - 10.1).abs() < 1e-9);
    }

    #[test]
    fn predator_prey_all_captured_terminates() {
        // The same first step with prey 0 only: the episode ends terminated at t = 1.
        let mut lines = pp_lines();
        lines.truncate(2);
        lines[0]["prey"] = json!([[0, 0]]);
        for o in lines[0]["obs"].as_array_mut().unwrap() {
            o[2 + 8] = json!(0.0);
        }
        lines[1]["prey"] = json!([null]);
        lines[1]["obs"][1][2 + 8] = json!(0.0);
        lines[1]["done"] = json!([true, true]);
        lines[1]["terminated"] = json!(true);
        let lines = to_lines(&lines);
        let expect = Expect::predator_prey(2, (5, 5), 1, 1, 3);
        let report = run(&lines, &expect).unwrap();
        assert_eq!((report.terminated, report.captures), (1, 1));
        rejected(
            &mutate(&lines, 2, |v| v["terminated"] = json!(false)),
            &expect,
            2,
            Check::Flags,
        );
        rejected(
            &mutate(&lines, 2, |v| v["done"] = json!([false, false])),
            &expect,
            2,
            Check::Done,
        );
    }

    #[test]
    fn predator_prey_wrong_reward_is_rejected() {
        let lines = mutate(&pp_trace(), 2, |v| v["rewards"][1] = json!(0.0));
        let err = rejected(&lines, &pp_expect(), 2, Check::Reward);
        assert_eq!(
            (err.what.as_str(), err.expected.as_str()),
            ("reward of agent 1", "5")
        );
        // The tag on the last step is owed too.
        let lines = mutate(&pp_trace(), 4, |v| v["rewards"][1] = json!(0.0));
        rejected(&lines, &pp_expect(), 4, Check::Reward);
        // Within f32 tolerance is fine.
        let lines = mutate(&pp_trace(), 4, |v| v["rewards"][1] = json!(0.100_000_5));
        run(&lines, &pp_expect()).unwrap();
    }

    #[test]
    fn predator_prey_teleport_is_rejected() {
        let lines = mutate(&pp_trace(), 3, |v| v["agents"][1] = json!([3, 0]));
        let err = rejected(&lines, &pp_expect(), 3, Check::Position);
        assert_eq!(
            (err.expected.as_str(), err.got.as_str()),
            ("(2, 0)", "(3, 0)")
        );
        // Moving off the grid is blocked: agent 0 at (0,1) pressing x−1 stays.
        let lines = mutate(&pp_trace(), 3, |v| v["actions"][0] = json!(2));
        run(&lines, &pp_expect()).unwrap();
        let lines = mutate(&lines, 3, |v| v["agents"][0] = json!([-1, 1]));
        rejected(&lines, &pp_expect(), 3, Check::Position);
    }

    #[test]
    fn predator_prey_prey_moving_two_cells_is_rejected() {
        let lines = mutate(&pp_trace(), 2, |v| v["prey"][1] = json!([2, 0]));
        rejected(&lines, &pp_expect(), 2, Check::PreyMove);
        let lines = mutate(&pp_trace(), 4, |v| v["prey"][1] = json!([2, -1]));
        rejected(&lines, &pp_expect(), 4, Check::PreyMove);
        let lines = mutate(&pp_trace(), 3, |v| v["prey"][0] = json!([0, 0]));
        rejected(&lines, &pp_expect(), 3, Check::PreyMove);
    }

    #[test]
    fn predator_prey_missed_and_false_captures_are_rejected() {
        let missed = mutate(&pp_trace(), 2, |v| v["prey"][0] = json!([0, 0]));
        let err = rejected(&missed, &pp_expect(), 2, Check::Capture);
        assert!(err.what.contains("prey 0"), "{err}");
        let false_capture = mutate(&pp_trace(), 3, |v| v["prey"][1] = Value::Null);
        rejected(&false_capture, &pp_expect(), 3, Check::Capture);
    }

    #[test]
    fn predator_prey_wrong_obs_entry_is_rejected() {
        let lines = mutate(&pp_trace(), 3, |v| v["obs"][1][2 + 4] = json!(0.0));
        let err = rejected(&lines, &pp_expect(), 3, Check::Obs);
        assert!(err.what.contains("prey view at dx=0, dy=0"), "{err}");
        // Own cell in the agent view reads 0 when alone.
        let lines = mutate(&pp_trace(), 3, |v| v["obs"][0][2 + 9 + 4] = json!(1.0));
        rejected(&lines, &pp_expect(), 3, Check::Obs);
        // Out-of-grid cells are obstacles.
        let lines = mutate(&pp_trace(), 2, |v| v["obs"][0][2 + 18] = json!(0.0));
        let err = rejected(&lines, &pp_expect(), 2, Check::Obs);
        assert!(err.what.contains("obstacle view at dx=-1, dy=-1"), "{err}");
        // Normalised position.
        let lines = mutate(&pp_trace(), 1, |v| v["obs"][1][1] = json!(0.2));
        rejected(&lines, &pp_expect(), 1, Check::Obs);
    }

    #[test]
    fn predator_prey_wrong_done_flag_is_rejected() {
        let lines = mutate(&pp_trace(), 4, |v| v["done"][1] = json!(false));
        rejected(&lines, &pp_expect(), 4, Check::Done);
        let lines = mutate(&pp_trace(), 2, |v| v["done"][0] = json!(true));
        rejected(&lines, &pp_expect(), 2, Check::Done);
        let lines = mutate(&pp_trace(), 4, |v| v["truncated"] = json!(false));
        rejected(&lines, &pp_expect(), 4, Check::Flags);
    }

    #[test]
    fn predator_prey_bad_starts_are_rejected() {
        let expect = pp_expect();
        let unstacked = mutate(&pp_trace(), 1, |v| v["agents"][1] = json!([1, 2]));
        rejected(&unstacked, &expect, 1, Check::Start);
        let on_agent = mutate(&pp_trace(), 1, |v| v["prey"][1] = json!([1, 1]));
        rejected(&on_agent, &expect, 1, Check::Start);
        let outside = mutate(&pp_trace(), 1, |v| v["prey"][1] = json!([5, 2]));
        rejected(&outside, &expect, 1, Check::Start);
        let few = mutate(&pp_trace(), 1, |v| v["prey"] = json!([[0, 0]]));
        rejected(&few, &expect, 1, Check::Length);
        // Release spawn range: the last column and row are never drawn.
        let mut release = pp_expect();
        release.spawn_excludes_last = true;
        run(&pp_trace(), &release).unwrap();
        let last = mutate(&pp_trace(), 1, |v| v["prey"][1] = json!([4, 2]));
        rejected(&last, &release, 1, Check::Start);
        let last = mutate(&pp_trace(), 1, |v| v["agents"] = json!([[1, 4], [1, 4]]));
        rejected(&last, &release, 1, Check::Start);
        // Scattered starts must be distinct cells.
        let mut scattered = pp_expect();
        scattered.stacked_start = false;
        let err = rejected(&pp_trace(), &scattered, 1, Check::Start);
        assert!(err.what.contains("scattered"), "{err}");
    }

    #[test]
    fn predator_prey_central_wall_is_required() {
        let mut expect = Expect::predator_prey(1, (8, 8), 1, 0, 5);
        expect.central_wall = true;
        let reset = |walls: Value| {
            to_lines(&[json!({
                "kind": "reset", "episode": 0, "env": "predator_prey", "t": 0, "horizon": 5,
                "grid": [8, 8], "walls": walls, "agents": [[0, 0]], "prey": [[7, 7]],
                "obs": [[0.0, 0.0, 0.0, 0.0, 0.0]],
            })])
        };
        rejected(&reset(json!([])), &expect, 1, Check::Walls);
        let block = json!([[3, 3], [3, 4], [4, 3], [4, 4]]);
        // A lone reset line is a complete trace only once the episode ended; here it must fail
        // on the sequence, proving the walls were accepted.
        rejected(&reset(block), &expect, 1, Check::Sequence);
    }

    // ---- helpers ------------------------------------------------------------------------------

    #[test]
    fn round2_matches_python() {
        // Values from CPython 3: round(v, 2).
        let cases = [
            (0.125, 0.12),
            (0.375, 0.38),
            (2.675, 2.67),
            (0.005, 0.01),
            (0.015, 0.01),
            (0.025, 0.03),
            (1.0 / 6.0, 0.17),
            (5.0 * 249.0 / 250.0, 4.98),
            (15.0 / 8.0, 1.88),
            (5.0 / 6.0, 0.83),
            (4.0 / 6.0, 0.67),
            (0.285, 0.28),
            (1.005, 1.0),
            (-0.125, -0.12),
            (0.0, 0.0),
            (5.0, 5.0),
        ];
        for (v, want) in cases {
            assert_eq!(round2(v), want, "round2({v})");
        }
    }

    #[test]
    fn action_deltas_follow_the_spec_order() {
        assert_eq!(action_delta(0), Some((1, 0)));
        assert_eq!(action_delta(1), Some((0, -1)));
        assert_eq!(action_delta(2), Some((-1, 0)));
        assert_eq!(action_delta(3), Some((0, 1)));
        assert_eq!(action_delta(4), Some((0, 0)));
        assert_eq!(action_delta(5), None);
    }
}
