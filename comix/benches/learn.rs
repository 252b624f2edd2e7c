//! Acting and learning cost: `cargo bench -p comix --bench learn`.
//!
//! * `act/switch_e8`: one batched acting step (`self_step` + `coordinate`, Gumbel noise) of
//!   E = 8 Switch envs (n = 4, d = 5, h = hc = 128). Target ≤ ~100 µs.
//! * `act/pp4_e8`: the same for Predator-Prey-4 sizes (d = 149, h = hc = 256, LayerNorm).
//! * `update/switch_32x2`: one `Learner::update`, B = 32 chunks × C = 2 (Switch). Target ≤ ~40 ms.
//! * `update/pp4_16x10`: B = 16 × C = 10 with Predator-Prey-4 sizes.
//!
//! Batches are acted by the initial policy on random observations (every agent alive), so the
//! Coordinator's masks and the messages are realistic; the same batch is reused every update.

use std::hint::black_box;

use comix::config::{AgentConfig, Config};
use comix::env::EnvInfo;
use comix::learn::{Batch, Learner};
use comix::model::{Policy, RecurrentState};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

struct Preset {
    name: &'static str,
    info: EnvInfo,
    agent: AgentConfig,
}

fn switch() -> Preset {
    Preset {
        name: "switch",
        info: EnvInfo {
            n_agents: 4,
            n_actions: 5,
            obs_dim: 5,
            state_dim: 20,
            episode_limit: 250,
        },
        agent: AgentConfig {
            hidden: 128,
            coord_hidden: 128,
            mixer_hidden: 16,
            ..AgentConfig::default()
        },
    }
}

fn pp4() -> Preset {
    Preset {
        name: "pp4",
        info: EnvInfo {
            n_agents: 4,
            n_actions: 5,
            obs_dim: 149,
            state_dim: 4 * 149,
            episode_limit: 500,
        },
        agent: AgentConfig {
            hidden: 256,
            coord_hidden: 256,
            mixer_hidden: 16,
            layer_norm: true,
            ..AgentConfig::default()
        },
    }
}

fn gumbel(rng: &mut Xoshiro256PlusPlus, len: usize) -> Vec<f32> {
    (0..len)
        .map(|_| {
            let u: f32 = rng.random_range(f32::EPSILON..1.0);
            -(-u.ln()).ln()
        })
        .collect()
}

fn present(rows: usize, n: usize) -> Vec<bool> {
    (0..rows * n * n).map(|k| (k / n) % n != k % n).collect()
}

/// `b` chunks of `c` steps acted by `policy` on random observations.
fn acted_batch(policy: &Policy, info: &EnvInfo, b: usize, c: usize) -> Batch {
    let (n, d) = (info.n_agents, info.obs_dim);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
    let mut state = RecurrentState::zeros(b, n, policy.hidden_len());
    let mut obs_steps = Vec::new();
    let (mut actions, mut messages, mut listen) = (Vec::new(), Vec::new(), Vec::new());
    let hidden_start = state.as_slice().to_vec();
    for t in 0..=c {
        let obs: Vec<f32> = (0..b * n * d).map(|_| rng.random_range(0.0..1.0)).collect();
        obs_steps.push(obs.clone());
        if t == c {
            break;
        }
        let own = policy.self_step(&obs, &mut state);
        let noise = gumbel(&mut rng, b * n * n * 2);
        let acted = policy.coordinate(
            &own,
            own.messages(),
            &present(b, n),
            &mut state,
            Some(&noise),
        );
        actions.push(acted.greedy().to_vec());
        messages.push(own.messages().to_vec());
        listen.push(acted.listen().to_vec());
    }
    let p = policy.msg_dim();
    let mut batch = Batch {
        b,
        c,
        obs: Vec::new(),
        actions: Vec::new(),
        rewards: (0..b * c * n).map(|_| rng.random_range(0.0..1.0)).collect(),
        alive: vec![1.0; b * (c + 1) * n],
        terminated: vec![0.0; b * c],
        truncated: vec![0.0; b * c],
        valid: vec![1.0; b * c],
        messages: Vec::new(),
        listen: Vec::new(),
        // Every intent arrived (the local trainer's case).
        heard: (0..b * c * n * n)
            .map(|k| f32::from(u8::from((k / n) % n != k % n)))
            .collect(),
        hidden0: hidden_start,
    };
    // Acting is [t][row, …]; the batch is [row][t, …].
    for row in 0..b {
        for obs in &obs_steps {
            batch
                .obs
                .extend_from_slice(&obs[row * n * d..(row + 1) * n * d]);
        }
        for t in 0..c {
            batch
                .actions
                .extend(actions[t][row * n..(row + 1) * n].iter().map(|&a| a as i64));
            batch
                .messages
                .extend_from_slice(&messages[t][row * n * p..(row + 1) * n * p]);
            batch.listen.extend(
                listen[t][row * n * n..(row + 1) * n * n]
                    .iter()
                    .map(|&l| f32::from(u8::from(l))),
            );
        }
    }
    batch
}

fn bench_act(c: &mut Criterion, preset: &Preset, rows: usize) {
    let (n, d) = (preset.info.n_agents, preset.info.obs_dim);
    let policy = Policy::new(&preset.agent, &preset.info, 1);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
    let obs: Vec<f32> = (0..rows * n * d)
        .map(|_| rng.random_range(0.0..1.0))
        .collect();
    let noise = gumbel(&mut rng, rows * n * n * 2);
    let present = present(rows, n);
    let mut state = RecurrentState::zeros(rows, n, policy.hidden_len());
    let mut group = c.benchmark_group("act");
    group.throughput(Throughput::Elements(rows as u64));
    group.bench_function(format!("{}_e{rows}", preset.name), |b| {
        b.iter(|| {
            let own = policy.self_step(black_box(&obs), &mut state);
            let acted = policy.coordinate(&own, own.messages(), &present, &mut state, Some(&noise));
            black_box(acted.q()[0])
        })
    });
    group.finish();
}

fn bench_update(c: &mut Criterion, preset: &Preset, b: usize, steps: usize) {
    let mut cfg = Config {
        agent: preset.agent.clone(),
        ..Config::default()
    };
    cfg.train.replay.batch_size = b;
    cfg.train.replay.chunk_len = steps;
    let policy = Policy::new(&cfg.agent, &preset.info, cfg.seed);
    let batch = acted_batch(&policy, &preset.info, b, steps);
    let mut learner = Learner::new(&cfg, &preset.info);
    learner.update(&batch).expect("warm-up update");
    let mut group = c.benchmark_group("update");
    group.sample_size(10);
    group.bench_function(format!("{}_{b}x{steps}", preset.name), |bch| {
        bch.iter(|| black_box(learner.update(&batch).expect("update").td_loss))
    });
    group.finish();
}

fn acting(c: &mut Criterion) {
    bench_act(c, &switch(), 8);
    bench_act(c, &pp4(), 8);
}

fn learning(c: &mut Criterion) {
    bench_update(c, &switch(), 32, 2);
    bench_update(c, &pp4(), 16, 10);
}

criterion_group!(benches, acting, learning);
criterion_main!(benches);
