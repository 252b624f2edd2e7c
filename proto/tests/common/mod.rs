//! Sample messages shared by the test binaries.

// Each test binary uses its own subset of the samples.
#![allow(dead_code)]

use std::fmt::Debug;

use proto::{
    Control, EpisodeStats, Intent, Message, Status, TransitionChunk, Weights, decode, encode,
};

/// Deterministic finite floats in roughly [-2, 2].
pub fn floats(n: usize, seed: u32) -> Vec<f32> {
    (0..n)
        .map(|i| {
            let x = (i as u32)
                .wrapping_mul(2_654_435_761)
                .wrapping_add(seed.wrapping_mul(97));
            (x % 4001) as f32 / 1000.0 - 2.0
        })
        .collect()
}

pub fn intent(n_envs: u16, msg_dim: u16) -> Intent {
    let e = usize::from(n_envs);
    Intent {
        actor: 3,
        agent: 1,
        epoch: 0xdead_beef,
        step: 123_456,
        policy_version: 42,
        n_envs,
        msg_dim,
        present: (0..e).map(|i| i % 3 != 1).collect(),
        rows: floats(e * usize::from(msg_dim), 1),
        greedy_actions: (0..e).map(|i| (i * 7 % 32) as u8).collect(),
    }
}

pub fn intents() -> Vec<Intent> {
    vec![intent(3, 4), intent(1, 1), intent(16, 9)]
}

/// A chunk of `t` steps for `n` agents, obs_dim 5, 6 actions, hidden_len 8.
pub fn chunk(t: u16, n: u16) -> TransitionChunk {
    let (t_, n_) = (usize::from(t), usize::from(n));
    let (obs_dim, n_actions, hidden_len) = (5u16, 6u16, 8u32);
    TransitionChunk {
        actor: 2,
        epoch: 77,
        seq: 9,
        policy_version: 41,
        env_slot: 5,
        episode: 1234,
        t0: 40,
        n_agents: n,
        obs_dim,
        n_actions,
        len: t,
        hidden_len,
        msg_dim: 3,
        obs: floats((t_ + 1) * n_ * usize::from(obs_dim), 2),
        actions: (0..t_ * n_)
            .map(|i| (i % usize::from(n_actions)) as u8)
            .collect(),
        rewards: floats(t_ * n_, 3),
        alive: (0..(t_ + 1) * n_).map(|i| u8::from(i % 5 != 4)).collect(),
        messages: floats(t_ * n_ * 3, 5),
        listen: (0..t_ * n_ * n_).map(|i| u8::from(i % 2 == 0)).collect(),
        heard: (0..t_ * n_ * n_).map(|i| u8::from(i % 7 != 0)).collect(),
        terminated: (0..t_).map(|i| u8::from(i + 1 == t_)).collect(),
        truncated: vec![0; t_],
        hidden: floats(n_ * hidden_len as usize, 4),
    }
}

pub fn chunks() -> Vec<TransitionChunk> {
    vec![chunk(4, 3), chunk(1, 1), chunk(20, 5)]
}

pub fn weights() -> Vec<Weights> {
    let record: Vec<u8> = (0..4096u32).map(|i| (i * 31 % 251) as u8).collect();
    vec![
        Weights::new(7, 1000, 50_000, record),
        Weights::new(0, 0, 0, Vec::new()),
    ]
}

pub fn episodes() -> Vec<EpisodeStats> {
    vec![
        EpisodeStats {
            actor: 1,
            epoch: 5,
            policy_version: 40,
            env_slot: 2,
            episode: 17,
            length: 200,
            team_return: -3.5,
            agent_returns: vec![-1.0, -1.5, -1.0],
            success: Some(false),
            captures: Some(2),
            listened_pairs: 600,
            alive_pairs: 1200,
            intents_late: 3,
            intents_missing: 1,
        },
        EpisodeStats {
            actor: 0,
            epoch: 0,
            policy_version: 0,
            env_slot: 0,
            episode: 0,
            length: 1,
            team_return: 0.0,
            agent_returns: vec![0.0],
            success: None,
            captures: None,
            listened_pairs: 0,
            alive_pairs: 0,
            intents_late: 0,
            intents_missing: 0,
        },
    ]
}

pub fn statuses() -> Vec<Status> {
    vec![
        Status {
            updates: 1500,
            env_steps: 2_000_000,
            weights_version: 150,
            actors: 4,
            lag_min: 0,
            lag_mean: 1.25,
            lag_max: 3,
            env_steps_per_s: 12_345.5,
            updates_per_s: 8.5,
            last_return: Some(17.25),
            chunks_dropped: 12,
            decode_errors: 1,
            waiting_for_data: false,
        },
        Status {
            updates: 0,
            env_steps: 0,
            weights_version: 0,
            actors: 0,
            lag_min: 0,
            lag_mean: 0.0,
            lag_max: 0,
            env_steps_per_s: 0.0,
            updates_per_s: 0.0,
            last_return: None,
            chunks_dropped: 0,
            decode_errors: 0,
            waiting_for_data: true,
        },
    ]
}

pub fn controls() -> Vec<Control> {
    vec![
        Control::Stop {
            learner: 0x000f_ffff_ffff_ffff,
            reason: "max_env_steps reached".to_owned(),
        },
        Control::Stop {
            learner: 0,
            reason: String::new(),
        },
        Control::Pause { learner: 1 },
        Control::Resume { learner: 1 << 40 },
    ]
}

/// `encode` then `decode` gives the message back.
pub fn assert_round_trips<M: Message + PartialEq + Debug>(m: &M) {
    let frame = encode(m).unwrap_or_else(|e| panic!("encode {}: {e}", M::NAME));
    let back: M = decode(&frame).unwrap_or_else(|e| panic!("decode {}: {e:?}", M::NAME));
    assert_eq!(&back, m);
}

/// A valid header for `M`, to put bytes behind.
pub fn header<M: Message>() -> Vec<u8> {
    let mut h = proto::MAGIC.to_vec();
    h.extend_from_slice(&proto::PROTOCOL_VERSION.to_le_bytes());
    h.push(M::KIND);
    h
}
