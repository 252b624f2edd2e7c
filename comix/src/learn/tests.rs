//! Learner tests on tiny networks: TD targets on hand-made batches, the Coordinator loss on a
//! planted situation, byte round trips, and a learning sanity check.

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::batch::{Inputs, greedy_steps, n_step_targets};
use super::learner::decision_factor;
use super::*;
use crate::Error;
use crate::config::{
    AgentConfig, Combine, Config, CoordLoss, CoordObjective, Share, TargetMasks, TargetUpdate,
    TdLoss,
};
use crate::env::EnvInfo;
use crate::model::{Mixer, Policy, RecurrentState, default_device, mean_intent};

fn info(n: usize) -> EnvInfo {
    EnvInfo {
        n_agents: n,
        n_actions: 5,
        obs_dim: 4,
        state_dim: 4 * n,
        episode_limit: 50,
    }
}

fn config(comm: bool, combine: Combine) -> Config {
    Config {
        seed: 17,
        agent: AgentConfig {
            hidden: 16,
            coord_hidden: 8,
            mixer_hidden: 4,
            comm,
            combine,
            ..AgentConfig::default()
        },
        ..Config::default()
    }
}

/// `b` chunks of `c` steps acted by the initial policy on random observations (Gumbel noise
/// on, every agent alive, no episode end), as the runner would store them.
fn acted_batch(cfg: &Config, info: &EnvInfo, b: usize, c: usize, seed: u64) -> Batch {
    acted_batch_with(cfg, info, (b, c), seed, true)
}

/// [`acted_batch`], its listening decisions sampled with Gumbel noise or the argmax ones.
fn acted_batch_with(
    cfg: &Config,
    info: &EnvInfo,
    (b, c): (usize, usize),
    seed: u64,
    sampled: bool,
) -> Batch {
    let policy = Policy::new(&cfg.agent, info, cfg.seed);
    let (n, d, p, len) = (
        info.n_agents,
        info.obs_dim,
        policy.msg_dim(),
        policy.hidden_len(),
    );
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut batch = Batch {
        b,
        c,
        obs: Vec::new(),
        actions: Vec::new(),
        rewards: Vec::new(),
        alive: vec![1.0; b * (c + 1) * n],
        terminated: vec![0.0; b * c],
        truncated: vec![0.0; b * c],
        valid: vec![1.0; b * c],
        messages: Vec::new(),
        listen: Vec::new(),
        heard: Vec::new(),
        hidden0: Vec::new(),
    };
    let present: Vec<bool> = (0..n * n).map(|k| k / n != k % n).collect();
    for _ in 0..b {
        let mut state = RecurrentState::zeros(1, n, len);
        // Warm the state a little so hidden0 is not all zeros.
        for t in 0..=c + 2 {
            let obs: Vec<f32> = (0..n * d).map(|_| rng.random_range(-1.0..1.0)).collect();
            if t >= 2 {
                batch.obs.extend_from_slice(&obs);
            }
            if t == 2 {
                batch.hidden0.extend_from_slice(state.row(0));
            }
            let own = policy.self_step(&obs, &mut state);
            let gumbel: Vec<f32> = (0..n * n * 2)
                .map(|_| {
                    let u: f32 = rng.random_range(f32::EPSILON..1.0);
                    -(-u.ln()).ln()
                })
                .collect();
            let gumbel = sampled.then_some(gumbel.as_slice());
            let acted = policy.coordinate(&own, own.messages(), &present, &mut state, gumbel);
            if (2..c + 2).contains(&t) {
                batch
                    .actions
                    .extend(acted.greedy().iter().map(|&a| a as i64));
                batch
                    .rewards
                    .extend((0..n).map(|_| rng.random_range(0.0..1.0f32)));
                batch.messages.extend_from_slice(own.messages());
                batch
                    .listen
                    .extend(acted.listen().iter().map(|&l| f32::from(u8::from(l))));
                batch
                    .heard
                    .extend(present.iter().map(|&h| f32::from(u8::from(h))));
            }
        }
    }
    assert_eq!(batch.messages.len(), b * c * n * p);
    batch
}

/// A mixer whose output is the constant `k` (all weights zero, V's output bias k).
fn constant_mixer(m: &Mixer, k: f32) -> Mixer {
    struct Zero;
    impl ModuleMapper for Zero {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            p.map(|t| t.zeros_like())
        }
    }
    let mut z = m.clone().map(&mut Zero);
    let dev = z.v_out.bias.val().device();
    z.v_out.bias = Param::from_data(TensorData::new(vec![k], [1, 1]), &dev);
    z
}

/// Three chunks of two steps with hand-set flags (n = 3): terminal, truncation + padding,
/// and plain bootstrapping.
fn flagged_batch(cfg: &Config) -> Batch {
    let mut b = acted_batch(cfg, &info(3), 3, 2, 5);
    let n = 3;
    b.rewards = vec![
        1.0, 0.0, 0.0, /* c0 t1 */ 0.0, 2.0, 0.0, // chunk 0: step 1 terminal
        0.0, 0.0, 3.0, /* c1 t1 */ 100.0, 100.0,
        100.0, // chunk 1: truncation, then padding
        0.5, 0.0, 0.0, /* c2 t1 */ 0.0, 0.0, 0.0, // chunk 2: both steps bootstrap
    ];
    b.terminated = vec![0.0, 1.0, 0.0, 0.0, 0.0, 0.0];
    b.truncated = vec![0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
    b.valid = vec![1.0, 1.0, 1.0, 0.0, 1.0, 1.0];
    // alive [B, C+1, n]: chunk 0 dead after its terminal; chunk 1 everyone "done" at the horizon.
    b.alive = vec![1.0; 3 * 3 * n];
    for i in 0..n {
        b.alive[2 * n + i] = 0.0; // chunk 0, index 2
        b.alive[(3 + 1) * n + i] = 0.0; // chunk 1, index 1
        b.alive[(3 + 2) * n + i] = 0.0; // chunk 1, index 2 (padding)
    }
    b
}

/// `td.optimistic_weight`: steps whose Q_tot exceeds y weigh w, the others 1 (docs/design.md
/// "Optimistic weighting"); the targets are those of the test below.
#[test]
fn the_optimistic_weight_scales_only_the_overestimated_steps() {
    // Q_tot ≡ 3 against y = 3, 2, 5, 2.5, 2: Q_tot − y = 0, 1, −2, 0.5, 1.
    for (w, want_td) in [(1.0, 4.5 / 5.0), (0.5, 3.25 / 5.0), (0.1, 2.25 / 5.0)] {
        let mut cfg = config(true, Combine::Additive);
        cfg.train.td.gamma = 0.5;
        cfg.train.td.optimistic_weight = w;
        let batch = flagged_batch(&cfg);
        let mut learner = Learner::new(&cfg, &info(3));
        let (online, target) = learner.mixers_mut();
        *target = constant_mixer(target, 4.0);
        *online = constant_mixer(online, 3.0);
        let stats = learner.update(&batch).unwrap();
        assert!((stats.target_mean - 14.5 / 5.0).abs() < 1e-5);
        assert!(
            (stats.td_loss - want_td).abs() < 1e-5,
            "w = {w}: td loss {} vs {want_td}",
            stats.td_loss
        );
    }
}

#[test]
fn td_targets_terminal_truncation_padding_and_burn_in() {
    for (loss, want_td) in [(TdLoss::L1, 1.9), (TdLoss::Mse, 4.85), (TdLoss::Huber, 1.4)] {
        let mut cfg = config(true, Combine::Additive);
        cfg.train.td.gamma = 0.5;
        cfg.train.td.loss = loss;
        cfg.train.td.huber_delta = 1.0;
        cfg.train.td.lambda_q = 1.0;
        let batch = flagged_batch(&cfg);
        let mut learner = Learner::new(&cfg, &info(3));
        // Q'_tot ≡ 4 (bootstrap γ·4 = 2), Q_tot ≡ 1.
        let (online, target) = learner.mixers_mut();
        *target = constant_mixer(target, 4.0);
        *online = constant_mixer(online, 1.0);
        let stats = learner.update(&batch).unwrap();
        // y: c0t0 = 1 + 2, c0t1 = 2 (terminal), c1t0 = 3 + 2 (truncation bootstraps),
        // c1t1 padding (ignored), c2t0 = 0.5 + 2, c2t1 = 0 + 2.
        assert!(
            (stats.target_mean - 14.5 / 5.0).abs() < 1e-5,
            "{loss:?}: target mean {}",
            stats.target_mean
        );
        assert!((stats.q_tot_mean - 1.0).abs() < 1e-6);
        // |Q_tot − y| = 2, 1, 4, 1.5, 1.
        assert!(
            (stats.td_loss - want_td).abs() < 1e-5,
            "{loss:?}: td loss {} vs {want_td}",
            stats.td_loss
        );
    }
    // Without truncation bootstrapping (release; t/T observed) c1t0 is y = 3: mean 12.5 / 5.
    let mut cfg = config(true, Combine::Additive);
    cfg.train.td.gamma = 0.5;
    cfg.train.td.bootstrap_truncation = false;
    let batch = flagged_batch(&cfg);
    let mut learner = Learner::new(&cfg, &info(3));
    let (online, target) = learner.mixers_mut();
    *target = constant_mixer(target, 4.0);
    *online = constant_mixer(online, 1.0);
    let stats = learner.update(&batch).unwrap();
    assert!(
        (stats.target_mean - 12.5 / 5.0).abs() < 1e-5,
        "no truncation bootstrap: target mean {}",
        stats.target_mean
    );
    // Burn-in 1: only the second steps carry loss (c0t1 = 2, c2t1 = 2; c1t1 is padding).
    let mut cfg = config(false, Combine::Additive);
    cfg.train.td.gamma = 0.5;
    cfg.train.replay.burn_in = 1;
    let batch = flagged_batch(&config(false, Combine::Additive));
    let mut learner = Learner::new(&cfg, &info(3));
    let (_, target) = learner.mixers_mut();
    *target = constant_mixer(target, 4.0);
    let stats = learner.update(&batch).unwrap();
    assert!(
        (stats.target_mean - 2.0).abs() < 1e-5,
        "{}",
        stats.target_mean
    );
}

#[test]
fn truncation_keeps_the_agents_alive_for_the_bootstrap() {
    let cfg = config(true, Combine::Additive);
    let learner = Learner::new(&cfg, &info(3));
    let batch = flagged_batch(&cfg);
    let inp = Inputs::new(&batch, &learner.dims(), 0, true, &default_device()).unwrap();
    // alive [n, (C+1)·B, 1], row t·B + b with B = 3.
    let alive: Vec<f32> = inp.alive.into_data().try_into_vec().unwrap();
    let at = |i: usize, t: usize, b: usize| alive[i * 9 + t * 3 + b];
    for i in 0..3 {
        assert_eq!(
            at(i, 1, 1),
            1.0,
            "truncated chunk: alive before the step carries over"
        );
        assert_eq!(at(i, 2, 0), 0.0, "terminal chunk: dead stays dead");
        assert_eq!(at(i, 2, 1), 0.0, "padding untouched");
    }
    // Wrong shapes are an error, not a panic.
    let mut bad = batch.clone();
    bad.obs.pop();
    assert!(Inputs::new(&bad, &learner.dims(), 0, true, &default_device()).is_err());
    let mut bad = batch;
    bad.actions[0] = 7;
    assert!(matches!(
        Inputs::new(&bad, &learner.dims(), 0, true, &default_device()),
        Err(Error::Shape { .. })
    ));
}

/// p(listen) of every (receiver, sender) pair at the batch's first step, per row.
fn listen_probability(learner: &Learner, batch: &Batch) -> Vec<f32> {
    let inp = Inputs::new(batch, &learner.dims(), 0, true, &default_device()).unwrap();
    let b = batch.b;
    let coord = learner.online().coord.as_ref().unwrap().valid();
    let (logits, _) = coord.forward(
        inp.own.narrow(1, 0, b),
        inp.table.narrow(0, 0, b),
        inp.present.narrow(1, 0, b),
        inp.hc0.unwrap(),
    );
    let p = sigmoid(logits.clone().narrow(3, 1, 1) - logits.narrow(3, 0, 1));
    p.into_data().try_into_vec().unwrap() // [n, B, n, 1]
}

#[test]
fn coordinator_loss_moves_a_planted_better_choice_up() {
    for objective in [CoordObjective::Expected, CoordObjective::CrossEntropy] {
        planted_better_choice_moves_up(objective);
    }
}

fn planted_better_choice_moves_up(objective: CoordObjective) {
    let mut cfg = config(true, Combine::Additive);
    cfg.train.coord.lr = 1e-2;
    cfg.train.coord.objective = objective;
    let n = 2;
    let mut batch = acted_batch(&cfg, &info(n), 4, 2, 9);
    // Nobody listened when acting.
    batch.listen.iter_mut().for_each(|l| *l = 0.0);
    let mut learner = Learner::new(&cfg, &info(n));
    // Plant: listening adds +20 to every action of receiver 0 and −20 for receiver 1, so
    // flipping (0, 1) to "listen" clearly raises agent 0's value and (1, 0) would not.
    {
        let dev = learner.device();
        let head = &mut learner.online_mut().q.additive.as_mut().unwrap().head;
        let [_, h, a] = head.weight.val().dims();
        head.weight = Param::from_data(TensorData::new(vec![0.0f32; n * h * a], [n, h, a]), &dev);
        let bias: Vec<f32> = (0..n * a)
            .map(|k| if k < a { 20.0 } else { -20.0 })
            .collect();
        head.bias = Param::from_data(TensorData::new(bias, [n, 1, a]), &dev);
    }
    let before = listen_probability(&learner, &batch);
    let coord_before = learner
        .online()
        .coord
        .as_ref()
        .unwrap()
        .valid()
        .into_record()
        .into_bytes()
        .unwrap()
        .to_vec();
    let stats = learner.update(&batch).unwrap();
    let after = listen_probability(&learner, &batch);
    let coord_after = learner
        .online()
        .coord
        .as_ref()
        .unwrap()
        .valid()
        .into_record()
        .into_bytes()
        .unwrap()
        .to_vec();
    assert!(
        stats.coord_loss > 0.0,
        "planted gain gives a positive loss: {stats:?}"
    );
    assert!(
        (stats.good_ratio - 0.5).abs() < 1e-6,
        "(0,1) bad, (1,0) good: {}",
        stats.good_ratio
    );
    assert_eq!(stats.coord_rate, 0.0);
    assert_ne!(
        coord_before, coord_after,
        "the Coordinator's gradient is not zero"
    );
    // [n, B, n]: pair (0, 1) at index (0·B + r)·n + 1, pair (1, 0) at (1·B + r)·n.
    for r in 0..batch.b {
        let (b01, a01) = (before[r * n + 1], after[r * n + 1]);
        assert!(
            a01 > b01,
            "{objective:?}, row {r}: p(0 listens to 1) {b01} → {a01} must rise"
        );
        let (b10, a10) = (before[(batch.b + r) * n], after[(batch.b + r) * n]);
        assert_eq!(
            a10, b10,
            "row {r}: receiver 1 had nothing to gain, its Coordinator is untouched"
        );
    }
}

#[test]
fn the_cross_entropy_objective_keeps_its_gradient_on_a_confident_wrong_decision() {
    // z = ℓ_1 − ℓ_0 of four decisions, all "listen" chosen; the last two saturated.
    let dev = default_device().autodiff();
    let zs = [0.0f32, 2.0, 8.0, 20.0];
    let sig = |z: f32| 1.0 / (1.0 + (-f64::from(z)).exp());
    for objective in [CoordObjective::Expected, CoordObjective::CrossEntropy] {
        let z =
            Tensor::<3>::from_data(TensorData::new(zs.to_vec(), [1, 1, 4]), &dev).require_grad();
        let chosen = Tensor::<3>::ones([1, 1, 4], &dev);
        let f = decision_factor(z.clone(), chosen.clone(), objective);
        let g: Vec<f32> = z
            .grad(&f.clone().sum().backward())
            .unwrap()
            .into_data()
            .try_into_vec()
            .unwrap();
        let f: Vec<f32> = f.into_data().try_into_vec().unwrap();
        for (k, &zk) in zs.iter().enumerate() {
            let p = sig(zk);
            let (want, dwant) = match objective {
                CoordObjective::Expected => (p, p * (1.0 - p)),
                // −ln(1 − p) = softplus(z); its slope is p.
                CoordObjective::CrossEntropy => ((1.0 + f64::from(zk).exp()).ln(), p),
            };
            assert!(
                (f64::from(f[k]) - want).abs() < 1e-4 * want.max(1.0),
                "{objective:?} factor at z = {zk}: {}",
                f[k]
            );
            assert!(
                (f64::from(g[k]) - dwant).abs() < 1e-5,
                "{objective:?} slope at z = {zk}: {}",
                g[k]
            );
        }
        // The chosen "not listen" mirrors it: z → −z.
        let ignore = decision_factor(z.clone().neg(), chosen.zeros_like(), objective);
        let same: Vec<f32> = ignore.into_data().try_into_vec().unwrap();
        assert!(
            same.iter()
                .zip(&f)
                .all(|(a, b)| (a - b).abs() < 1e-5 * b.max(1.0)),
            "{objective:?}: {same:?} vs {f:?}"
        );
        if objective == CoordObjective::CrossEntropy {
            assert!(
                g[3] > 0.99,
                "a confident wrong decision keeps a slope of ≈ 1: {}",
                g[3]
            );
        } else {
            assert!(g[3] < 1e-8, "π(1 − π) vanishes: {}", g[3]);
        }
    }
}

#[test]
fn coord_loss_variants_and_no_comm_run() {
    for (coord_loss, combine, weights) in [
        (CoordLoss::Inverse, Combine::Gated, true),
        (CoordLoss::True, Combine::Additive, false),
        (CoordLoss::Optout, Combine::Gated, true),
    ] {
        let mut cfg = config(true, combine);
        cfg.train.coord.loss = coord_loss;
        cfg.train.coord.weights = weights;
        let batch = acted_batch(&cfg, &info(3), 3, 2, 1);
        let mut learner = Learner::new(&cfg, &info(3));
        let s = learner.update(&batch).unwrap();
        assert!(
            s.coord_loss.is_finite() && s.coord_loss >= 0.0,
            "{coord_loss:?}: {s:?}"
        );
        assert!((0.0..=1.0).contains(&s.good_ratio) && (0.0..=1.0).contains(&s.coord_rate));
        assert!(s.td_loss.is_finite() && s.grad_norm > 0.0);
    }
    let cfg = config(false, Combine::Additive);
    let batch = acted_batch(&cfg, &info(3), 3, 2, 2);
    let mut learner = Learner::new(&cfg, &info(3));
    let s = learner.update(&batch).unwrap();
    assert_eq!(
        (s.coord_loss, s.q_coord_norm, s.coord_rate),
        (0.0, 0.0, 0.0)
    );
    assert!(s.q_self_norm > 0.0);
}

/// A mixer whose hidden units are all dead (b1 far below every qᵀW1) passes no TD gradient to
/// the agent network: the update reports a gain of 0 and a Q-side gradient of 0 while the mixer
/// still learns; with ELU (`agent.mixer_act`) the same weights still pass some, and with the
/// skip term (`agent.mixer_skip` = κ) exactly κ.
#[test]
fn a_dead_mixer_reports_zero_gain_and_starves_the_agents_unless_elu_or_skip() {
    for (elu, skip) in [(false, 0.0), (true, 0.0), (false, 0.25)] {
        let mut cfg = config(false, Combine::Additive);
        if elu {
            cfg.agent.mixer_act = crate::config::MixerAct::Elu;
        }
        cfg.agent.mixer_skip = skip;
        let batch = acted_batch(&cfg, &info(3), 3, 2, 4);
        let fresh = Learner::new(&cfg, &info(3)).update(&batch).unwrap();
        let mut learner = Learner::new(&cfg, &info(3));
        assert!(fresh.mixer_gain > 0.0 && (0.0..=1.0).contains(&fresh.mixer_active));
        let both = (fresh.grad_norm_q.powi(2) + fresh.grad_norm_mixer.powi(2)).sqrt();
        assert!(
            (both - fresh.grad_norm).abs() <= 1e-5 * both.max(1.0),
            "{fresh:?}"
        );
        let dev = default_device().autodiff();
        let (online, _) = learner.mixers_mut();
        let [i, hm] = online.b1.weight.val().dims();
        online.b1.weight = Param::from_data(TensorData::new(vec![0.0f32; i * hm], [i, hm]), &dev);
        online.b1.bias = Param::from_data(TensorData::new(vec![-30.0f32; hm], [1, hm]), &dev);
        let s = learner.update(&batch).unwrap();
        assert_eq!(s.mixer_active, 0.0, "{s:?}");
        assert!(s.grad_norm_mixer > 0.0, "{s:?}");
        if skip > 0.0 {
            // Every unit dead: the skip term alone, κ on every agent.
            assert!(
                (s.mixer_gain - skip).abs() < 1e-6 && s.grad_norm_q > 0.0,
                "{s:?}"
            );
        } else if elu {
            assert!(s.mixer_gain > 0.0 && s.grad_norm_q > 0.0, "{s:?}");
        } else {
            assert_eq!((s.mixer_gain, s.grad_norm_q), (0.0, 0.0), "{s:?}");
        }
    }
}

/// The per-agent TD loss on hand-made numbers: y_i = r_i + γ (1 − terminal) boot_i, the
/// weighted mean of ℓ(Q_i − y_i) over the weighted (agent, row) cells.
#[test]
fn the_individual_loss_regresses_each_agent_on_its_own_reward() {
    let dev = default_device();
    let t2 = |v: [f32; 4]| Tensor::<2>::from_data(TensorData::new(v.to_vec(), [2, 2]), &dev);
    let (gamma, not_terminal) = (0.5, [1.0f32, 0.0]);
    // agent-major [n = 2, R = 2]
    let chosen = [1.0f32, 2.0, 0.0, 4.0];
    let boot = [2.0f32, 8.0, 6.0, 1.0];
    let reward = [0.0f32, 1.0, 5.0, 0.0];
    let weight = [1.0f32, 1.0, 0.0, 1.0]; // agent 1 dead at row 0
    // y = [0 + 0.5·2, 1 + 0 (terminal), (not counted), 0 + 0] → errors 0, 1, ·, 4
    let errors = [0.0f32, 1.0, 4.0];
    for (loss, want) in [
        (TdLoss::L1, errors.iter().sum::<f32>() / 3.0),
        (TdLoss::Mse, errors.iter().map(|e| e * e).sum::<f32>() / 3.0),
        // δ = 2: ½·0², ½·1², 2·(4 − 2) + ½·2²
        (TdLoss::Huber, (0.0 + 0.5 + 6.0) / 3.0),
    ] {
        let got = super::learner::individual_td(
            t2(chosen),
            t2(boot),
            t2(reward),
            Tensor::<1>::from_data(TensorData::new(not_terminal.to_vec(), [2]), &dev),
            t2(weight),
            gamma,
            (loss, 2.0),
        );
        let got = crate::model::to_vec(got)[0];
        assert!((got - want).abs() < 1e-6, "{loss:?}: {got} vs {want}");
    }
}

/// With `train.td.individual` the agents get a gradient of their own: a dead ReLU mixer,
/// which starves them of the team's (the test above), no longer does, and the update reports
/// the loss; at 0 the update is the thesis's, bit for bit.
#[test]
fn the_individual_loss_reaches_the_agents_through_a_dead_mixer_and_is_off_by_default() {
    let base = config(false, Combine::Additive);
    let batch = acted_batch(&base, &info(3), 3, 2, 4);
    let off = Learner::new(&base, &info(3)).update(&batch).unwrap();
    assert_eq!(off.individual_loss, 0.0);
    let mut cfg = base.clone();
    cfg.train.td.individual = 1.0;
    let mut learner = Learner::new(&cfg, &info(3));
    let on = Learner::new(&cfg, &info(3)).update(&batch).unwrap();
    assert!(on.individual_loss > 0.0, "{on:?}");
    assert_eq!(on.td_loss, off.td_loss, "the team's loss is the same");
    assert!(on.grad_norm_q != off.grad_norm_q, "{on:?} vs {off:?}");
    let dev = default_device().autodiff();
    let (online, _) = learner.mixers_mut();
    let [i, hm] = online.b1.weight.val().dims();
    online.b1.weight = Param::from_data(TensorData::new(vec![0.0f32; i * hm], [i, hm]), &dev);
    online.b1.bias = Param::from_data(TensorData::new(vec![-30.0f32; hm], [1, hm]), &dev);
    let s = learner.update(&batch).unwrap();
    assert_eq!((s.mixer_active, s.mixer_gain), (0.0, 0.0), "{s:?}");
    assert!(s.grad_norm_q > 0.0 && s.individual_loss > 0.0, "{s:?}");
}

#[test]
fn policy_bytes_round_trip_gives_identical_q() {
    let cfg = config(true, Combine::Additive);
    let inf = info(3);
    let mut learner = Learner::new(&cfg, &inf);
    let obs: Vec<f32> = (0..2 * 3 * 4).map(|k| (k as f32 * 0.37).sin()).collect();
    let present: Vec<bool> = (0..2 * 9).map(|k| (k / 3) % 3 != k % 3).collect();
    let q_of = |p: &Policy| {
        let mut st = RecurrentState::zeros(2, 3, p.hidden_len());
        let own = p.self_step(&obs, &mut st);
        p.coordinate(&own, own.messages(), &present, &mut st, None)
    };
    // Before training: the learner's net is Policy::new with the same seed.
    let p0 = Policy::from_bytes(&cfg.agent, &inf, &learner.policy_bytes().unwrap()).unwrap();
    assert_eq!(q_of(&p0), q_of(&Policy::new(&cfg.agent, &inf, cfg.seed)));
    // After an update: bytes → policy → bytes is exact, and the policy computes with the new weights.
    learner.update(&acted_batch(&cfg, &inf, 2, 2, 3)).unwrap();
    let bytes = learner.policy_bytes().unwrap();
    let p1 = Policy::from_bytes(&cfg.agent, &inf, &bytes).unwrap();
    assert_eq!(p1.to_bytes().unwrap(), bytes);
    assert_ne!(q_of(&p1).q(), q_of(&p0).q());
    let mut p2 = Policy::new(&cfg.agent, &inf, 1234);
    p2.load_bytes(&bytes).unwrap();
    assert_eq!(q_of(&p2), q_of(&p1));
}

#[test]
fn state_round_trip_gives_an_identical_next_update_and_corruption_is_an_error() {
    for (target_update, optimizer) in [
        (TargetUpdate::Soft, crate::config::Optimizer::Adam),
        (TargetUpdate::Hard, crate::config::Optimizer::RmsProp),
    ] {
        let mut cfg = config(true, Combine::Additive);
        cfg.train.target.update = target_update;
        cfg.train.target.hard_every = 2;
        cfg.train.optim.kind = optimizer;
        let inf = info(3);
        let batch = acted_batch(&cfg, &inf, 3, 2, 4);
        let mut a = Learner::new(&cfg, &inf);
        a.update(&batch).unwrap();
        a.update(&batch).unwrap();
        let bytes = a.state_bytes().unwrap();
        let mut other = cfg.clone();
        other.seed = 99;
        let mut b = Learner::new(&other, &inf);
        b.load_state(&bytes).unwrap();
        assert_eq!(b.updates(), 2);
        let (sa, sb) = (a.update(&batch).unwrap(), b.update(&batch).unwrap());
        assert_eq!(sa, sb, "{target_update:?}: the next update is identical");
        assert_eq!(a.policy_bytes().unwrap(), b.policy_bytes().unwrap());
        // (State bytes need not be byte-equal: the optimiser record's order follows a hash map.)
        let (sa, sb) = (a.update(&batch).unwrap(), b.update(&batch).unwrap());
        assert_eq!(sa, sb);

        // Corrupt, truncated, foreign: errors, and the learner keeps working.
        let mut bad = bytes.clone();
        let mid = bad.len() / 3;
        bad[mid] ^= 0x10;
        assert!(matches!(b.load_state(&bad), Err(Error::Checkpoint { .. })));
        assert!(b.load_state(&bytes[..bytes.len() / 2]).is_err());
        assert!(b.load_state(&[]).is_err());
        assert!(b.load_state(&a.policy_bytes().unwrap()).is_err());
        let bigger = Learner::new(
            &Config {
                agent: AgentConfig {
                    hidden: 20,
                    ..cfg.agent.clone()
                },
                ..cfg.clone()
            },
            &inf,
        );
        assert!(b.load_state(&bigger.state_bytes().unwrap()).is_err());
        assert_eq!(b.updates(), 4);
        b.update(&batch).unwrap();
    }
}

#[test]
fn loss_decreases_on_a_fixed_batch() {
    for (share, combine, own_heads) in [
        (Share::None, Combine::Additive, false),
        (Share::Coord, Combine::Additive, false),
        (Share::All, Combine::Additive, false),
        (Share::All, Combine::Additive, true),
        (Share::All, Combine::Gated, false),
    ] {
        let mut cfg = config(true, combine);
        cfg.agent.share = share;
        cfg.agent.own_heads = own_heads;
        cfg.train.td.loss = TdLoss::Mse;
        cfg.train.optim.lr = 1e-3;
        let inf = info(3);
        let batch = acted_batch(&cfg, &inf, 8, 2, 6);
        let mut learner = Learner::new(&cfg, &inf);
        let losses: Vec<f32> = (0..50)
            .map(|_| learner.update(&batch).unwrap().td_loss)
            .collect();
        let first = losses[..5].iter().sum::<f32>() / 5.0;
        let last = losses[45..].iter().sum::<f32>() / 5.0;
        assert!(
            last < 0.5 * first,
            "{share:?} {combine:?}: TD loss {first} → {last}: {losses:?}"
        );
        assert_eq!(learner.updates(), 50);
    }
}

#[test]
fn shared_weights_are_fewer_round_trip_and_refuse_another_sharing_s_bytes() {
    let inf = info(3);
    let modes = [
        (Share::None, false),
        (Share::Coord, false),
        (Share::All, false),
        (Share::All, true),
    ];
    let sizes: Vec<((Share, bool), usize, Vec<u8>)> = modes
        .into_iter()
        .map(|(share, own_heads)| {
            let mut cfg = config(true, Combine::Additive);
            cfg.agent.share = share;
            cfg.agent.own_heads = own_heads;
            let mut learner = Learner::new(&cfg, &inf);
            learner.update(&acted_batch(&cfg, &inf, 2, 2, 3)).unwrap();
            let bytes = learner.policy_bytes().unwrap();
            let p = Policy::from_bytes(&cfg.agent, &inf, &bytes).unwrap();
            assert_eq!(p.to_bytes().unwrap(), bytes, "{share:?}: bytes round trip");
            let params: usize = crate::model::export::named_parameters(p.net())
                .iter()
                .map(|(_, _, v)| v.len())
                .sum();
            ((share, own_heads), params, bytes)
        })
        .collect();
    assert!(
        sizes[0].1 > sizes[1].1 && sizes[1].1 > sizes[2].1,
        "parameters none > coord > all: {:?}",
        sizes.iter().map(|s| (s.0, s.1)).collect::<Vec<_>>()
    );
    // Own heads add n − 1 copies of the Q_self head and of the additive Q_coord head.
    let cfg = config(true, Combine::Additive);
    let (h, a) = (cfg.agent.hidden, inf.n_actions);
    assert_eq!(
        sizes[3].1,
        sizes[2].1 + 2 * (inf.n_agents - 1) * (h * a + a)
    );
    // A policy of one sharing mode refuses another's weights (the sizes header differs).
    for ((share, own_heads), _, _) in &sizes {
        let agent = AgentConfig {
            share: *share,
            own_heads: *own_heads,
            ..config(true, Combine::Additive).agent
        };
        for (other, _, bytes) in &sizes {
            let loaded = Policy::from_bytes(&agent, &inf, bytes);
            let same = (*share, *own_heads) == *other;
            assert_eq!(loaded.is_ok(), same, "{share:?} {own_heads} ← {other:?}");
        }
    }
}

#[test]
fn learning_rate_decays_linearly_over_the_planned_updates() {
    let mut cfg = config(false, Combine::Additive);
    cfg.train.env_steps = 200;
    cfg.train.replay.ratio = 0.02; // 4 planned updates
    cfg.train.optim.lr_final_frac = 0.25;
    let inf = info(2);
    let batch = acted_batch(&cfg, &inf, 2, 2, 3);
    let mut learner = Learner::new(&cfg, &inf);
    let mut scales = vec![learner.lr_scale()];
    for _ in 0..6 {
        learner.update(&batch).unwrap();
        scales.push(learner.lr_scale());
    }
    let want = [1.0, 0.8125, 0.625, 0.4375, 0.25, 0.25, 0.25];
    for (got, want) in scales.iter().zip(want) {
        assert!((got - want).abs() < 1e-12, "{scales:?}");
    }
    // A late start holds the rates until that fraction of the planned updates.
    cfg.train.optim.lr_decay_start = 0.5; // flat for 2 updates, then 0.25 at the 4th
    let mut late = Learner::new(&cfg, &inf);
    let mut scales = vec![late.lr_scale()];
    for _ in 0..5 {
        late.update(&batch).unwrap();
        scales.push(late.lr_scale());
    }
    let want = [1.0, 1.0, 1.0, 0.625, 0.25, 0.25];
    for (got, want) in scales.iter().zip(want) {
        assert!((got - want).abs() < 1e-12, "{scales:?}");
    }
    // A constant schedule is the default, for the Coordinator's own fall too.
    let plain = Learner::new(&config(false, Combine::Additive), &inf);
    assert_eq!(plain.lr_scale(), 1.0);
    assert_eq!(plain.coord_lr_scale(), 1.0);
}

#[test]
fn the_coordinators_rate_alone_falls_to_its_final_fraction_and_stays() {
    let mut cfg = config(true, Combine::Additive);
    cfg.train.env_steps = 400;
    cfg.train.replay.ratio = 0.02; // 8 planned updates
    cfg.train.coord.lr_decay_start = 0.25; // flat for 2 updates
    cfg.train.coord.lr_decay_end = 0.75; // 0 from the 6th on
    cfg.train.coord.lr_final_frac = 0.0;
    let inf = info(2);
    let batch = acted_batch(&cfg, &inf, 2, 2, 3);
    let mut learner = Learner::new(&cfg, &inf);
    let mut scales = vec![(learner.lr_scale(), learner.coord_lr_scale())];
    let mut coord_before = coord_weights(&learner);
    let mut moved = Vec::new();
    for _ in 0..9 {
        learner.update(&batch).unwrap();
        scales.push((learner.lr_scale(), learner.coord_lr_scale()));
        let now = coord_weights(&learner);
        moved.push(now != coord_before);
        coord_before = now;
    }
    let want = [1.0, 1.0, 1.0, 0.75, 0.5, 0.25, 0.0, 0.0, 0.0, 0.0];
    for ((q, c), want) in scales.iter().zip(want) {
        assert_eq!(*q, 1.0, "{scales:?}");
        assert!((c - want).abs() < 1e-12, "{scales:?}");
    }
    // `scales[u]` is the one update u stepped with: from the 6th on (0) the Coordinator
    // stays where it is.
    assert!(moved[..5].iter().all(|&m| m), "{moved:?}");
    assert!(moved[5..].iter().all(|&m| !m), "{moved:?}");
}

/// Every Coordinator weight of the learner's online network, in traversal order.
fn coord_weights(learner: &Learner) -> Vec<f32> {
    let coord = learner.online().coord.as_ref().expect("comm on");
    crate::learn::optim::host_values(coord).concat()
}

/// The first `k` chunks of `batch` (every array is chunk-major).
fn first_chunks(batch: &Batch, k: usize) -> Batch {
    fn head<T: Clone>(v: &[T], b: usize, k: usize) -> Vec<T> {
        v[..v.len() / b * k].to_vec()
    }
    let b = batch.b;
    Batch {
        b: k,
        c: batch.c,
        obs: head(&batch.obs, b, k),
        actions: head(&batch.actions, b, k),
        rewards: head(&batch.rewards, b, k),
        alive: head(&batch.alive, b, k),
        terminated: head(&batch.terminated, b, k),
        truncated: head(&batch.truncated, b, k),
        valid: head(&batch.valid, b, k),
        messages: head(&batch.messages, b, k),
        listen: head(&batch.listen, b, k),
        heard: head(&batch.heard, b, k),
        hidden0: head(&batch.hidden0, b, k),
    }
}

/// Collects every float parameter value a module holds, in module order.
struct Values(Vec<f32>);

impl burn::module::ModuleVisitor for Values {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0
            .extend(param.val().into_data().try_into_vec::<f32>().unwrap());
    }
}

/// Every Coordinator parameter value, in module order.
fn coord_values(learner: &Learner) -> Vec<f32> {
    let mut v = Values(Vec::new());
    learner
        .online()
        .coord
        .as_ref()
        .unwrap()
        .valid()
        .visit(&mut v);
    v.0
}

#[test]
fn coordinator_loss_on_a_sub_batch_is_the_loss_of_those_chunks() {
    let mut cfg = config(true, Combine::Additive);
    cfg.train.coord.lr = 1e-2;
    let inf = info(3);
    let batch = acted_batch(&cfg, &inf, 6, 3, 21);
    let head = first_chunks(&batch, 2);

    // k = 2 of 6 chunks vs. a batch of just those 2 chunks with the loss over all of them.
    let mut sub = cfg.clone();
    sub.train.coord.batch = 2;
    let mut on_sub = Learner::new(&sub, &inf);
    let mut on_head = Learner::new(&cfg, &inf);
    let mut on_all = Learner::new(&cfg, &inf);
    let s_sub = on_sub.update(&batch).unwrap();
    let s_head = on_head.update(&head).unwrap();
    let s_all = on_all.update(&batch).unwrap();

    assert!(s_head.coord_loss > 0.0, "{s_head:?}");
    let close = |a: f32, b: f32| (a - b).abs() <= 1e-5 * (1.0 + a.abs().max(b.abs()));
    assert!(
        close(s_sub.coord_loss, s_head.coord_loss),
        "{s_sub:?} vs {s_head:?}"
    );
    assert_eq!(s_sub.coord_rate, s_head.coord_rate);
    assert_eq!(s_sub.good_ratio, s_head.good_ratio);
    // The Coordinator learns only from L_C, so its step is the one of those 2 chunks ...
    let (w_sub, w_head, w_all) = (
        coord_values(&on_sub),
        coord_values(&on_head),
        coord_values(&on_all),
    );
    assert_ne!(
        w_sub, w_all,
        "a sub-batch loss must differ from the full one"
    );
    let max_diff = w_sub
        .iter()
        .zip(&w_head)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(max_diff < 1e-5, "Coordinator weights differ by {max_diff}");
    // ... while the TD loss (and the double-Q step, whose Coordinator state now comes from a
    // no-gradient pass for chunks 2..6) still covers the whole batch.
    assert!(
        close(s_sub.td_loss, s_all.td_loss),
        "{s_sub:?} vs {s_all:?}"
    );
}

#[test]
fn n_step_targets_sum_discounted_rewards_and_stop_at_the_chunk_and_the_episode_end() {
    // Two chunks (B = 2) of C = 4 steps, time-major rows t·2 + j. γ = 0.5.
    // Chunk 0: rewards 1, 2, 3, 4, no end. Chunk 1: rewards 1, 1, 8 and a terminal at t = 2,
    // then one padding step.
    let reward = [1.0, 1.0, 2.0, 1.0, 3.0, 8.0, 4.0, 0.0];
    let not_terminal = [1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0];
    let valid = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0];
    let boot = [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0];
    let g = 0.5f32;
    let (one, m1) = n_step_targets(&reward, &not_terminal, &valid, &boot, None, (4, 2), (g, 1));
    assert_eq!(m1, 1.0, "n = 1 sums one reward per target");
    for r in 0..8 {
        assert_eq!(one[r], reward[r] + g * not_terminal[r] * boot[r], "row {r}");
    }
    let (three, m3) = n_step_targets(&reward, &not_terminal, &valid, &boot, None, (4, 2), (g, 3));
    // Lengths over the 7 valid rows: chunk 0 sums 3, 3, 2, 1; chunk 1 (terminal at t = 2) 3, 2, 1.
    assert_eq!(m3, 15.0 / 7.0);
    // Chunk 0, t = 0: 1 + ½·2 + ¼·3 + ⅛·boot(t=2) = 2.75 + 6.25.
    assert_eq!(three[0], 1.0 + 0.5 * 2.0 + 0.25 * 3.0 + 0.125 * 50.0);
    // t = 2: only two steps left in the chunk: 3 + ½·4 + ¼·boot(t=3).
    assert_eq!(three[4], 3.0 + 0.5 * 4.0 + 0.25 * 70.0);
    // t = 3: the last step bootstraps after one step.
    assert_eq!(three[6], 4.0 + 0.5 * 70.0);
    // Chunk 1, t = 0: 1 + ½·1 + ¼·8 and no bootstrap (the terminal at t = 2).
    assert_eq!(three[1], 1.0 + 0.5 + 0.25 * 8.0);
    // t = 2: the terminal step itself.
    assert_eq!(three[5], 8.0);
    // Truncation without a terminal: the last valid step bootstraps, padding is never read.
    let nt_trunc = [1.0; 8];
    let (y, _) = n_step_targets(&reward, &nt_trunc, &valid, &boot, None, (4, 2), (g, 4));
    assert_eq!(y[3], 1.0 + 0.5 * 8.0 + 0.25 * 60.0);
}

#[test]
fn the_n_step_cut_stops_before_a_non_greedy_step_and_bootstraps_there() {
    // One chunk (B = 1) of C = 4 steps, γ = ½, no episode end.
    let reward = [1.0, 2.0, 3.0, 4.0];
    let ones = [1.0; 4];
    let boot = [10.0, 20.0, 30.0, 40.0];
    let g = 0.5f32;
    let (all_greedy, m_all) =
        n_step_targets(&reward, &ones, &ones, &boot, Some(&ones), (4, 1), (g, 4));
    let (uncut, m_uncut) = n_step_targets(&reward, &ones, &ones, &boot, None, (4, 1), (g, 4));
    assert_eq!(all_greedy, uncut, "all steps greedy: the same as no cut");
    assert_eq!((m_all, m_uncut), (2.5, 2.5), "4, 3, 2, 1 steps");
    // Step 2 explored: from t = 0 the sum takes r0, r1 and bootstraps from boot(t=1);
    // t = 1 likewise stops after one step; t = 2's own action is free (the sum runs on).
    let greedy = [1.0, 1.0, 0.0, 1.0];
    let (y, m_cut) = n_step_targets(&reward, &ones, &ones, &boot, Some(&greedy), (4, 1), (g, 4));
    assert_eq!(m_cut, 6.0 / 4.0, "2, 1, 2, 1 steps after the cut");
    assert_eq!(y[0], 1.0 + 0.5 * 2.0 + 0.25 * 20.0);
    assert_eq!(y[1], 2.0 + 0.5 * 20.0);
    assert_eq!(y[2], uncut[2]);
    assert_eq!(y[2], 3.0 + 0.5 * 4.0 + 0.25 * 40.0);
    assert_eq!(y[3], 4.0 + 0.5 * 40.0);
}

#[test]
fn a_step_is_greedy_when_every_alive_agent_took_the_argmax() {
    // n = 2 agents, C = 3, B = 2: rows t·2 + j. a_star row t·2 + j is step t+1's argmax.
    let (n, c, b) = (2, 3, 2);
    let actions = [
        0, 0, 1, 2, 3, 3, // agent 0, rows 0..6
        4, 4, 1, 1, 0, 2, // agent 1
    ];
    let a_star = [
        1, 9, 3, 3, 0, 0, // agent 0: steps 1..3 of chunk 0 want 1, 3, –; chunk 1: 9, 3, –
        1, 1, 0, 0, 0, 0, // agent 1
    ];
    let mut alive = vec![1.0f32; n * (c + 1) * b];
    // Agent 1 is done from step 2 on in chunk 1 (row 5): its action there does not count.
    alive[(c + 1) * b + 5] = 0.0;
    let g = greedy_steps(&a_star, &actions, &alive, (n, c, b));
    // Row 2 (t=1, j=0): agent 0 took 1 = argmax 1, agent 1 took 1 = 1 → greedy.
    // Row 3 (t=1, j=1): agent 0 took 2 ≠ 9 → not. Row 4 (t=2, j=0): 3 = 3 and 0 = 0 → greedy.
    // Row 5 (t=2, j=1): agent 0 took 3 = 3, agent 1 is done → greedy.
    assert_eq!(g, vec![1.0, 1.0, 1.0, 0.0, 1.0, 1.0]);
}

#[test]
fn the_n_step_cut_changes_the_update_only_when_data_is_not_greedy() {
    let mut cfg = config(true, Combine::Additive);
    (cfg.train.replay.chunk_len, cfg.train.td.n_step) = (4, 3);
    let inf = info(3);
    // Acted greedily by the learner's own initial weights with the stored masks: every step is
    // the online argmax, so the cut changes nothing.
    let greedy = acted_batch(&cfg, &inf, 3, 4, 6);
    let mut cut_cfg = cfg.clone();
    cut_cfg.train.td.n_step_cut = true;
    assert!(cut_cfg.validate().is_empty(), "{:?}", cut_cfg.validate());
    let loss = |c: &Config, batch: &Batch| {
        let s = Learner::new(c, &inf).update(batch).unwrap();
        assert!(s.applied);
        s.td_loss
    };
    assert_eq!(loss(&cfg, &greedy), loss(&cut_cfg, &greedy));
    // One agent explored at step 1 of every chunk: sums from step 0 stop there.
    let mut explored = greedy.clone();
    let n = inf.n_agents;
    for chunk in 0..3 {
        let a = &mut explored.actions[(chunk * 4 + 1) * n];
        *a = (*a + 1) % 5;
    }
    assert_ne!(
        loss(&cfg, &explored),
        loss(&cut_cfg, &explored),
        "the cut shortened the sums that crossed an exploratory step"
    );
    let mut no_double = cut_cfg.clone();
    no_double.train.td.double_q = false;
    assert!(
        no_double
            .validate()
            .iter()
            .any(|p| p.contains("train.td.n_step_cut")),
        "the cut needs double Q"
    );
}

#[test]
fn a_non_finite_loss_skips_the_step_and_leaves_every_weight_as_it_was() {
    let cfg = config(true, Combine::Additive);
    let inf = info(3);
    let good = acted_batch(&cfg, &inf, 3, 2, 6);
    let mut poisoned = good.clone();
    poisoned.rewards[1] = f32::NAN;
    let mut a = Learner::new(&cfg, &inf);
    let mut b = Learner::new(&cfg, &inf);
    let before = a.policy_bytes().unwrap();
    let s = a.update(&poisoned).unwrap();
    assert!(!s.applied && s.td_loss.is_nan(), "{s:?}");
    assert_eq!(a.updates(), 1, "the skipped update is counted");
    assert_eq!(a.policy_bytes().unwrap(), before, "no weight moved");
    // The next good update is exactly the one a fresh learner makes: the optimiser states and
    // the targets were not touched either.
    let (sa, sb) = (a.update(&good).unwrap(), b.update(&good).unwrap());
    assert!(sa.applied && sb.applied);
    assert_eq!(sa, sb);
    // (Weight bytes of two learners differ in their parameter ids; the statistics of one more
    // update compare the weights and Adam states the first good step left.)
    assert_eq!(a.update(&good).unwrap(), b.update(&good).unwrap());
}

#[test]
fn a_lost_intent_is_not_replayed_as_heard() {
    let cfg = config(true, Combine::Additive);
    let learner = Learner::new(&cfg, &info(3));
    let (n, b, c) = (3, 2, 2);
    let mut batch = acted_batch(&cfg, &info(3), b, c, 9);
    // Chunk 1, step 0: receiver 2 did not get sender 0's intent in time.
    let s = c; // chunk 1, t = 0 in [B, C] order
    batch.heard[s * n * n + 2 * n] = 0.0;
    let inp = Inputs::new(&batch, &learner.dims(), 0, true, &default_device()).unwrap();
    // present [n, (C+1)·B, n], row t·B + chunk.
    let present: Vec<f32> = inp.present.into_data().try_into_vec().unwrap();
    let rows1 = (c + 1) * b;
    let at = |i: usize, r: usize, j: usize| present[(i * rows1 + r) * n + j];
    assert_eq!(at(2, 1, 0), 0.0, "the lost intent is absent");
    assert_eq!(at(2, 1, 1), 1.0, "the other peer was heard");
    assert_eq!(at(1, 1, 0), 1.0, "another receiver heard sender 0");
    assert_eq!(at(2, 0, 0), 1.0, "chunk 0 heard everyone");
    assert_eq!(at(2, c * b + 1, 0), 1.0, "step C: every alive peer");
    // The update runs with it, and its diagnostics are finite.
    let mut learner = learner;
    let stats = learner.update(&batch).unwrap();
    assert!(stats.applied);
    assert!(stats.action_gap >= stats.action_gap_p5 && stats.action_gap_p5 >= 0.0);
    assert!(stats.coord_entropy > 0.0 && stats.coord_entropy <= std::f32::consts::LN_2 + 1e-5);
}

#[test]
fn module_norms_cover_every_module_and_steps_are_measured_on_log_updates() {
    let mut cfg = config(true, Combine::Additive);
    cfg.train.log_every = 2;
    let mut learner = Learner::new(&cfg, &info(3));
    let names: Vec<&str> = learner.weight_norms().iter().map(|(m, _)| *m).collect();
    assert_eq!(
        names,
        [
            "fe", "gru", "q_self", "intents", "combine", "coord", "mixer"
        ]
    );
    assert!(learner.weight_norms().iter().all(|(_, v)| *v > 0.0));
    let batch = acted_batch(&cfg, &info(3), 4, 2, 3);
    learner.update(&batch).unwrap();
    assert!(
        learner.step_norms().is_empty(),
        "update 1 is not a log update"
    );
    learner.update(&batch).unwrap();
    let steps = learner.step_norms();
    assert_eq!(steps.len(), 7);
    assert!(
        steps.iter().any(|(m, v)| *m == "fe" && *v > 0.0),
        "the feature extractor moved: {steps:?}"
    );
    // Without comm: no intents, combine or Coordinator parameters.
    let learner = Learner::new(&config(false, Combine::Additive), &info(3));
    let norms = learner.weight_norms();
    assert_eq!(norms.len(), 6);
    assert_eq!(norms[3], ("intents", 0.0));
}

#[test]
fn an_average_for_evaluation_only_leaves_acting_on_the_online_weights() {
    let mut cfg = config(true, Combine::Additive);
    cfg.train.optim.ema_tau = 0.25;
    cfg.train.optim.ema_for = crate::config::EmaFor::Evaluation;
    let batch = acted_batch(&cfg, &info(3), 4, 2, 21);
    let mut learner = Learner::new(&cfg, &info(3));
    assert!(learner.acts_apart());
    let before = crate::learn::optim::host_values(&learner.online_net()).concat();
    learner.update(&batch).unwrap();
    let online = crate::learn::optim::host_values(&learner.online().valid()).concat();
    let acting = crate::learn::optim::host_values(&learner.acting_net()).concat();
    let delivered = crate::learn::optim::host_values(&learner.online_net()).concat();
    assert_eq!(acting, online, "acting keeps the online weights");
    assert_ne!(delivered, online, "the delivered policy is the average");
    for ((b, o), d) in before.iter().zip(&online).zip(&delivered) {
        assert!(
            (d - (0.75 * b + 0.25 * o)).abs() < 1e-6,
            "θ̄ = 0.75 θ̄₀ + 0.25 θ"
        );
    }
    // The broadcast carries the online weights; the saved policy carries the average.
    let decode = |bytes: Vec<u8>| {
        let p = Policy::from_bytes(&cfg.agent, &info(3), &bytes).unwrap();
        crate::learn::optim::host_values(p.net()).concat()
    };
    assert_eq!(decode(learner.acting_bytes().unwrap()), online);
    assert_eq!(decode(learner.policy_bytes().unwrap()), delivered);
    // The online trajectory is that of a run without an average.
    let mut plain = Learner::new(&config(true, Combine::Additive), &info(3));
    assert!(!plain.acts_apart());
    plain.update(&batch).unwrap();
    assert_eq!(
        crate::learn::optim::host_values(&plain.acting_net()).concat(),
        online
    );
}

#[test]
fn before_its_start_the_average_follows_the_online_weights() {
    let mut cfg = config(true, Combine::Additive);
    cfg.train.optim.ema_tau = 0.25;
    cfg.train.optim.ema_for = crate::config::EmaFor::Evaluation;
    cfg.train.optim.ema_start = 0.5;
    // 4 planned updates: the first ends at 1/4 (θ̄ ← θ), the second at 2/4 (averaged).
    cfg.train.env_steps = 200;
    cfg.train.replay.ratio = 0.02;
    let batch = acted_batch(&cfg, &info(3), 4, 2, 21);
    let mut learner = Learner::new(&cfg, &info(3));
    let values = |net: &crate::model::CoMixNet| crate::learn::optim::host_values(net).concat();
    learner.update(&batch).unwrap();
    let first = values(&learner.online().valid());
    assert_eq!(
        values(&learner.online_net()),
        first,
        "θ̄ = θ before the start"
    );
    learner.update(&batch).unwrap();
    let second = values(&learner.online().valid());
    assert_ne!(second, first);
    for ((a, b), d) in first
        .iter()
        .zip(&second)
        .zip(&values(&learner.online_net()))
    {
        assert!(
            (d - (0.75 * a + 0.25 * b)).abs() < 1e-6,
            "θ̄ = 0.75 θ₁ + 0.25 θ₂"
        );
    }
}

#[test]
fn the_polyak_average_is_what_acts_and_what_resumes() {
    let mut cfg = config(true, Combine::Additive);
    cfg.train.optim.ema_tau = 0.25;
    let batch = acted_batch(&cfg, &info(3), 4, 2, 21);
    let mut learner = Learner::new(&cfg, &info(3));
    let before = crate::learn::optim::host_values(&learner.online_net()).concat();
    learner.update(&batch).unwrap();
    let online = crate::learn::optim::host_values(&learner.online().valid()).concat();
    let acting = crate::learn::optim::host_values(&learner.online_net()).concat();
    assert_ne!(online, before, "the online weights moved");
    for ((b, o), a) in before.iter().zip(&online).zip(&acting) {
        assert!(
            (a - (0.75 * b + 0.25 * o)).abs() < 1e-6,
            "θ̄ = 0.75 θ̄₀ + 0.25 θ"
        );
    }
    // The published weights are the average too.
    let policy =
        Policy::from_bytes(&cfg.agent, &info(3), &learner.policy_bytes().unwrap()).unwrap();
    assert_eq!(
        crate::learn::optim::host_values(policy.net()).concat(),
        acting
    );
    // An exact resume restores the average; a state without one cannot resume an EMA run.
    let state = learner.state_bytes().unwrap();
    let mut resumed = Learner::new(&cfg, &info(3));
    resumed.load_state(&state).unwrap();
    assert_eq!(
        crate::learn::optim::host_values(&resumed.online_net()).concat(),
        acting
    );
    let plain = Learner::new(&config(true, Combine::Additive), &info(3));
    let err = Learner::new(&cfg, &info(3))
        .load_state(&plain.state_bytes().unwrap())
        .unwrap_err();
    assert!(err.to_string().contains("ema"), "{err}");
}

#[test]
fn advantage_learning_lowers_the_targets_of_non_greedy_actions_only() {
    let cfg = config(true, Combine::Additive);
    let batch = acted_batch(&cfg, &info(3), 4, 2, 31);
    let plain = Learner::new(&cfg, &info(3)).update(&batch).unwrap();
    let mut al_cfg = cfg.clone();
    al_cfg.train.td.advantage_alpha = 0.5;
    let al = Learner::new(&al_cfg, &info(3)).update(&batch).unwrap();
    // The same weights and data: the online side is unchanged, the target only falls.
    assert_eq!(al.q_tot_mean, plain.q_tot_mean);
    assert!(
        al.target_mean < plain.target_mean,
        "{} vs {}",
        al.target_mean,
        plain.target_mean
    );
    // A batch of the target's own greedy actions has no gap: the targets are the plain ones.
    let mut learner = Learner::new(&al_cfg, &info(3));
    let greedy = greedy_batch(&learner, &batch);
    let with_al = learner.update(&greedy).unwrap();
    let without = Learner::new(&cfg, &info(3)).update(&greedy).unwrap();
    assert!(
        (with_al.target_mean - without.target_mean).abs() < 1e-5,
        "{} vs {}",
        with_al.target_mean,
        without.target_mean
    );
    // The per-agent targets (`td.individual`) take the same correction with each agent's own
    // gap: none on the greedy batch, some on the acted one.
    let ind = |alpha: f32, batch: &Batch| {
        let mut c = cfg.clone();
        c.train.td.individual = 1.0;
        c.train.td.advantage_alpha = alpha;
        Learner::new(&c, &info(3))
            .update(batch)
            .unwrap()
            .individual_loss
    };
    let (g_al, g_plain) = (ind(0.5, &greedy), ind(0.0, &greedy));
    assert!((g_al - g_plain).abs() < 1e-5, "{g_al} vs {g_plain}");
    let (a_al, a_plain) = (ind(0.5, &batch), ind(0.0, &batch));
    assert!((a_al - a_plain).abs() > 1e-4, "{a_al} vs {a_plain}");
}

#[test]
fn stored_target_masks_equal_the_targets_own_where_they_agree_and_differ_where_they_do_not() {
    // At initialisation the target network is the online one. On chunks acted with the argmax
    // Coordinator by that network, the stored messages and masks are the ones the target's
    // own unroll forms again, and step C's are the double-Q step's: the two modes give the same
    // TD targets (`train.td.target_masks`, docs/design.md "Target masks"). Gumbel-sampled
    // masks are not the argmax ones, and the stored mode reads them (seen through the additive
    // combination: the gated one's gate keeps Q_coord near 0 at initialisation).
    for (combine, share, alpha, n_step) in [
        (Combine::Additive, Share::None, 0.0, 1),
        (Combine::Additive, Share::All, 0.5, 2),
        (Combine::Gated, Share::All, 0.0, 1),
    ] {
        let mut cfg = config(true, combine);
        cfg.agent.share = share;
        cfg.train.td.advantage_alpha = alpha;
        cfg.train.td.n_step = n_step;
        let mut stored_cfg = cfg.clone();
        stored_cfg.train.td.target_masks = TargetMasks::Stored;
        let stats =
            |cfg: &Config, batch: &Batch| Learner::new(cfg, &info(3)).update(batch).unwrap();
        let argmax = acted_batch_with(&cfg, &info(3), (4, 3), 9, false);
        let (own, stored) = (stats(&cfg, &argmax), stats(&stored_cfg, &argmax));
        let case = format!("{combine:?} {share:?} α = {alpha}");
        assert!(
            (own.target_mean - stored.target_mean).abs() < 1e-5
                && (own.td_loss - stored.td_loss).abs() < 1e-5,
            "{case}: {own:?} vs {stored:?}"
        );
        if combine == Combine::Gated {
            continue;
        }
        let sampled = acted_batch_with(&cfg, &info(3), (4, 3), 9, true);
        let (own, stored) = (stats(&cfg, &sampled), stats(&stored_cfg, &sampled));
        assert!(
            (own.target_mean - stored.target_mean).abs() > 1e-4,
            "{case}: sampled masks change the stored mode's targets: {own:?} vs {stored:?}"
        );
    }
    // Stored masks need double Q (step C's decisions are its step's).
    let mut cfg = config(true, Combine::Additive);
    cfg.train.td.target_masks = TargetMasks::Stored;
    cfg.train.td.double_q = false;
    let problems = cfg.validate();
    assert!(
        problems.iter().any(|p| p.contains("train.td.target_masks")),
        "{problems:?}"
    );
}

/// `batch` with every stored action replaced by the (fresh) target network's greedy action,
/// replayed the way the learner's target unroll sees it.
fn greedy_batch(learner: &Learner, batch: &Batch) -> Batch {
    let dims = learner.dims();
    let inp = Inputs::new(batch, &dims, 0, true, &default_device()).unwrap();
    let (n, b, c) = (dims.n_agents, batch.b, batch.c);
    let target = learner.online().q.valid();
    let x = target.features(inp.obs.clone());
    let q = super::learner::greedy_unroll_for_tests(learner.online(), x, &inp, b); // [n, (C+1)·B, A]
    let a: Vec<i64> = q.argmax(2).into_data().try_into_vec_as::<i64>().unwrap();
    let mut out = batch.clone();
    for t in 0..c {
        for bi in 0..b {
            for i in 0..n {
                out.actions[(bi * c + t) * n + i] = a[i * (c + 1) * b + t * b + bi];
            }
        }
    }
    out
}

/// Random `[n, rows, n]` 0/1 flags off the diagonal (a present or listened mask).
fn random_pairs(n: usize, rows: usize, seed: u64, p: f64) -> Vec<f32> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    (0..n * rows * n)
        .map(|x| {
            let (i, j) = (x / (rows * n), x % n);
            f32::from(u8::from(i != j && rng.random_bool(p)))
        })
        .collect()
}

#[test]
fn the_gains_equal_flipping_each_pair_alone_and_rerunning_the_combination() {
    // `share = all` takes the per-sender projection (`QNet::combine_listen_alternatives`).
    let cases = [Combine::Additive, Combine::Gated]
        .into_iter()
        .flat_map(|c| [(c, Share::None), (c, Share::All)]);
    for (combine, share) in cases {
        let (n, rows) = (4, 5);
        let mut cfg = config(true, combine);
        cfg.agent.share = share;
        let learner = Learner::new(&cfg, &info(n));
        let net = learner.online().valid();
        let q_net = &net.q;
        let e = q_net.intents.as_ref().unwrap();
        let d = learner.dims();
        let dev = default_device();
        let mut init = crate::model::init::Init::new(4);
        let mut random = |shape: [usize; 3]| {
            Tensor::<3>::from_data(
                TensorData::new(init.normal(shape.iter().product(), 1.0), shape),
                &dev,
            )
        };
        let table = random([rows, n, d.msg_dim()]);
        let h = random([n, rows, d.hidden]);
        let q_self = random([n, rows, d.n_actions]);
        let states = random([1, rows, d.state_dim]).reshape([rows, d.state_dim]);
        let present_v = random_pairs(n, rows, 1, 0.8);
        let chosen_v: Vec<f32> = random_pairs(n, rows, 2, 0.5)
            .iter()
            .zip(&present_v)
            .map(|(c, p)| c * p)
            .collect();
        let mask =
            |v: &[f32]| Tensor::<3>::from_data(TensorData::new(v.to_vec(), [n, rows, n]), &dev);
        // The plain composition: every intent through both layers, the mean, the combination.
        let u_full = e.forward(table.clone());
        let max_q_of = |listen: Tensor<3>| {
            let (mean, any) = mean_intent(u_full.clone(), listen);
            let q = q_net.combine(q_self.clone(), h.clone(), mean, any).q;
            crate::model::to_vec(q.max_dim(2)) // [n·R]
        };
        let (mean, any) = mean_intent(u_full.clone(), mask(&chosen_v));
        let q = q_net.combine(q_self.clone(), h.clone(), mean, any).q;
        let base = max_q_of(mask(&chosen_v));
        let w_bar =
            crate::model::to_vec(learner.target_mixer.w_bar(states.clone()).swap_dims(0, 1)); // [n·R]
        let got = crate::model::to_vec(learner.coordination_gain(
            q_net,
            e.hidden(table),
            q_self.clone(),
            h.clone(),
            q,
            mask(&chosen_v),
            mask(&present_v),
            states,
        )); // [n, R, n]
        for i in 0..n {
            for k in 0..n {
                if i == k {
                    for r in 0..rows {
                        assert_eq!(got[(i * rows + r) * n + k], 0.0, "self pair");
                    }
                    continue;
                }
                let mut alt = chosen_v.clone();
                for r in 0..rows {
                    let at = (i * rows + r) * n + k;
                    alt[at] = (1.0 - alt[at]) * present_v[at];
                }
                let flipped = max_q_of(mask(&alt));
                for r in 0..rows {
                    let ir = i * rows + r;
                    let want = ((flipped[ir] - base[ir]) * w_bar[ir]).max(0.0);
                    let g = got[ir * n + k];
                    assert!(
                        (g - want).abs() <= 1e-4 * (1.0 + want.abs()),
                        "{combine:?} gain ({i}, {k}) row {r}: {g} vs {want}"
                    );
                }
            }
        }
        assert!(got.iter().any(|&g| g > 0.0), "some flip must gain");
    }
}

#[test]
fn counterfactual_masks_flip_only_present_pairs_at_their_rate_and_replay_alike() {
    let (n, b, c) = (4, 4, 5);
    let mut cfg = config(true, Combine::Additive);
    cfg.train.coord.mask_flip = 0.25;
    let mut learner = Learner::new(&cfg, &info(n));
    let mut batch = acted_batch(&cfg, &info(n), b, c, 21);
    // Two intents lost: those pairs are absent and must keep their stored decision.
    batch.heard[n * n + n] = 0.0; // chunk 0, t = 1: receiver 1 missed sender 0
    batch.heard[3 * c * n * n + 2] = 0.0; // chunk 3, t = 0: receiver 0 missed sender 2
    let inp = Inputs::new(&batch, &learner.dims(), 0, true, &default_device()).unwrap();
    let rows = c * b;
    let host = |t: Tensor<3>| -> Vec<f32> { t.into_data().try_into_vec().unwrap() };
    let stored = host(inp.listen.clone());
    let present = host(inp.present.clone().narrow(1, 0, rows));
    let flipped = host(learner.counterfactual_masks(&inp));
    let (mut flips, mut pairs) = (0usize, 0usize);
    for ((&l, &p), &f) in stored.iter().zip(&present).zip(&flipped) {
        assert!(f == 0.0 || f == 1.0, "a mask stays binary, got {f}");
        if p == 0.0 {
            assert_eq!(
                f, l,
                "an absent pair (self, dead, lost intent) keeps its stored value"
            );
        } else {
            pairs += 1;
            flips += usize::from(f != l);
        }
    }
    // 12 present pairs per row × 20 rows, minus the two lost intents.
    assert_eq!(pairs, n * (n - 1) * rows - 2);
    let rate = flips as f64 / pairs as f64;
    assert!(
        (0.15..0.35).contains(&rate),
        "flip rate {rate} far from 0.25"
    );
    // The same update counter draws the same masks (a resumed run); the next one others.
    assert_eq!(host(learner.counterfactual_masks(&inp)), flipped);
    learner.update(&batch).unwrap();
    assert_ne!(host(learner.counterfactual_masks(&inp)), flipped);
    // p = 0 leaves the update as the stored masks give it; p > 0 changes it.
    let mut cfg0 = cfg.clone();
    cfg0.train.coord.mask_flip = 0.0;
    let (mut plain, mut flipping) = (Learner::new(&cfg0, &info(n)), Learner::new(&cfg, &info(n)));
    let (s0, s1) = (
        plain.update(&batch).unwrap(),
        flipping.update(&batch).unwrap(),
    );
    assert!(s0.applied && s1.applied);
    assert_ne!(s0.td_loss, s1.td_loss, "the flipped masks reach the Q pass");
}

#[test]
fn the_side_passes_give_the_same_update_on_their_own_thread_or_the_callers() {
    use super::learner::SidePlace;
    for coord_batch in [0, 2] {
        let mut cfg = config(true, Combine::Additive);
        cfg.train.coord.batch = coord_batch; // 2 of 4 chunks: the end state of the rest too
        let inf = info(3);
        let batch = acted_batch(&cfg, &inf, 4, 3, 5);
        let mut apart = Learner::new(&cfg, &inf);
        let mut here = Learner::new(&cfg, &inf);
        apart.side_place = SidePlace::OwnThread;
        here.side_place = SidePlace::Caller;
        assert!(apart.side_passes_apart() && !here.side_passes_apart());
        for _ in 0..2 {
            let (a, h) = (apart.update(&batch).unwrap(), here.update(&batch).unwrap());
            assert!(a.applied && h.applied);
            assert_eq!(a.td_loss.to_bits(), h.td_loss.to_bits(), "{a:?} vs {h:?}");
            assert_eq!(a.coord_loss.to_bits(), h.coord_loss.to_bits());
        }
        // Every weight, bit for bit: the agent network (Coordinator included), the target
        // network and the mixer.
        let values = |l: &Learner| -> Vec<u32> {
            let mut v = Values(Vec::new());
            l.online().valid().visit(&mut v);
            l.target_q.visit(&mut v);
            l.mixer.valid().visit(&mut v);
            v.0.iter().map(|x| x.to_bits()).collect()
        };
        let (a, h) = (values(&apart), values(&here));
        assert!(!a.is_empty());
        assert!(
            a == h,
            "coord.batch = {coord_batch}: the weights after two updates differ"
        );
    }
}

#[test]
fn the_side_passes_join_the_q_branch_only_where_the_coordinator_is_the_longest() {
    use super::learner::SidePlace;
    let costs = |coord: f64, q: f64, side: f64| {
        vec![
            (Part::TargetPass, side),
            (Part::CoordReplay, coord / 3.0),
            (Part::QForward, q / 2.0),
            (Part::Gains, 0.0),
            (Part::TdTargets, 0.0),
            (Part::QBackward, q / 2.0),
            (Part::CoordBackward, 2.0 * coord / 3.0),
            (Part::Steps, 0.0),
        ]
    };
    // PP-4 thesis shape (bench's counts, G mul-add): Coordinator 6.15, Q 3.51, target 3.19.
    assert_eq!(
        SidePlace::for_costs(&costs(6.15, 3.51, 3.19)),
        SidePlace::Caller
    );
    // Switch's preset: Coordinator 0.78 on 4 chunks, Q 1.38, target 2.21.
    assert_eq!(
        SidePlace::for_costs(&costs(0.78, 1.38, 2.21)),
        SidePlace::OwnThread
    );
    // No Coordinator (no comm): nothing to balance against.
    assert_eq!(
        SidePlace::for_costs(&costs(0.0, 1.0, 1.0)),
        SidePlace::OwnThread
    );
    // Learner::new applies the rule to its own sizes.
    let cfg = config(false, Combine::Additive);
    assert!(Learner::new(&cfg, &info(3)).side_passes_apart());
}
