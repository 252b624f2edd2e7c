//! `comix bench env`: the env step function timed here (clocks belong in the I/O crate).

use std::time::Instant;

use comix::env::{MultiAgentEnv, VecEnv, make_env};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use comix::config::CoordSampling;
use comix::explore::ActionSelection;
use comix::learn::{Learner, Part, update_costs};
use comix::model::Policy;
use comix::replay::Replay;
use comix::runner::Runner;

use crate::cli::BenchCommand;

/// Pre-drawn random actions, so the timing measures the env, not the RNG.
const ACTION_TABLE_ROWS: usize = 4096;

pub(crate) fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Bus {
            cfg,
            rounds,
            broadcasts,
        } => {
            let config = crate::load_config(cfg.config.as_deref(), &cfg.set)?;
            crate::cmd::bench_bus::bench_bus(&config, rounds, broadcasts)
        }
        BenchCommand::Train {
            cfg,
            updates,
            steps,
        } => {
            let config = crate::load_config(cfg.config.as_deref(), &cfg.set)?;
            bench_train(&config, updates, steps)
        }
        BenchCommand::Env { cfg, envs, steps } => {
            let config = crate::load_config(cfg.config.as_deref(), &cfg.set)?;
            anyhow::ensure!(envs >= 1, "--envs must be ≥ 1");
            let info = config.env.info();
            let n = info.n_agents;
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(config.seed);
            let table: Vec<usize> = (0..ACTION_TABLE_ROWS * n * envs)
                .map(|_| rng.random_range(0..info.n_actions))
                .collect();

            // One env.
            let mut env = make_env(&config.env, config.seed);
            env.reset(Some(config.seed));
            let mut episodes = 0u64;
            let start = Instant::now();
            for s in 0..steps as usize {
                let row = (s % ACTION_TABLE_ROWS) * n;
                let over = env.step(&table[row..row + n]).episode_over();
                if over {
                    env.reset(None);
                    episodes += 1;
                }
            }
            let single = start.elapsed().as_secs_f64();

            // Vectorised wrapper.
            let mut venv = VecEnv::new(&config.env, envs, config.seed);
            venv.reset_all();
            let vec_steps = (steps as usize).div_ceil(envs);
            let start = Instant::now();
            for s in 0..vec_steps {
                let row = (s % ACTION_TABLE_ROWS) * n * envs;
                venv.step(&table[row..row + n * envs]);
            }
            let vectorised = start.elapsed().as_secs_f64();
            let vec_total = (vec_steps * envs) as f64;

            println!(
                "{} ({} agents, obs {}), random actions, release build: {}",
                config.name,
                n,
                info.obs_dim,
                cfg!(not(debug_assertions))
            );
            println!(
                "  one env       {:>12.0} env steps/s  {:>12.0} agent steps/s  ({steps} steps, {episodes} episodes, {single:.3} s)",
                steps as f64 / single,
                (steps as f64) * n as f64 / single
            );
            println!(
                "  vec env E={envs:<4}{:>12.0} env steps/s  {:>12.0} agent steps/s  ({} steps, {vectorised:.3} s)",
                vec_total / vectorised,
                vec_total * n as f64 / vectorised,
                vec_total as u64
            );
            Ok(())
        }
    }
}

/// Acting µs per env step, update ms, and the env steps/s they imply at the replay ratio;
/// then a real training loop (acting + updates at the ratio) timed end to end.
fn bench_train(
    config: &comix::config::Config,
    n_updates: usize,
    n_steps: usize,
) -> anyhow::Result<()> {
    let t = &config.train.replay;
    let info = config.env.info();
    let mut learner = Learner::new(config, &info);
    let mut policy = Policy::from_bytes(&config.agent, &info, &learner.acting_bytes()?)?;
    let mut runner = Runner::for_training(config, &policy, config.seed);
    let mut replay = Replay::new(t.capacity);
    let how = ActionSelection::EpsilonGreedy(0.3);
    let e = runner.n_envs();

    // Acting: fill the replay with at least one batch worth of chunks while timing (kernels
    // serial, as the trainer acts).
    let start = Instant::now();
    comix::fast::serial(|| {
        for _ in 0..n_steps {
            for (_, c) in runner
                .step(&policy, how, config.agent.coord_sampling)
                .chunks
            {
                replay.push(c);
            }
        }
    });
    let act_s = start.elapsed().as_secs_f64() / n_steps as f64;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
    let batch = replay
        .sample(t.batch_size, t.chunk_len, &mut rng)
        .ok_or_else(|| anyhow::anyhow!("no chunks collected; raise --steps"))?;

    // Updates (one warm-up call first).
    learner.update(&batch)?;
    let start = Instant::now();
    for _ in 0..n_updates {
        let b = replay
            .sample(t.batch_size, t.chunk_len, &mut rng)
            .unwrap_or_else(|| batch.clone());
        learner.update(&b)?;
    }
    let upd_s = start.elapsed().as_secs_f64() / n_updates as f64;
    // Where the time goes: as many more updates, their parts one after another, each timed.
    let mut part_s = [0.0f64; Part::ALL.len()];
    for _ in 0..n_updates {
        let b = replay
            .sample(t.batch_size, t.chunk_len, &mut rng)
            .unwrap_or_else(|| batch.clone());
        for (slot, (_, took)) in part_s.iter_mut().zip(learner.profile(&b)?) {
            *slot += took.as_secs_f64() / n_updates as f64;
        }
    }
    let start = Instant::now();
    for _ in 0..n_updates {
        policy.load_bytes(&learner.acting_bytes()?)?;
    }
    let bytes_s = start.elapsed().as_secs_f64() / n_updates as f64;
    let start = Instant::now();
    for _ in 0..n_updates {
        policy.set_net(learner.acting_net())?;
    }
    let sync_s = start.elapsed().as_secs_f64() / n_updates as f64;

    // Implied: per env step, acting / E plus ratio × (update + in-process weight hand-off), as
    // if nothing overlapped.
    let per_env_step = act_s / e as f64 + t.ratio * (upd_s + sync_s);

    // Measured: the loop of the trainer (act while the updates owed so far run, store,
    // sync; see `learner::local::train`), no eval.
    let (loop_s, loop_updates) = measured_loop(
        config,
        &mut learner,
        &mut policy,
        &mut runner,
        &mut replay,
        &mut rng,
        n_steps,
    )?;
    let loop_steps = n_steps;

    println!(
        "{}: {} agents, E = {e}, batch {} × chunk {}, replay ratio {}",
        config.name, info.n_agents, t.batch_size, t.chunk_len, t.ratio
    );
    println!(
        "  acting        {:>9.1} µs per vectorised step ({:.1} µs per env step)",
        act_s * 1e6,
        act_s * 1e6 / e as f64
    );
    println!(
        "  update        {:>9.2} ms (B × C = {} × {}; target pass {})",
        upd_s * 1e3,
        t.batch_size,
        t.chunk_len,
        if learner.side_passes_apart() {
            "on a thread of its own"
        } else {
            "on the Q branch's thread"
        }
    );
    print_parts(
        &update_costs(&learner.dims(), &config.train),
        &part_s,
        upd_s,
    );
    println!(
        "  weight sync   {:>9.3} ms in process (shared tensors); {:.2} ms as bytes out + in (actors)",
        sync_s * 1e3,
        bytes_s * 1e3
    );
    println!(
        "  implied       {:>9.0} env steps/s at the replay ratio (acting and updates in turn)",
        1.0 / per_env_step
    );
    println!(
        "  measured loop {:>9.0} env steps/s ({} env steps, {} updates, {:.2} s)",
        (loop_steps * e) as f64 / loop_s,
        loop_steps * e,
        loop_updates,
        loop_s
    );
    Ok(())
}

/// The profile's table: per part the multiply-adds counted from the sizes, the serial ms and
/// their rate; then the sums beside the threaded update's ms.
fn print_parts(costs: &[(Part, f64)], part_s: &[f64], threaded_s: f64) {
    println!(
        "    {:<22} {:>10} {:>9} {:>13}",
        "part (serial)", "G mul-add", "ms", "G mul-add/s"
    );
    let (mut macs, mut secs) = (0.0, 0.0);
    for ((part, cost), s) in costs.iter().zip(part_s) {
        let rate = if *cost > 0.0 {
            format!("{:.1}", cost / s / 1e9)
        } else {
            "–".into()
        };
        println!(
            "    {:<22} {:>10.3} {:>9.1} {:>13}",
            part.name(),
            cost / 1e9,
            s * 1e3,
            rate
        );
        macs += cost;
        secs += s;
    }
    println!(
        "    {:<22} {:>10.3} {:>9.1} {:>13.1}   (threaded update {:.1} ms)",
        "sum",
        macs / 1e9,
        secs * 1e3,
        macs / secs / 1e9,
        threaded_s * 1e3
    );
}

/// The trainer's loop for `runner_steps` vectorised steps (acting beside the updates owed so
/// far, as `learner::local::train` runs them): its seconds and the updates it made.
fn measured_loop(
    config: &comix::config::Config,
    learner: &mut Learner,
    policy: &mut Policy,
    runner: &mut Runner,
    replay: &mut Replay,
    rng: &mut Xoshiro256PlusPlus,
    runner_steps: usize,
) -> anyhow::Result<(f64, usize)> {
    let t = &config.train.replay;
    let how = ActionSelection::EpsilonGreedy(0.3);
    let e = runner.n_envs();
    let mut credit = 0.0;
    let mut loop_updates = 0;
    let loop_steps = runner_steps;
    let mut done = 0;
    let start = Instant::now();
    while done < loop_steps {
        // The steps until the next update comes due, acted while the owed updates run.
        let (mut c, mut k) = (credit - f64::floor(credit), 0);
        while k < loop_steps - done {
            k += 1;
            c += e as f64 * t.ratio;
            if c >= 1.0 {
                break;
            }
        }
        let acting = policy.clone();
        let (reports, updated) = std::thread::scope(|s| {
            let steps = s.spawn(|| {
                comix::fast::serial(|| {
                    (0..k)
                        .map(|_| runner.step(&acting, how, CoordSampling::Gumbel))
                        .collect::<Vec<_>>()
                })
            });
            let mut updated = Ok(false);
            while credit >= 1.0 && updated.is_ok() {
                credit -= 1.0;
                if let Some(b) = replay.sample(t.batch_size, t.chunk_len, rng) {
                    updated = learner.update(&b).map(|_| true);
                    loop_updates += 1;
                }
            }
            let reports = steps
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
            (reports, updated)
        });
        if updated? {
            policy.set_net(learner.acting_net())?;
        }
        for report in reports {
            for (_, c) in report.chunks {
                replay.push(c);
            }
            credit += e as f64 * t.ratio;
        }
        done += k;
    }
    let loop_s = start.elapsed().as_secs_f64();
    Ok((loop_s, loop_updates))
}
