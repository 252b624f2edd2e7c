//! Sequence replay (docs/design.md "The update"): episodes cut into chunks of at most C steps, a ring buffer
//! bounded in environment steps, and uniform sampling of B chunks into a padded [`Batch`].
//!
//! A chunk never spans two episodes (or two actor epochs): the [`ChunkBuilder`] of an env slot
//! closes its chunk when C steps are collected or the episode ends, and starts the next one from
//! the observation it ended on. Each chunk stores what acting used — messages, masks — and the
//! recurrent state at its start (R2D2 stored state), so the learner can replay it faithfully.

use std::collections::{HashMap, VecDeque};

use rand::Rng;

mod batch;

pub use batch::Batch;

/// One replayed sequence of `len` steps of one environment instance, all agents.
#[derive(Clone, Debug, PartialEq)]
pub struct Chunk {
    /// Steps in this chunk, 1 ≤ len ≤ C.
    pub len: usize,
    /// n: agents per env instance.
    pub n_agents: usize,
    /// d: observation length per agent.
    pub obs_dim: usize,
    /// P: floats per message.
    pub msg_dim: usize,
    /// Floats of recurrent state per agent (`NetDims::hidden_len`).
    pub hidden_len: usize,
    /// [len+1, n, d]: row t = observation before step t, row len = after the last step.
    pub obs: Vec<f32>,
    /// [len, n]
    pub actions: Vec<u8>,
    /// [len, n]
    pub rewards: Vec<f32>,
    /// [len+1, n]: 1 = alive before step t; row len = after the last step.
    pub alive: Vec<u8>,
    /// `[len]`: 1 = true terminal at step t.
    pub terminated: Vec<u8>,
    /// `[len]`: 1 = time-limit end at step t (bootstraps).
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
    /// `[n]` alive before the step.
    pub alive: &'a [bool],
    /// [n, hidden_len] recurrent state before the step (stored at a chunk's start).
    pub hidden: &'a [f32],
    /// [n, P]
    pub messages: &'a [f32],
    /// [n, n]
    pub listen: &'a [bool],
    /// [n, n] receiver i had sender j's intent in time.
    pub heard: &'a [bool],
    /// `[n]` executed actions (stay for done agents).
    pub actions: &'a [usize],
    /// `[n]`
    pub rewards: &'a [f32],
    /// [n, d] observation right after the step (before any auto-reset).
    pub next_obs: &'a [f32],
    /// `[n]` done flags right after the step.
    pub next_done: &'a [bool],
    /// The episode ended in a true terminal at this step.
    pub terminated: bool,
    /// The episode hit the time limit at this step.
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
    /// A builder that closes a chunk after `chunk_len` steps (C) or at an episode's end, for the
    /// sizes of [`Chunk`]; `store_state = false` stores zeros as the start state (the release).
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
///
/// Besides the chunks it keeps what the buffer is made of ([`Composition`]): each chunk is
/// tagged, once its episode has ended, with how it ended (a true terminal or the time limit),
/// and the first chunk of each episode with a hash of the episode's start observation. The
/// producer names the stream a chunk comes from ([`Replay::push_from`]: an env slot of the
/// local trainer, an actor's env row and epoch), since chunks of many episodes interleave.
#[derive(Debug)]
pub struct Replay {
    capacity_steps: usize,
    steps: usize,
    chunks: VecDeque<Chunk>,
    /// Per chunk, aligned with `chunks`.
    meta: VecDeque<ChunkMeta>,
    /// Serial number of `chunks[0]` (serials count every chunk ever inserted).
    front_serial: u64,
    /// Per stream: the serial of its open episode's first chunk still to be tagged.
    open: HashMap<u64, u64>,
    /// Held env steps by how their episode ended.
    ended_steps: [usize; 3],
    /// Start-observation hash → episodes held that started there.
    starts: HashMap<u64, usize>,
    /// Total env steps ever inserted.
    inserted: u64,
}

/// How the episode a chunk belongs to ended (as far as the replay knows).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Ending {
    /// Not yet: the episode is still running (its later chunks have not arrived).
    Open = 0,
    /// A true terminal (Switch: every agent home; Predator-Prey: every prey captured).
    Terminated = 1,
    /// The time limit (Switch: a failed episode).
    Truncated = 2,
}

#[derive(Clone, Copy, Debug)]
struct ChunkMeta {
    stream: u64,
    ending: Ending,
    /// Hash of the episode's start observation, on the episode's first chunk.
    start: Option<u64>,
}

/// What the replay holds: shares of its env steps by how their episode ended, and how many
/// distinct start scenarios its episodes began from (a replay collapsing onto one behaviour
/// shows here before the greedy return drops).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Composition {
    /// Share of held steps from episodes that hit the time limit.
    pub truncated: f64,
    /// Share of held steps from episodes that ended in a true terminal.
    pub terminated: f64,
    /// Share of held steps from episodes still running.
    pub open: f64,
    /// Distinct start observations among the episodes whose first chunk is held.
    pub distinct_starts: usize,
    /// Episodes whose first chunk is held.
    pub episodes: usize,
}

impl Replay {
    /// An empty replay that holds at most `capacity_steps` env steps (`train.replay.capacity`),
    /// evicting the oldest chunks beyond it.
    pub fn new(capacity_steps: usize) -> Self {
        Self {
            capacity_steps,
            steps: 0,
            chunks: VecDeque::new(),
            meta: VecDeque::new(),
            front_serial: 0,
            open: HashMap::new(),
            ended_steps: [0; 3],
            starts: HashMap::new(),
            inserted: 0,
        }
    }

    /// Env steps currently held.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Chunks currently held.
    pub fn chunks(&self) -> usize {
        self.chunks.len()
    }

    /// Env steps ever inserted, evicted ones included.
    pub fn inserted(&self) -> u64 {
        self.inserted
    }

    /// Insert a chunk of stream 0 ([`Self::push_from`] for producers with several streams).
    pub fn push(&mut self, chunk: Chunk) {
        self.push_from(0, chunk);
    }

    /// Insert a chunk that `stream` produced (chunks of one stream arrive in order and never
    /// span two episodes), evicting the oldest ones beyond capacity.
    pub fn push_from(&mut self, stream: u64, chunk: Chunk) {
        let serial = self.front_serial + self.chunks.len() as u64;
        let first = !self.open.contains_key(&stream);
        let start = first.then(|| hash_floats(&chunk.obs[..chunk.n_agents * chunk.obs_dim]));
        if let Some(h) = start {
            *self.starts.entry(h).or_insert(0) += 1;
            self.open.insert(stream, serial);
        }
        let ending = match (chunk.terminated.last(), chunk.truncated.last()) {
            (Some(1), _) => Ending::Terminated,
            (_, Some(1)) => Ending::Truncated,
            _ => Ending::Open,
        };
        self.steps += chunk.len;
        self.ended_steps[Ending::Open as usize] += chunk.len;
        self.inserted += chunk.len as u64;
        self.chunks.push_back(chunk);
        self.meta.push_back(ChunkMeta {
            stream,
            ending: Ending::Open,
            start,
        });
        if ending != Ending::Open {
            self.close_episode(stream, ending);
        }
        while self.steps > self.capacity_steps {
            if !self.evict_front() {
                break;
            }
        }
    }

    /// Tag every held chunk of `stream`'s open episode with how it ended.
    fn close_episode(&mut self, stream: u64, ending: Ending) {
        let Some(first) = self.open.remove(&stream) else {
            return;
        };
        let from = first.saturating_sub(self.front_serial) as usize;
        for k in from..self.chunks.len() {
            let m = &mut self.meta[k];
            if m.stream == stream && m.ending == Ending::Open {
                m.ending = ending;
                let len = self.chunks[k].len;
                self.ended_steps[Ending::Open as usize] -= len;
                self.ended_steps[ending as usize] += len;
            }
        }
    }

    fn evict_front(&mut self) -> bool {
        let (Some(old), Some(m)) = (self.chunks.pop_front(), self.meta.pop_front()) else {
            return false;
        };
        self.front_serial += 1;
        self.steps -= old.len;
        self.ended_steps[m.ending as usize] -= old.len;
        if let Some(h) = m.start
            && let Some(count) = self.starts.get_mut(&h)
        {
            *count -= 1;
            if *count == 0 {
                self.starts.remove(&h);
            }
        }
        true
    }

    /// What the buffer holds now (uniform chunk sampling replays it in these proportions,
    /// weighted by chunk length).
    pub fn composition(&self) -> Composition {
        let total = self.steps.max(1) as f64;
        let share = |e: Ending| self.ended_steps[e as usize] as f64 / total;
        Composition {
            truncated: share(Ending::Truncated),
            terminated: share(Ending::Terminated),
            open: share(Ending::Open),
            distinct_starts: self.starts.len(),
            episodes: self.starts.values().sum(),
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

/// FNV-1a over the floats' bits: the identity of a start observation.
fn hash_floats(v: &[f32]) -> u64 {
    v.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, x| {
        (h ^ u64::from(x.to_bits())).wrapping_mul(0x0000_0100_0000_01b3)
    })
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
            heard: vec![0.0; b * c * n * n],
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
                bt.heard[s * n * n + k] = ch.heard[t * n * n + k] as f32;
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
        heard: Vec::new(),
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
    fn composition_tags_each_episode_by_its_ending_and_counts_start_scenarios() {
        // Two streams interleaved: stream 1's episode hits the time limit, stream 2's ends
        // in a terminal, stream 3's is still running.
        let mut a = ChunkBuilder::new(2, N, D, P, H, true);
        let mut b = ChunkBuilder::new(2, N, D, P, H, true);
        let mut o = ChunkBuilder::new(2, N, D, P, H, true);
        let mut replay = Replay::new(100);
        let c = push(&mut a, 0, None);
        assert!(c.is_none());
        replay.push_from(1, push(&mut a, 1, None).unwrap()); // [0, 1]
        push(&mut b, 0, None);
        replay.push_from(2, push(&mut b, 1, Some(true)).unwrap()); // [0, 1] terminal
        replay.push_from(1, push(&mut a, 2, Some(false)).unwrap()); // [2] truncated
        push(&mut o, 7, None);
        replay.push_from(3, push(&mut o, 8, None).unwrap()); // [7, 8] open
        let comp = replay.composition();
        assert_eq!(replay.steps(), 7);
        assert!((comp.truncated - 3.0 / 7.0).abs() < 1e-12, "{comp:?}");
        assert!((comp.terminated - 2.0 / 7.0).abs() < 1e-12);
        assert!((comp.open - 2.0 / 7.0).abs() < 1e-12);
        // Streams 1 and 2 started from the same observation (t = 0), stream 3 from t = 7.
        assert_eq!((comp.episodes, comp.distinct_starts), (3, 2));
        // Eviction forgets the evicted chunks' steps and starts.
        let mut small = Replay::new(3);
        small.push_from(1, replay.chunks[0].clone());
        small.push_from(1, replay.chunks[2].clone()); // closes stream 1's episode: truncated
        small.push_from(3, replay.chunks[3].clone()); // evicts the first chunk
        let comp = small.composition();
        assert_eq!(small.steps(), 3);
        assert!((comp.truncated - 1.0 / 3.0).abs() < 1e-12, "{comp:?}");
        assert_eq!((comp.episodes, comp.distinct_starts), (1, 1));
    }

    #[test]
    fn batches_carry_who_heard_whom() {
        let mut b = ChunkBuilder::new(1, N, D, P, H, true);
        let c = push(&mut b, 0, None).unwrap();
        let batch = make_batch(std::iter::once(&c), 1, 2);
        assert_eq!(batch.heard[..4], [1.0, 0.0, 1.0, 1.0]);
        assert_eq!(batch.heard[4..], [0.0; 4], "padding heard nothing");
    }

    #[test]
    fn shape_check_names_the_bad_field() {
        let mut b = ChunkBuilder::new(1, N, D, P, H, true);
        let mut c = push(&mut b, 0, None).unwrap();
        c.rewards.pop();
        assert!(c.check_shapes().unwrap_err().starts_with("rewards"));
    }
}
