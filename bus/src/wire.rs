//! Conversions between what the `comix` library produces and what travels on the bus: a
//! replay [`Chunk`] ↔ a [`TransitionChunk`], a [`FinishedEpisode`] → [`EpisodeStats`]. Written
//! once here; the actor sends with [`chunk_to_wire`] and [`episode_stats`], the learner takes
//! chunks in with [`chunk_from_wire`].

use comix::replay::Chunk;
use comix::runner::FinishedEpisode;
use proto::{EpisodeStats, TransitionChunk};

/// Where a chunk or an episode comes from: the actor process, its epoch, the weights it acted
/// with, and the env row.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Origin {
    /// Actor number.
    pub actor: u32,
    /// The actor's epoch (new on every start and rejoin).
    pub epoch: u64,
    /// Weights version the agents acted with.
    pub policy_version: u64,
    /// Env row of the actor.
    pub env_slot: usize,
    /// Episode counter of that env row.
    pub episode: u64,
}

/// A chunk for the wire: `seq` numbers the actor epoch's chunks, `t0` is the step of the
/// episode at which the chunk starts, `n_actions` the env's action count.
pub fn chunk_to_wire(
    c: &Chunk,
    from: Origin,
    seq: u64,
    t0: u32,
    n_actions: usize,
) -> TransitionChunk {
    TransitionChunk {
        actor: from.actor,
        epoch: from.epoch,
        seq,
        policy_version: from.policy_version,
        env_slot: from.env_slot as u32,
        episode: from.episode,
        t0,
        n_agents: c.n_agents as u16,
        obs_dim: c.obs_dim as u16,
        n_actions: n_actions as u16,
        len: c.len as u16,
        hidden_len: c.hidden_len as u32,
        msg_dim: c.msg_dim as u16,
        obs: c.obs.clone(),
        actions: c.actions.clone(),
        rewards: c.rewards.clone(),
        alive: c.alive.clone(),
        messages: c.messages.clone(),
        listen: c.listen.clone(),
        heard: c.heard.clone(),
        terminated: c.terminated.clone(),
        truncated: c.truncated.clone(),
        hidden: c.hidden.clone(),
    }
}

/// The shapes a run's chunks must have to enter its replay.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChunkShape {
    /// Agents n.
    pub n_agents: usize,
    /// Observation length d.
    pub obs_dim: usize,
    /// Intent length P.
    pub msg_dim: usize,
    /// Recurrent state length per agent.
    pub hidden_len: usize,
}

/// Turn a validated wire chunk into a replay chunk, checking it fits this run's network.
pub fn chunk_from_wire(m: &TransitionChunk, shape: ChunkShape) -> Result<Chunk, String> {
    let ChunkShape {
        n_agents,
        obs_dim,
        msg_dim,
        hidden_len,
    } = shape;
    let fits = usize::from(m.n_agents) == n_agents
        && usize::from(m.obs_dim) == obs_dim
        && usize::from(m.msg_dim) == msg_dim
        && m.hidden_len as usize == hidden_len;
    if !fits {
        return Err(format!(
            "shape n={} d={} P={} hidden={} does not match the run's n={n_agents} d={obs_dim} P={msg_dim} hidden={hidden_len}",
            m.n_agents, m.obs_dim, m.msg_dim, m.hidden_len
        ));
    }
    let c = Chunk {
        len: usize::from(m.len),
        n_agents,
        obs_dim,
        msg_dim,
        hidden_len,
        obs: m.obs.clone(),
        actions: m.actions.clone(),
        rewards: m.rewards.clone(),
        alive: m.alive.clone(),
        terminated: m.terminated.clone(),
        truncated: m.truncated.clone(),
        messages: m.messages.clone(),
        listen: m.listen.clone(),
        heard: m.heard.clone(),
        hidden: m.hidden.clone(),
    };
    c.check_shapes()?;
    Ok(c)
}

/// The summary of a finished episode for the wire, with the intents that came late (so far,
/// for this actor) and those missing (in this episode).
pub fn episode_stats(ep: &FinishedEpisode, from: Origin, late: u64, missing: u64) -> EpisodeStats {
    let s = &ep.summary;
    EpisodeStats {
        actor: from.actor,
        epoch: from.epoch,
        policy_version: from.policy_version,
        env_slot: ep.env_slot as u32,
        episode: from.episode,
        length: s.length as u32,
        team_return: s.team_return,
        agent_returns: s.agent_returns.clone(),
        success: s.success,
        captures: s.captures,
        listened_pairs: ep.listened_pairs,
        alive_pairs: ep.alive_pairs,
        intents_late: late,
        intents_missing: missing,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A chunk of `len` steps with every field filled with distinct values.
    fn chunk(len: usize) -> Chunk {
        let (n, d, p, h) = (2, 3, 4, 5);
        let mut c = Chunk::empty(n, d, p, h);
        c.len = len;
        let ramp = |k: usize| (0..k).map(|x| x as f32 * 0.5).collect::<Vec<f32>>();
        c.obs = ramp((len + 1) * n * d);
        c.actions = (0..len * n).map(|x| (x % 5) as u8).collect();
        c.rewards = ramp(len * n);
        c.alive = vec![1; (len + 1) * n];
        c.terminated = vec![0; len];
        c.truncated = vec![0; len];
        c.messages = ramp(len * n * p);
        c.listen = (0..len * n * n).map(|x| (x % 2) as u8).collect();
        c.heard = (0..len * n * n).map(|x| ((x + 1) % 2) as u8).collect();
        c.hidden = ramp(n * h);
        c.check_shapes().expect("a well-formed test chunk");
        c
    }

    const SHAPE: ChunkShape = ChunkShape {
        n_agents: 2,
        obs_dim: 3,
        msg_dim: 4,
        hidden_len: 5,
    };

    fn origin() -> Origin {
        Origin {
            actor: 3,
            epoch: 9,
            policy_version: 12,
            env_slot: 1,
            episode: 4,
        }
    }

    #[test]
    fn a_chunk_survives_the_wire_with_its_origin_and_real_counters() {
        let c = chunk(3);
        let m = chunk_to_wire(&c, origin(), 7, 10, 5);
        let frame = proto::encode(&m).unwrap();
        let back: TransitionChunk = proto::decode(&frame).expect("a valid frame");
        assert_eq!(
            (back.actor, back.epoch, back.seq, back.policy_version),
            (3, 9, 7, 12)
        );
        assert_eq!(
            (back.env_slot, back.episode, back.t0, back.n_actions),
            (1, 4, 10, 5)
        );
        let again = chunk_from_wire(&back, SHAPE).expect("fits the run");
        assert_eq!(again, c);
    }

    #[test]
    fn a_chunk_of_another_network_is_refused_with_both_shapes_named() {
        let m = chunk_to_wire(&chunk(2), origin(), 0, 0, 5);
        let other = ChunkShape {
            msg_dim: 6,
            ..SHAPE
        };
        let err = chunk_from_wire(&m, other).unwrap_err();
        assert!(err.contains("P=4") && err.contains("P=6"), "{err}");
    }
}
