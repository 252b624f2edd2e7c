//! Environment step throughput (one core): `cargo bench -p comix --bench env_step`.
//!
//! Targets: Switch ≥ 5 000 000 env steps/s, Predator-Prey-16 ≥ 300 000 env steps/s. Actions come
//! from a pre-generated random table; an env whose episode ends is reset inside the timed loop,
//! so reset cost is included at its natural rate.

use std::hint::black_box;

use comix::env::{
    AnyEnv, EnvConfig, MultiAgentEnv, N_ACTIONS, PredatorPreyConfig, SwitchConfig, VecEnv, make_env,
};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// Rows of joint actions cycled through by a benchmark.
const TABLE_STEPS: usize = 4096;

fn action_table(n_agents: usize) -> Vec<usize> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(0xBE_7C11);
    (0..TABLE_STEPS * n_agents)
        .map(|_| rng.random_range(0..N_ACTIONS))
        .collect()
}

fn bench_single(c: &mut Criterion, name: &str, cfg: &EnvConfig) {
    let mut env: AnyEnv = make_env(cfg, 1);
    let n = env.info().n_agents;
    let table = action_table(n);
    let mut k = 0;
    let mut group = c.benchmark_group("env_step");
    group.throughput(Throughput::Elements(1));
    group.bench_function(name, |b| {
        b.iter(|| {
            let out = env.step(&table[k * n..(k + 1) * n]);
            let over = out.episode_over();
            black_box(out.rewards);
            k = (k + 1) % TABLE_STEPS;
            if over {
                env.reset(None);
            }
            black_box(env.obs());
        })
    });
    group.finish();
}

fn bench_vec(c: &mut Criterion, name: &str, cfg: &EnvConfig, n_envs: usize) {
    let mut v = VecEnv::new(cfg, n_envs, 1);
    let n = v.info().n_agents;
    let table = action_table(n * n_envs);
    let stride = n * n_envs;
    let mut k = 0;
    let mut group = c.benchmark_group("vec_env_step");
    group.throughput(Throughput::Elements(n_envs as u64));
    group.bench_function(name, |b| {
        b.iter(|| {
            v.step(&table[k * stride..(k + 1) * stride]);
            k = (k + 1) % TABLE_STEPS;
            black_box(v.obs());
        })
    });
    group.finish();
}

fn env_step(c: &mut Criterion) {
    let switch = EnvConfig::Switch(SwitchConfig::default());
    let pp4 = EnvConfig::PredatorPrey(PredatorPreyConfig::thesis(4));
    let pp16 = EnvConfig::PredatorPrey(PredatorPreyConfig::thesis(16));
    bench_single(c, "switch", &switch);
    bench_single(c, "predator_prey_4", &pp4);
    bench_single(c, "predator_prey_16", &pp16);
    bench_vec(c, "switch_e64", &switch, 64);
    bench_vec(c, "predator_prey_4_e64", &pp4, 64);
}

criterion_group!(benches, env_step);
criterion_main!(benches);
