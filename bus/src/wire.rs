//! Conversions between what the `comix` library produces and what travels on the bus: a
//! replay [`Chunk`] ↔ a [`TransitionChunk`], a [`FinishedEpisode`] → [`EpisodeStats`]. Written
//! once here; the actor sends with [`chunk_to_wire`] and [`episode_stats`], the learner takes
//! chunks in with [`chunk_from_wire`]; the IC3Net baseline's on-policy [`Rollout`] ↔ an
//! [`EpisodeBatch`] ([`batch_to_wire`], [`batch_from_wire`]); the ATOC baseline's chunk and
//! an ended episode's labelled thoughts ↔ a [`GroupedChunk`] ([`grouped_to_wire`],
//! [`grouped_from_wire`]).

use comix::baseline::atoc::AtocDims;
use comix::baseline::atoc_groups::from_stored;
use comix::baseline::atoc_replay::{AtocChunk, Labelled};
use comix::baseline::ic3net::Ic3Dims;
use comix::baseline::ic3net_train::Rollout;
use comix::replay::Chunk;
use comix::runner::FinishedEpisode;
use proto::{EpisodeBatch, EpisodeStats, GroupedChunk, TransitionChunk};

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

/// An actor's rollout (heard over the bus) for the wire: `from` the actor, its epoch and the
/// weights version every step was acted with; `window` the BPTT window the rollout was cut by.
pub fn batch_to_wire(
    r: &Rollout,
    dims: Ic3Dims,
    from: Origin,
    seq: u64,
    window: usize,
) -> EpisodeBatch {
    let flags = |v: &[f32]| v.iter().map(|&x| u8::from(x > 0.5)).collect::<Vec<u8>>();
    let (e, n) = (r.envs, dims.n_agents);
    let heard = match &r.heard {
        Some(h) => flags(h),
        None => (0..r.steps_t * e * n * n)
            .map(|k| u8::from((k / n) % n != k % n))
            .collect(),
    };
    EpisodeBatch {
        actor: from.actor,
        epoch: from.epoch,
        seq,
        policy_version: from.policy_version,
        n_envs: e as u16,
        n_agents: n as u16,
        obs_dim: dims.obs_dim as u16,
        n_actions: dims.n_actions as u16,
        hidden: dims.hidden as u32,
        steps: r.steps_t as u32,
        window: window as u32,
        env_steps: r.env_steps as u64,
        talk_rate: r.talk_rate.clamp(0.0, 1.0),
        obs: r.obs.clone(),
        alive: flags(&r.alive),
        moves: r.moves.iter().map(|&m| m as u8).collect(),
        gates: r.gates.iter().map(|&g| u8::from(g > 0)).collect(),
        returns: r.ret.clone(),
        heard,
        window_h: r.window_starts.iter().flat_map(|w| w.0.clone()).collect(),
        window_c: r.window_starts.iter().flat_map(|w| w.1.clone()).collect(),
        window_gates: flags(
            &r.window_starts
                .iter()
                .flat_map(|w| w.2.clone())
                .collect::<Vec<_>>(),
        ),
    }
}

/// A validated wire batch as a rollout, checking it fits this run's network (`dims`) and BPTT
/// window.
pub fn batch_from_wire(m: &EpisodeBatch, dims: Ic3Dims, window: usize) -> Result<Rollout, String> {
    let want = (
        dims.n_agents,
        dims.obs_dim,
        dims.n_actions,
        dims.hidden,
        window,
    );
    let got = (
        usize::from(m.n_agents),
        usize::from(m.obs_dim),
        usize::from(m.n_actions),
        m.hidden as usize,
        m.window as usize,
    );
    if got != want {
        return Err(format!(
            "(agents, obs_dim, actions, hidden, window) = {got:?}, the run's are {want:?}"
        ));
    }
    let floats = |v: &[u8]| v.iter().map(|&x| f32::from(x)).collect::<Vec<f32>>();
    let (e, n, h) = (usize::from(m.n_envs), dims.n_agents, dims.hidden);
    let windows = (m.steps as usize).div_ceil(window.max(1));
    let window_starts = (0..windows)
        .map(|w| {
            let (sh, sg) = (
                w * e * n * h..(w + 1) * e * n * h,
                w * e * n..(w + 1) * e * n,
            );
            (
                m.window_h[sh.clone()].to_vec(),
                m.window_c[sh].to_vec(),
                floats(&m.window_gates[sg]),
            )
        })
        .collect();
    let r = Rollout {
        envs: e,
        steps_t: m.steps as usize,
        obs: m.obs.clone(),
        alive: floats(&m.alive),
        moves: m.moves.iter().map(|&x| i64::from(x)).collect(),
        gates: m.gates.iter().map(|&x| i64::from(x)).collect(),
        ret: m.returns.clone(),
        heard: Some(floats(&m.heard)),
        window_starts,
        env_steps: m.env_steps as usize,
        episodes: Vec::new(),
        talk_rate: m.talk_rate,
    };
    r.check(dims, window)?;
    if r.env_steps == 0 || r.env_steps > r.steps_t * e {
        // The loss's divisor: at least one step, at most one per env row and step.
        return Err(format!(
            "env_steps is {}, with {} steps of {e} envs",
            r.env_steps, r.steps_t
        ));
    }
    Ok(r)
}

/// An ATOC chunk for the wire, with the labelled thoughts `(h [H], label)` of the episode it
/// ends (none otherwise); `seq` numbers the actor epoch's chunks.
pub fn grouped_to_wire(
    c: &AtocChunk,
    labelled: &[Labelled],
    n_actions: usize,
    from: Origin,
    seq: u64,
) -> GroupedChunk {
    GroupedChunk {
        actor: from.actor,
        epoch: from.epoch,
        seq,
        policy_version: from.policy_version,
        env_slot: from.env_slot as u32,
        n_agents: c.n_agents as u16,
        obs_dim: c.obs_dim as u16,
        n_actions: n_actions as u16,
        thought: c.thought as u32,
        len: c.len as u32,
        obs: c.obs.clone(),
        alive: c.alive.clone(),
        ranks: c.ranks.clone(),
        order: c.order.clone(),
        actions: c.actions.clone(),
        rewards: c.rewards.clone(),
        terminated: c.terminated.clone(),
        truncated: c.truncated.clone(),
        start: c.start.clone(),
        label_thoughts: labelled.iter().flat_map(|(h, _)| h.clone()).collect(),
        labels: labelled.iter().map(|(_, y)| *y).collect(),
    }
}

/// A validated wire chunk as an ATOC chunk and its labelled thoughts, checking it fits this
/// run's network (`dims`) and that every state's groups decode (each a distinct initiator
/// followed by its members in order).
pub fn grouped_from_wire(
    m: &GroupedChunk,
    dims: AtocDims,
) -> Result<(AtocChunk, Vec<Labelled>), String> {
    let want = (dims.n_agents, dims.obs_dim, dims.n_actions, dims.thought);
    let got = (
        usize::from(m.n_agents),
        usize::from(m.obs_dim),
        usize::from(m.n_actions),
        m.thought as usize,
    );
    if got != want {
        return Err(format!(
            "(agents, obs_dim, actions, thought) = {got:?}, the run's are {want:?}"
        ));
    }
    let (n, h) = (dims.n_agents, dims.thought);
    for t in 0..=m.len as usize {
        from_stored(
            &m.ranks[t * n * n..(t + 1) * n * n],
            &m.order[t * n..(t + 1) * n],
            n,
        )
        .map_err(|e| format!("state {t}: {e}"))?;
    }
    let chunk = AtocChunk {
        len: m.len as usize,
        n_agents: n,
        obs_dim: dims.obs_dim,
        thought: h,
        obs: m.obs.clone(),
        alive: m.alive.clone(),
        ranks: m.ranks.clone(),
        order: m.order.clone(),
        actions: m.actions.clone(),
        rewards: m.rewards.clone(),
        terminated: m.terminated.clone(),
        truncated: m.truncated.clone(),
        start: m.start.clone(),
    };
    let labelled = m
        .label_thoughts
        .chunks_exact(h.max(1))
        .zip(&m.labels)
        .map(|(x, &y)| (x.to_vec(), y))
        .collect();
    Ok((chunk, labelled))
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

    /// A tiny Switch's IC3Net batch.
    fn batch() -> (Rollout, Ic3Dims) {
        use comix::baseline::ic3net_train::{Ic3Learner, Ic3Settings, make_envs, sampler};
        use comix::env::{EnvConfig, SwitchConfig};
        let env = EnvConfig::Switch(SwitchConfig {
            n_agents: 2,
            horizon: 12,
            ..SwitchConfig::default()
        });
        let dims = Ic3Dims::of(&env.info(), 4, 1);
        let learner = Ic3Learner::new(dims, Ic3Settings::default(), 1);
        let r = learner.play(&mut make_envs(&env, 2, 3), false, &mut sampler(2));
        (r, dims)
    }

    #[test]
    fn an_episode_batch_survives_the_wire_and_one_of_another_network_is_refused() {
        let (r, dims) = batch();
        let m = batch_to_wire(&r, dims, origin(), 5, 10);
        let frame = proto::encode(&m).unwrap();
        let back: EpisodeBatch = proto::decode(&frame).expect("a valid frame");
        assert_eq!(
            (back.actor, back.epoch, back.seq, back.policy_version),
            (3, 9, 5, 12)
        );
        let again = batch_from_wire(&back, dims, 10).expect("fits the run");
        assert_eq!(
            (again.envs, again.steps_t, again.env_steps),
            (r.envs, r.steps_t, r.env_steps)
        );
        assert_eq!(
            (&again.obs, &again.moves, &again.gates),
            (&r.obs, &r.moves, &r.gates)
        );
        assert_eq!((&again.alive, &again.ret), (&r.alive, &r.ret));
        assert_eq!(again.window_starts, r.window_starts);
        // One process heard every talker: the wire says so pair by pair.
        let n = dims.n_agents;
        let heard = again.heard.expect("a mask");
        assert!(
            heard
                .iter()
                .enumerate()
                .all(|(k, &x)| x == f32::from((k / n) % n != k % n))
        );
        let other = Ic3Dims { hidden: 8, ..dims };
        assert!(
            batch_from_wire(&back, other, 10)
                .unwrap_err()
                .contains("hidden")
        );
        assert!(
            batch_from_wire(&back, dims, 5).is_err(),
            "another BPTT window"
        );
        // A frame whose lengths disagree with its shape is refused at decoding.
        let mut cut = m.clone();
        cut.returns.pop();
        let bad = proto::encode(&cut).unwrap();
        assert!(proto::decode::<EpisodeBatch>(&bad).is_err());
    }

    /// An ATOC chunk that ends an episode, with its labelled thoughts (a tiny Switch,
    /// everyone initiating).
    fn grouped() -> (AtocChunk, Vec<(Vec<f32>, f32)>, AtocDims) {
        use comix::baseline::atoc::AtocNet;
        use comix::baseline::atoc_train::{AtocActing, AtocSettings};
        use comix::env::{EnvConfig, SwitchConfig};
        use comix::explore::ActionSelection;
        let env = EnvConfig::Switch(SwitchConfig {
            n_agents: 2,
            horizon: 10,
            ..SwitchConfig::default()
        });
        let s = AtocSettings {
            thought: 4,
            chunk_len: 4,
            group_every: 3,
            threshold: 0.0,
            ..AtocSettings::default()
        };
        let dims = AtocDims::of(&env.info(), s.thought);
        let net = AtocNet::new(dims, 1, &comix::model::default_device());
        let mut acting = AtocActing::new(&env, &s, 1, 2, &net);
        loop {
            let r = acting.step(&net, ActionSelection::EpsilonGreedy(1.0));
            if let Some(ep) = r.episodes.into_iter().next() {
                let (_, c) = r
                    .chunks
                    .into_iter()
                    .next()
                    .expect("the episode's last chunk");
                return (c, ep.labelled, dims);
            }
        }
    }

    #[test]
    fn a_grouped_chunk_survives_the_wire_with_its_labels_and_bad_groups_are_refused() {
        let (c, labelled, dims) = grouped();
        assert!(!labelled.is_empty() && (0..=c.len).any(|t| !c.groups(t).is_empty()));
        let m = grouped_to_wire(&c, &labelled, dims.n_actions, origin(), 4);
        let frame = proto::encode(&m).unwrap();
        let back: GroupedChunk = proto::decode(&frame).expect("a valid frame");
        assert_eq!((back.actor, back.seq, back.env_slot), (3, 4, 1));
        let (again, labels) = grouped_from_wire(&back, dims).expect("fits the run");
        assert_eq!((again, labels), (c.clone(), labelled.clone()));
        let other = AtocDims { thought: 8, ..dims };
        assert!(
            grouped_from_wire(&back, other)
                .unwrap_err()
                .contains("thought")
        );
        // Groups that name an initiator with no sequence: the run's shapes, refused by name.
        let mut bad = back.clone();
        let n = dims.n_agents;
        bad.order[..n].fill(0);
        bad.order[0] = 1;
        bad.ranks[..n * n].fill(0);
        assert!(
            grouped_from_wire(&bad, dims)
                .unwrap_err()
                .contains("state 0")
        );
        // A label outside [0, 1] or lengths that disagree are refused at decoding.
        let mut off = m.clone();
        off.labels[0] = 1.5;
        assert!(proto::decode::<GroupedChunk>(&proto::encode(&off).unwrap()).is_err());
        let mut cut = m;
        cut.label_thoughts.pop();
        assert!(proto::decode::<GroupedChunk>(&proto::encode(&cut).unwrap()).is_err());
    }
}
