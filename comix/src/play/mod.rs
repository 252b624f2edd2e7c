//! Playing whole episodes of one environment: the one driver behind the greedy evaluation
//! (docs/design.md "Evaluation and the random floor"; the learner's `eval`) and the
//! uniform-random floor (`comix env rollout`, `comix env render`).
//!
//! [`play`] runs the episodes: reset, ask a [`Chooser`] for every agent's action, step, write
//! the trace line and the text frame, and sum the episode into a [`PlaySummary`]. What differs
//! between evaluation and the random floor is only the chooser: [`GreedyPolicy`] (argmax Q with
//! the Coordinator's argmax decisions, ε-greedy if asked) or [`UniformRandom`]. Training and the
//! actor act through [`crate::runner::Runner`] instead: E envs at once, with chunks for the replay.

mod greedy;
pub mod picture;
mod random;

use std::io::Write;

use serde::{Deserialize, Serialize};

use crate::env::{MultiAgentEnv, Scene};

pub use greedy::{GreedyPolicy, listen_bias};
pub use random::{RolloutOptions, UniformRandom, rollout_random};

/// Chooses the actions of one env step.
pub trait Chooser {
    /// A new episode begins (recurrent state back to zeros).
    fn start_episode(&mut self) {}
    /// Every agent's action `[n]` for the env's current observations `[n · obs_dim]` and done
    /// flags `[n]`; what this step's listening was.
    fn choose(&mut self, obs: &[f32], done: &[bool], actions: &mut [usize]) -> Listening;
    /// Whether [`Self::choose`] wants the agents' cells first ([`Self::see_cells`]): ATOC's
    /// initiators pick their partners by distance (docs/design.md "Baselines").
    fn needs_cells(&self) -> bool {
        false
    }
    /// The agents' current cells `[n]`, given before [`Self::choose`] when
    /// [`Self::needs_cells`].
    fn see_cells(&mut self, _cells: &[(usize, usize)]) {}
    /// The last step's listening decisions `[n · n]`, row i = receiver (c_ik = 1: agent i took in
    /// agent k's intent); `None` for a chooser without a Coordinator.
    fn listen_matrix(&self) -> Option<&[bool]> {
        None
    }
}

/// One frame of an episode, for a [`FrameSink`]: the state after a reset (no actions) or a step.
pub struct Frame<'a> {
    /// Episode number within the call to [`play`].
    pub episode: u64,
    /// Env step within the episode (0 after the reset).
    pub t: usize,
    /// The state in grid cells.
    pub scene: Scene,
    /// The state as the env's text frame.
    pub text: String,
    /// The actions that led here and what they paid (`None` after a reset).
    pub step: Option<(&'a [usize], &'a [f32])>,
    /// Who listened to whom in the step that led here `[n · n]`.
    pub listen: Option<&'a [bool]>,
}

/// Receives the frames of an episode (the terminal animation and the GIF of `comix eval`).
pub trait FrameSink {
    /// Take one frame.
    ///
    /// # Errors
    /// Whatever writing the frame out returns.
    fn frame(&mut self, frame: &Frame<'_>) -> std::io::Result<()>;
}

/// Listening of one step: listened pairs (i, k) and alive ordered pairs i ≠ k.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Listening {
    /// Pairs where agent i took in agent k's intent.
    pub listened: u64,
    /// Ordered pairs of distinct alive agents.
    pub alive_pairs: u64,
}

/// Where an episode's lines go: the JSON-line trace of `comix env rollout --trace` and the
/// text frames of `comix env render`.
#[derive(Default)]
pub struct Outputs<'a> {
    /// One JSON line per reset and per step.
    pub trace: Option<&'a mut dyn Write>,
    /// A header line (`episode e t=… actions=[…] rewards=[…]`) and a frame per reset and step.
    pub render: Option<&'a mut dyn Write>,
    /// Every frame with its scene and listening (animations, images).
    pub frames: Option<&'a mut dyn FrameSink>,
}

/// What a number of episodes measured (also `best/best.json`'s and `summary.json`'s `eval`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlaySummary {
    /// Episodes played.
    pub episodes: usize,
    /// Mean team return (sum of the agents' returns) per episode (`eval/team_return`).
    pub mean_team_return: f64,
    /// Population standard deviation of the team return (`eval/team_return_std`).
    pub std_team_return: f64,
    /// Switch: share of episodes with every agent home.
    pub success_rate: Option<f64>,
    /// Predator-Prey: mean prey captured per episode.
    pub mean_captures: Option<f64>,
    /// Mean episode length in env steps (`eval/episode_length`).
    pub mean_length: f64,
    /// Listened pairs / alive pairs over all steps (0 for a policy that never listens).
    pub coord_rate: f64,
}

/// Play `episodes` episodes of `env` with `chooser`. The first starts with `reset(Some(seed))`,
/// later ones with `reset(None)`, so one seed gives one sequence of episodes.
///
/// # Errors
/// Whatever writing to the outputs returns.
pub fn play<E: MultiAgentEnv>(
    env: &mut E,
    chooser: &mut dyn Chooser,
    episodes: usize,
    seed: u64,
    mut out: Outputs<'_>,
) -> std::io::Result<PlaySummary> {
    let n = env.info().n_agents;
    let (mut actions, mut rewards) = (vec![0usize; n], vec![0f32; n]);
    let mut tally = Tally::default();
    for ep in 0..episodes as u64 {
        env.reset((ep == 0).then_some(seed));
        chooser.start_episode();
        out.reset(env, ep)?;
        loop {
            if chooser.needs_cells() {
                chooser.see_cells(&env.scene().agents);
            }
            tally.listening(chooser.choose(env.obs(), env.done(), &mut actions));
            let step = env.step(&actions);
            let over = step.episode_over();
            rewards.copy_from_slice(step.rewards);
            out.step(env, ep, &actions, &rewards)?;
            if let Some(sink) = out.frames.as_deref_mut() {
                sink.frame(&Frame {
                    episode: ep,
                    t: env.t(),
                    scene: env.scene(),
                    text: env.render(),
                    step: Some((actions.as_slice(), rewards.as_slice())),
                    listen: chooser.listen_matrix(),
                })?;
            }
            if over {
                break;
            }
        }
        tally.episode(env);
    }
    Ok(tally.summary(episodes))
}

impl Outputs<'_> {
    /// The lines of the state after a reset.
    fn reset(&mut self, env: &dyn MultiAgentEnv, episode: u64) -> std::io::Result<()> {
        if let Some(w) = self.trace.as_deref_mut() {
            writeln!(w, "{}", env.trace_reset(episode))?;
        }
        if let Some(w) = self.render.as_deref_mut() {
            writeln!(w, "episode {episode} t=0 reset")?;
            w.write_all(env.render().as_bytes())?;
        }
        if let Some(sink) = self.frames.as_deref_mut() {
            sink.frame(&Frame {
                episode,
                t: 0,
                scene: env.scene(),
                text: env.render(),
                step: None,
                listen: None,
            })?;
        }
        Ok(())
    }

    /// The lines of the step just taken with `actions`, which paid `rewards`.
    fn step(
        &mut self,
        env: &dyn MultiAgentEnv,
        episode: u64,
        actions: &[usize],
        rewards: &[f32],
    ) -> std::io::Result<()> {
        if let Some(w) = self.render.as_deref_mut() {
            writeln!(
                w,
                "episode {episode} t={} actions={actions:?} rewards={:?}",
                env.t(),
                rewards
            )?;
            w.write_all(env.render().as_bytes())?;
        }
        if let Some(w) = self.trace.as_deref_mut() {
            writeln!(w, "{}", env.trace_step(episode, actions))?;
        }
        Ok(())
    }
}

/// Running sums over the episodes played.
#[derive(Default)]
struct Tally {
    returns: Vec<f64>,
    length: f64,
    successes: Option<usize>,
    captures: Option<f64>,
    listening: Listening,
}

impl Tally {
    fn listening(&mut self, l: Listening) {
        self.listening.listened += l.listened;
        self.listening.alive_pairs += l.alive_pairs;
    }

    fn episode(&mut self, env: &dyn MultiAgentEnv) {
        let s = env.episode_summary();
        self.returns.push(f64::from(s.team_return));
        self.length += s.length as f64;
        if let Some(ok) = s.success {
            *self.successes.get_or_insert(0) += usize::from(ok);
        }
        if let Some(c) = s.captures {
            *self.captures.get_or_insert(0.0) += f64::from(c);
        }
    }

    fn summary(&self, episodes: usize) -> PlaySummary {
        let k = episodes.max(1) as f64;
        let mean = self.returns.iter().sum::<f64>() / k;
        let var = self
            .returns
            .iter()
            .map(|r| (r - mean) * (r - mean))
            .sum::<f64>()
            / k;
        let l = self.listening;
        PlaySummary {
            episodes,
            mean_team_return: mean,
            std_team_return: var.sqrt(),
            success_rate: self.successes.map(|s| s as f64 / k),
            mean_captures: self.captures.map(|c| c / k),
            mean_length: self.length / k,
            coord_rate: if l.alive_pairs == 0 {
                0.0
            } else {
                l.listened as f64 / l.alive_pairs as f64
            },
        }
    }
}
