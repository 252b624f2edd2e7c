//! ATOC's replay (docs/design.md "The update", "Baselines"; notebook §5 item 3): each env
//! slot's steps cut into chunks of at most C consecutive steps that never cross an episode, a
//! ring bounded in env steps, uniform sampling with the caller's seeded RNG; and the attention
//! unit's labelled thoughts, a ring of their own.
//!
//! A chunk keeps what acting used, so that the update replays it as acting saw it: the thought
//! state before its first step (CoMix's `stored_state`) and the groups in force at every step
//! and at the state after its last one (the groups are not differentiable: they are data).

use std::collections::VecDeque;

use rand::Rng;

use super::atoc_groups::{Group, from_stored, to_stored};

/// A labelled thought for the attention unit: an initiator's h `[H]` and its label in [0, 1].
pub type Labelled = (Vec<f32>, f32);

/// Consecutive steps of one env slot, all agents.
#[derive(Clone, Debug, PartialEq)]
pub struct AtocChunk {
    /// Steps, 1 ≤ len ≤ C.
    pub len: usize,
    /// n.
    pub n_agents: usize,
    /// d.
    pub obs_dim: usize,
    /// H.
    pub thought: usize,
    /// `[len+1, n, d]`: row t the observation before step t, row len the one after the last.
    pub obs: Vec<f32>,
    /// `[len+1, n]`: 1 = alive before step t (row len: after the last).
    pub alive: Vec<u8>,
    /// `[len+1, n·n]`: the groups in force at step t as [`to_stored`]'s ranks (row len: at
    /// the state after the last step, what acting would use next).
    pub ranks: Vec<u8>,
    /// `[len+1, n]`: [`to_stored`]'s initiator order, per row of `ranks`.
    pub order: Vec<u8>,
    /// `[len, n]`: the moves taken (stay for done agents).
    pub actions: Vec<u8>,
    /// `[len, n]`: each agent's own reward.
    pub rewards: Vec<f32>,
    /// `[len]`: 1 = the episode ended in a true terminal at step t.
    pub terminated: Vec<u8>,
    /// `[len]`: 1 = the episode hit its time limit at step t.
    pub truncated: Vec<u8>,
    /// `[n, H]`: the thought state before step 0's thought.
    pub start: Vec<f32>,
}

impl AtocChunk {
    fn empty(n_agents: usize, obs_dim: usize, thought: usize) -> Self {
        Self {
            len: 0,
            n_agents,
            obs_dim,
            thought,
            obs: Vec::new(),
            alive: Vec::new(),
            ranks: Vec::new(),
            order: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            terminated: Vec::new(),
            truncated: Vec::new(),
            start: Vec::new(),
        }
    }

    /// The groups stored for row `t` (0..=len).
    pub fn groups(&self, t: usize) -> Vec<Group> {
        let n = self.n_agents;
        // The rows were written by `to_stored` from groups `form_groups` made, so they decode.
        from_stored(
            &self.ranks[t * n * n..(t + 1) * n * n],
            &self.order[t * n..(t + 1) * n],
            n,
        )
        .unwrap_or_default()
    }

    fn push_state(&mut self, obs: &[f32], alive: &[bool], groups: &[Group]) {
        let (ranks, order) = to_stored(groups, self.n_agents);
        self.obs.extend_from_slice(obs);
        self.alive.extend(alive.iter().map(|&a| u8::from(a)));
        self.ranks.extend(ranks);
        self.order.extend(order);
    }
}

/// One acting step of one env slot, as the builder takes it.
pub struct AtocStep<'a> {
    /// `[n, d]` the observation acted on.
    pub obs: &'a [f32],
    /// `[n]` alive before the step.
    pub alive: &'a [bool],
    /// `[n, H]` the thought state before this step's thought.
    pub before: &'a [f32],
    /// The groups in force at this step.
    pub groups: &'a [Group],
    /// `[n]` the moves taken.
    pub actions: &'a [usize],
    /// `[n]` each agent's reward.
    pub rewards: &'a [f32],
    /// `[n, d]` the observation after the step (before any reset).
    pub next_obs: &'a [f32],
    /// `[n]` alive after the step.
    pub next_alive: &'a [bool],
    /// The groups acting would use at the next state.
    pub next_groups: &'a [Group],
    /// A true terminal at this step.
    pub terminated: bool,
    /// The time limit at this step.
    pub truncated: bool,
}

/// Cuts one env slot's steps into [`AtocChunk`]s of at most C steps.
#[derive(Clone, Debug)]
pub struct AtocChunkBuilder {
    chunk_len: usize,
    current: AtocChunk,
}

impl AtocChunkBuilder {
    /// A builder for chunks of ≤ `chunk_len` steps of `n` agents.
    pub fn new(chunk_len: usize, n_agents: usize, obs_dim: usize, thought: usize) -> Self {
        Self {
            chunk_len: chunk_len.max(1),
            current: AtocChunk::empty(n_agents, obs_dim, thought),
        }
    }

    /// C.
    pub fn chunk_len(&self) -> usize {
        self.chunk_len
    }

    /// Add one step; the chunk it closed (C steps, or the episode's end).
    pub fn push(&mut self, s: &AtocStep<'_>) -> Option<AtocChunk> {
        let c = &mut self.current;
        // A later step's state and groups are the row the step before stored as its next.
        if c.len == 0 {
            c.start = s.before.to_vec();
            c.push_state(s.obs, s.alive, s.groups);
        }
        c.actions.extend(s.actions.iter().map(|&a| a as u8));
        c.rewards.extend_from_slice(s.rewards);
        c.terminated.push(u8::from(s.terminated));
        c.truncated.push(u8::from(s.truncated));
        c.push_state(s.next_obs, s.next_alive, s.next_groups);
        c.len += 1;
        let over = s.terminated || s.truncated;
        (over || c.len >= self.chunk_len).then(|| {
            let fresh = AtocChunk::empty(c.n_agents, c.obs_dim, c.thought);
            std::mem::replace(c, fresh)
        })
    }
}

/// A ring of chunks holding at most `capacity` env steps.
#[derive(Clone, Debug, Default)]
pub struct AtocReplay {
    chunks: VecDeque<AtocChunk>,
    steps: usize,
    capacity: usize,
}

impl AtocReplay {
    /// An empty ring of `capacity` env steps.
    pub fn new(capacity: usize) -> Self {
        Self {
            chunks: VecDeque::new(),
            steps: 0,
            capacity: capacity.max(1),
        }
    }

    /// Env steps held.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Add a chunk, dropping the oldest ones beyond the capacity.
    pub fn push(&mut self, chunk: AtocChunk) {
        self.steps += chunk.len;
        self.chunks.push_back(chunk);
        while self.steps > self.capacity {
            match self.chunks.pop_front() {
                Some(old) => self.steps -= old.len,
                None => break,
            }
        }
    }

    /// `b` chunks drawn uniformly with replacement; `None` while empty.
    pub fn sample<R: Rng>(&self, b: usize, rng: &mut R) -> Option<Vec<&AtocChunk>> {
        (!self.chunks.is_empty()).then(|| {
            (0..b)
                .map(|_| &self.chunks[rng.random_range(0..self.chunks.len())])
                .collect()
        })
    }
}

/// The attention unit's training pairs: an initiator's thought at its decision and the soft
/// label of its ΔQ, normalised over its episode's queue ([`super::atoc_channel::attention_labels`]).
#[derive(Clone, Debug, Default)]
pub struct AttentionPairs {
    thoughts: VecDeque<Vec<f32>>,
    labels: VecDeque<f32>,
    capacity: usize,
}

impl AttentionPairs {
    /// An empty ring of `capacity` pairs.
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            ..Self::default()
        }
    }

    /// Pairs held.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// Whether none are held.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Add one pair `(h [H], label)`, dropping the oldest beyond the capacity.
    pub fn push(&mut self, thought: Vec<f32>, label: f32) {
        self.thoughts.push_back(thought);
        self.labels.push_back(label);
        while self.labels.len() > self.capacity {
            self.thoughts.pop_front();
            self.labels.pop_front();
        }
    }

    /// `k` pairs drawn uniformly with replacement: thoughts `[k, H]`, labels `[k]`.
    pub fn sample<R: Rng>(&self, k: usize, rng: &mut R) -> Option<(Vec<f32>, Vec<f32>)> {
        if self.is_empty() {
            return None;
        }
        let (mut h, mut y) = (Vec::new(), Vec::with_capacity(k));
        for _ in 0..k {
            let i = rng.random_range(0..self.labels.len());
            h.extend_from_slice(&self.thoughts[i]);
            y.push(self.labels[i]);
        }
        Some((h, y))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn group(m: &[usize]) -> Group {
        Group {
            members: m.to_vec(),
        }
    }

    #[test]
    fn chunks_close_at_c_steps_or_the_episode_end_and_keep_the_groups_of_every_state() {
        let mut b = AtocChunkBuilder::new(2, 2, 1, 1);
        let g = [vec![group(&[0, 1])], vec![], vec![group(&[1])], vec![]];
        let mut step = |t: usize, over: bool| {
            let (x, y) = (t as f32, (t + 1) as f32);
            b.push(&AtocStep {
                obs: &[x, x],
                alive: &[true, true],
                before: &[x, -x],
                groups: &g[t],
                actions: &[t, 4],
                rewards: &[0.5, 0.0],
                next_obs: &[y, y],
                next_alive: &[true, !over],
                next_groups: &g[t + 1],
                terminated: over,
                truncated: false,
            })
        };
        assert!(step(0, false).is_none());
        let c = step(1, false).expect("C = 2 steps");
        assert_eq!(c.len, 2);
        assert_eq!(c.obs, vec![0.0, 0.0, 1.0, 1.0, 2.0, 2.0]);
        assert_eq!(c.start, vec![0.0, 0.0], "the state before step 0");
        assert_eq!(c.groups(0), g[0]);
        assert_eq!(c.groups(1), g[1]);
        assert_eq!(
            c.groups(2),
            g[2],
            "the groups at the state after the last step"
        );
        assert_eq!(c.actions, vec![0, 4, 1, 4]);
        // The episode ends after one more step: a chunk of one.
        let c = step(2, true).expect("the episode ended");
        assert_eq!((c.len, c.terminated.clone()), (1, vec![1]));
        assert_eq!(c.start, vec![2.0, -2.0]);
        assert_eq!(c.alive, vec![1, 1, 1, 0]);
        assert_eq!(c.groups(0), g[2]);
    }

    #[test]
    fn the_rings_drop_the_oldest_and_sample_with_the_rng() {
        let chunk = |len: usize| AtocChunk {
            len,
            ..AtocChunk::empty(1, 1, 1)
        };
        let mut r = AtocReplay::new(5);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        assert!(r.sample(2, &mut rng).is_none());
        r.push(chunk(3));
        r.push(chunk(2));
        assert_eq!(r.steps(), 5);
        r.push(chunk(1));
        assert_eq!(r.steps(), 3, "the oldest chunk of 3 went");
        assert_eq!(r.sample(4, &mut rng).unwrap().len(), 4);
        let mut p = AttentionPairs::new(2);
        p.push(vec![1.0, 1.0], 0.0);
        p.push(vec![2.0, 2.0], 0.5);
        p.push(vec![3.0, 3.0], 1.0);
        assert_eq!(p.len(), 2);
        let (h, y) = p.sample(6, &mut rng).unwrap();
        assert_eq!((h.len(), y.len()), (12, 6));
        assert!(y.iter().all(|&l| l > 0.0), "the first pair was dropped");
    }
}
