//! Sequence replay (SPEC §3): episodes cut into chunks of at most C steps, a ring buffer
//! bounded in environment steps, and uniform sampling of B chunks into a padded [`Batch`].
//!
//! A chunk never spans two episodes (or two actor epochs): the [`ChunkBuilder`] of an env slot
//! closes its chunk when C steps are collected or the episode ends, and starts the next one from
//! the observation it ended on. Each chunk stores what acting used — messages, masks — and the
//! recurrent state at its start (R2D2 stored state), so the learner can replay it faithfully.

use std::collections::VecDeque;

use rand::Rng;

use crate::learn::Batch;

/// One replayed sequence of `len` steps of one environment instance, all agents.
#[derive(Clone, Debug, PartialEq)]
pub struct Chunk {
    /// Steps in this chunk, 1 ≤ len ≤ C.
    pub len: usize,
    pub n_agents: usize,
    pub obs_dim: usize,
    pub msg_dim: usize,
    pub hidden_len: usize,
    /// [len+1, n, d]: row t = observation before step t, row len = after the last step.
    pub obs: Vec<f32>,
    /// [len, n]
    pub actions: Vec<u8>,
    /// [len, n]
    pub rewards: Vec<f32>,
    /// [len+1, n]: 1 = alive before step t; row len = after the last step.
    pub alive: Vec<u8>,
    /// [len]: 1 = true terminal at step t.
    pub terminated: Vec<u8>,
    /// [len]: 1 = time-limit end at step t (bootstraps).
    pub truncated: Vec<u8>,
    /// [len, n, P]: messages as sent when acting (zeros where an agent sent nothing).
    pub messages: Vec<f32>,
    /// [len, n, n]: the mask c_ij acting used (0 where j's intent did not arrive).
    pub listen: Vec<u8>,
    /// [len, n, n]: 1 where receiver i had sender j's intent in time (both alive, i ≠ j).
    pub heard: Vec<u8>,
    /// [n, hidden_len]: recurrent state at the chunk's first step.
    pub hidden: Vec<f32>,
}

/// What one acting step of one env instance produced, as the builder consumes it.
pub struct StepRecord<'a> {
    /// [n, d] observation the agents acted on.
    pub obs: &'a [f32],
    /// [n] alive before the step.
    pub alive: &'a [bool],
    /// [n, hidden_len] recurrent state before the step (stored at a chunk's start).
    pub hidden: &'a [f32],
    /// [n, P]
    pub messages: &'a [f32],
    /// [n, n]
    pub listen: &'a [bool],
    /// [n, n] receiver i had sender j's intent in time.
    pub heard: &'a [bool],
    /// [n] executed actions (stay for done agents).
    pub actions: &'a [usize],
    /// [n]
    pub rewards: &'a [f32],
    /// [n, d] observation right after the step (before any auto-reset).
    pub next_obs: &'a [f32],
    /// [n] done flags right after the step.
    pub next_done: &'a [bool],
    pub terminated: bool,
    pub truncated: bool,
}

/// Cuts one env instance's stream of steps into [`Chunk`]s.
#[derive(Clone, Debug)]
pub struct ChunkBuilder {
    chunk_len: usize,
    store_state: bool,
    current: Chunk,
}

impl ChunkBuilder {
    pub fn new(
        chunk_len: usize,
        n_agents: usize,
        obs_dim: usize,
        msg_dim: usize,
        hidden_len: usize,
        store_state: bool,
    ) -> Self {
        let current = Chunk::empty(n_agents, obs_dim, msg_dim, hidden_len);
        Self {
            chunk_len,
            store_state,
            current,
        }
    }

    /// Steps collected in the open chunk.
    pub fn pending(&self) -> usize {
        self.current.len
    }

    /// Drop the open chunk (an actor restart: sequences are never spliced across it).
    pub fn discard(&mut self) {
        self.clear();
    }

    /// Add one step; returns the chunk it completed, if any (C steps, or the episode ended).
    pub fn push(&mut self, s: &StepRecord<'_>) -> Option<Chunk> {
        let n = self.current.n_agents;
        let c = &mut self.current;
        if c.len == 0 {
            c.obs.extend_from_slice(s.obs);
            c.alive.extend(s.alive.iter().map(|&a| a as u8));
            if self.store_state {
                c.hidden.extend_from_slice(s.hidden);
            } else {
                c.hidden.resize(n * c.hidden_len, 0.0);
            }
        }
        c.len += 1;
        c.obs.extend_from_slice(s.next_obs);
        c.alive.extend(s.next_done.iter().map(|&d| (!d) as u8));
        c.actions.extend(s.actions.iter().map(|&a| a as u8));
        c.rewards.extend_from_slice(s.rewards);
        c.terminated.push(s.terminated as u8);
        c.truncated.push(s.truncated as u8);
        c.messages.extend_from_slice(s.messages);
        c.listen.extend(s.listen.iter().map(|&l| l as u8));
        c.heard.extend(s.heard.iter().map(|&l| l as u8));
        let episode_over = s.terminated || s.truncated;
        if c.len == self.chunk_len || episode_over {
            let done = std::mem::replace(c, empty_like(c));
            Some(done)
        } else {
            None
        }
    }

    fn clear(&mut self) {
        self.current = empty_like(&self.current);
    }
}

fn empty_like(c: &Chunk) -> Chunk {
    Chunk::empty(c.n_agents, c.obs_dim, c.msg_dim, c.hidden_len)
}

impl Chunk {
    /// A chunk of no steps with these sizes (what a builder starts from).
    pub fn empty(n_agents: usize, obs_dim: usize, msg_dim: usize, hidden_len: usize) -> Self {
        Chunk {
            len: 0,
            n_agents,
            obs_dim,
            msg_dim,
            hidden_len,
            obs: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            alive: Vec::new(),
            terminated: Vec::new(),
            truncated: Vec::new(),
            messages: Vec::new(),
            listen: Vec::new(),
            heard: Vec::new(),
            hidden: Vec::new(),
        }
    }

    /// Check every array against the shapes; used on chunks arriving from the wire.
    pub fn check_shapes(&self) -> Result<(), String> {
        let (t, n, d, p, h) = (
            self.len,
            self.n_agents,
            self.obs_dim,
            self.msg_dim,
            self.hidden_len,
        );
        let want = [
            ("obs", self.obs.len(), (t + 1) * n * d),
            ("actions", self.actions.len(), t * n),
            ("rewards", self.rewards.len(), t * n),
            ("alive", self.alive.len(), (t + 1) * n),
            ("terminated", self.terminated.len(), t),
            ("truncated", self.truncated.len(), t),
            ("messages", self.messages.len(), t * n * p),
            ("listen", self.listen.len(), t * n * n),
            ("heard", self.heard.len(), t * n * n),
            ("hidden", self.hidden.len(), n * h),
        ];
        if t == 0 {
            return Err("len: a chunk holds at least one step".into());
        }
        for (name, got, expected) in want {
            if got != expected {
                return Err(format!("{name}: {got} values, expected {expected}"));
            }
        }
        Ok(())
    }
}

/// Ring buffer of chunks bounded by the number of environment steps they hold.
#[derive(Debug)]
pub struct Replay {
    capacity_steps: usize,
    steps: usize,
    chunks: VecDeque<Chunk>,
    /// Total env steps ever inserted.
    inserted: u64,
}

impl Replay {
    pub fn new(capacity_steps: usize) -> Self {
        Self {
            capacity_steps,
            steps: 0,
            chunks: VecDeque::new(),
            inserted: 0,
        }
    }

    /// Env steps currently held.
    pub fn steps(&self) -> usize {
        self.steps
    }

    pub fn chunks(&self) -> usize {
        self.chunks.len()
    }

    pub fn inserted(&self) -> u64 {
        self.inserted
    }

    /// Insert a chunk, evicting the oldest ones beyond capacity.
    pub fn push(&mut self, chunk: Chunk) {
        self.steps += chunk.len;
        self.inserted += chunk.len as u64;
        self.chunks.push_back(chunk);
        while self.steps > self.capacity_steps {
            match self.chunks.pop_front() {
                Some(old) => self.steps -= old.len,
                None => break,
            }
        }
    }

    /// Sample `b` chunks uniformly (distinct when the buffer holds at least `b`) into a batch
    /// padded to `c` steps. `None` if the buffer is empty.
    pub fn sample<R: Rng>(&self, b: usize, c: usize, rng: &mut R) -> Option<Batch> {
        if self.chunks.is_empty() {
            return None;
        }
        let picks: Vec<usize> = if self.chunks.len() >= b {
            rand::seq::index::sample(rng, self.chunks.len(), b).into_vec()
        } else {
            (0..b)
                .map(|_| rng.random_range(0..self.chunks.len()))
                .collect()
        };
        Some(make_batch(picks.iter().map(|&i| &self.chunks[i]), b, c))
    }
}

/// Lay chunks out as a [`Batch`] of `c` steps each: chunks shorter than `c` are padded with
/// `valid = 0` steps (zeros; their next observation repeats the last one).
pub fn make_batch<'a>(chunks: impl Iterator<Item = &'a Chunk>, b: usize, c: usize) -> Batch {
    let mut batch: Option<Batch> = None;
    for (row, ch) in chunks.take(b).enumerate() {
        let (n, d, p, h) = (ch.n_agents, ch.obs_dim, ch.msg_dim, ch.hidden_len);
        let bt = batch.get_or_insert_with(|| Batch {
            b,
            c,
            obs: vec![0.0; b * (c + 1) * n * d],
            actions: vec![0; b * c * n],
            rewards: vec![0.0; b * c * n],
            alive: vec![0.0; b * (c + 1) * n],
            terminated: vec![0.0; b * c],
            truncated: vec![0.0; b * c],
            valid: vec![0.0; b * c],
            messages: vec![0.0; b * c * n * p],
            listen: vec![0.0; b * c * n * n],
            hidden0: vec![0.0; b * n * h],
        });
        let len = ch.len.min(c);
        // [B, C+1, n, d]: real rows, then the last observation repeated for padding.
        for t in 0..=c {
            let src = t.min(len);
            let dst = (row * (c + 1) + t) * n * d;
            bt.obs[dst..dst + n * d].copy_from_slice(&ch.obs[src * n * d..(src + 1) * n * d]);
            if t <= len {
                let dst = (row * (c + 1) + t) * n;
                for i in 0..n {
                    bt.alive[dst + i] = ch.alive[t * n + i] as f32;
                }
            }
        }
        for t in 0..len {
            let s = row * c + t;
            bt.valid[s] = 1.0;
            bt.terminated[s] = ch.terminated[t] as f32;
            bt.truncated[s] = ch.truncated[t] as f32;
            for i in 0..n {
                bt.actions[s * n + i] = i64::from(ch.actions[t * n + i]);
                bt.rewards[s * n + i] = ch.rewards[t * n + i];
            }
            bt.messages[s * n * p..(s + 1) * n * p]
                .copy_from_slice(&ch.messages[t * n * p..(t + 1) * n * p]);
            for k in 0..n * n {
                bt.listen[s * n * n + k] = ch.listen[t * n * n + k] as f32;
            }
        }
        bt.hidden0[row * n * h..(row + 1) * n * h].copy_from_slice(&ch.hidden);
    }
    // The caller never passes an empty iterator (sample() checks), but stay total.
    batch.unwrap_or(Batch {
        b: 0,
        c,
        obs: Vec::new(),
        actions: Vec::new(),
        rewards: Vec::new(),
        alive: Vec::new(),
        terminated: Vec::new(),
        truncated: Vec::new(),
        valid: Vec::new(),
        messages: Vec::new(),
        listen: Vec::new(),
        hidden0: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    const N: usize = 2;
    const D: usize = 3;
    const P: usize = 4;
    const H: usize = 2;

    /// Push step `t` of a fake episode whose obs encode the step index.
    fn push(b: &mut ChunkBuilder, t: usize, end: Option<bool>) -> Option<Chunk> {
        let obs = vec![t as f32; N * D];
        let next = vec![(t + 1) as f32; N * D];
        let hidden = vec![10.0 + t as f32; N * H];
        let msgs = vec![t as f32; N * P];
        let listen = vec![true, false, true, true];
        let rewards = vec![1.0, 2.0];
        let done_flag = end.is_some();
        b.push(&StepRecord {
            obs: &obs,
            alive: &[true, true],
            hidden: &hidden,
            messages: &msgs,
            listen: &listen,
            heard: &listen,
            actions: &[t % 5, 4],
            rewards: &rewards,
            next_obs: &next,
            next_done: &[done_flag, done_flag],
            terminated: end == Some(true),
            truncated: end == Some(false),
        })
    }

    #[test]
    fn chunks_close_at_length_and_at_episode_end() {
        let mut b = ChunkBuilder::new(3, N, D, P, H, true);
        assert!(push(&mut b, 0, None).is_none());
        assert!(push(&mut b, 1, None).is_none());
        let c = push(&mut b, 2, None).expect("third step closes a C=3 chunk");
        assert_eq!(c.len, 3);
        assert_eq!(c.obs.len(), 4 * N * D);
        assert_eq!(
            c.obs[3 * N * D],
            3.0,
            "last obs row is the observation after the last step"
        );
        assert_eq!(
            c.hidden,
            vec![10.0; N * H],
            "stored state is the state at the chunk's start"
        );
        c.check_shapes().unwrap();
        // The next chunk starts where the last ended and is closed by the terminal step.
        assert!(push(&mut b, 3, None).is_none());
        let c = push(&mut b, 4, Some(true)).expect("episode end closes the chunk");
        assert_eq!(c.len, 2);
        assert_eq!(c.obs[0], 3.0);
        assert_eq!(c.hidden, vec![13.0; N * H]);
        assert_eq!(c.terminated, vec![0, 1]);
        assert_eq!(
            c.alive[2 * N..],
            [0, 0],
            "alive after the final step reflects done"
        );
        assert_eq!(b.pending(), 0);
    }

    #[test]
    fn zero_state_when_not_stored() {
        let mut b = ChunkBuilder::new(1, N, D, P, H, false);
        let c = push(&mut b, 5, None).unwrap();
        assert_eq!(c.hidden, vec![0.0; N * H]);
    }

    #[test]
    fn replay_evicts_by_env_steps_and_pads_batches() {
        let mut b = ChunkBuilder::new(2, N, D, P, H, true);
        let mut replay = Replay::new(5);
        for t in 0..6 {
            let end = if t == 2 { Some(false) } else { None };
            if let Some(c) = push(&mut b, t, end) {
                replay.push(c);
            }
        }
        // Chunks: [0,1] (2), [2] (1, truncated), [3,4] (2), [5] open → 5 steps held.
        assert_eq!(replay.steps(), 5);
        assert_eq!(replay.chunks(), 3);
        let c = push(&mut b, 6, None).unwrap();
        replay.push(c);
        assert_eq!(
            replay.steps(),
            5,
            "oldest chunk evicted to stay within 5 steps"
        );
        assert_eq!(replay.chunks(), 3);
        assert_eq!(replay.inserted(), 7);

        let short = Chunk {
            ..replay.chunks[0].clone()
        };
        assert_eq!(short.len, 1);
        let batch = make_batch(std::iter::once(&short), 1, 2);
        assert_eq!(batch.valid, vec![1.0, 0.0]);
        assert_eq!(batch.obs.len(), 3 * N * D);
        assert_eq!(
            batch.obs[2 * N * D],
            batch.obs[N * D],
            "padding repeats the last obs"
        );
        assert_eq!(batch.listen[..4], [1.0, 0.0, 1.0, 1.0]);
        assert_eq!(batch.listen[4..], [0.0; 4]);

        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let batch = replay.sample(2, 2, &mut rng).unwrap();
        assert_eq!(batch.b, 2);
        assert_eq!(batch.actions.len(), 2 * 2 * N);
    }

    #[test]
    fn shape_check_names_the_bad_field() {
        let mut b = ChunkBuilder::new(1, N, D, P, H, true);
        let mut c = push(&mut b, 0, None).unwrap();
        c.rewards.pop();
        assert!(c.check_shapes().unwrap_err().starts_with("rewards"));
    }
}
