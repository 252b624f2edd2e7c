//! `comix bench bus`: the A2A exchange and the weights broadcast over a real Zenoh router on
//! loopback, with the actor's own [`actor::agent`] code on the sending and receiving side.

use std::time::{Duration, Instant};

use actor::agent::{Agent, Inbox, StepId};
use bus::{Qos, Queue, Session};
use comix::config::Config;
use comix::learn::Learner;
use comix::model::Policy;
use proto::bus::SessionSettings;
use proto::{RunId, Weights, keys};

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let idx = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[idx]
}

fn free_endpoint() -> anyhow::Result<String> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

pub(crate) fn bench_bus(config: &Config, rounds: usize, broadcasts: usize) -> anyhow::Result<()> {
    let endpoint = free_endpoint()?;
    let router = Session::open(&SessionSettings::learner(&endpoint))?;
    let client = Session::open(&SessionSettings::member(&endpoint))?;
    let run = RunId::new("bench-bus")?;
    println!("bus over a Zenoh router on {endpoint} (actor = client session)");

    // A2A rounds: every agent publishes its intent for E env rows, the inbox gathers all n.
    let n_envs = config.train.n_envs;
    for n in [4usize, 16] {
        let p = n + config.agent.hidden + 5;
        let mut agents: Vec<Agent> = (0..n)
            .map(|i| Agent::new(&client, &run, n as u32, i as u16))
            .collect::<Result<_, _>>()?;
        let mut inbox = Inbox::new(&client, &run, n as u32)?;
        let messages: Vec<f32> = (0..n_envs * n * p).map(|i| (i % 17) as f32 * 0.1).collect();
        let greedy = vec![1usize; n_envs * n];
        let alive = vec![true; n_envs * n];
        let expect = vec![true; n];
        let mut table = vec![0.0f32; n_envs * n * p];
        std::thread::sleep(Duration::from_millis(300)); // let the subscription settle
        let mut lat = Vec::with_capacity(rounds);
        for step in 0..(rounds + 50) as u64 {
            let at = StepId {
                actor: n as u32,
                epoch: 1,
                step,
            };
            let t0 = Instant::now();
            for a in &mut agents {
                a.publish_intent(at, 1, n, &messages, &greedy, &alive)?;
            }
            let got = inbox.collect(at, &expect, n_envs, p, Duration::from_secs(1), &mut table);
            let dt = t0.elapsed().as_secs_f64() * 1e6;
            anyhow::ensure!(
                got.arrived.iter().all(|&a| a),
                "intents lost in round {step}"
            );
            if step >= 50 {
                lat.push(dt);
            }
        }
        lat.sort_by(f64::total_cmp);
        println!(
            "  A2A round, {n:>2} agents × E={n_envs} rows, P={p}: p50 {:>7.1} µs  p99 {:>7.1} µs  max {:>8.1} µs ({rounds} rounds)",
            percentile(&lat, 0.5),
            percentile(&lat, 0.99),
            lat.last().copied().unwrap_or(0.0)
        );
    }

    // Weights broadcast: learner publishes, the actor receives, decodes and loads.
    let info = config.env.info();
    let learner = Learner::new(config, &info);
    let mut policy = Policy::new(&config.agent, &info, 1);
    let publisher = router.sender::<Weights>(keys::weights(&run), Qos::RELIABLE)?;
    let mut sub = client.receiver::<Weights>(keys::weights(&run), Queue::Fifo(4))?;
    std::thread::sleep(Duration::from_millis(300));
    let record = learner.acting_bytes()?;
    let size = record.len();
    let (mut wire, mut total) = (Vec::new(), Vec::new());
    for v in 0..broadcasts as u64 {
        let t0 = Instant::now();
        publisher.put(&Weights::new(v + 1, v, 0, learner.acting_bytes()?))?;
        let frame = sub
            .frame_timeout(Duration::from_secs(10))?
            .ok_or_else(|| anyhow::anyhow!("weights broadcast {v} not received"))?;
        let t_wire = t0.elapsed().as_secs_f64() * 1e3;
        let w = sub
            .decode(&frame)
            .ok_or_else(|| anyhow::anyhow!("weights broadcast {v} did not decode"))?;
        policy.load_bytes(&w.record)?;
        wire.push(t_wire);
        total.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    wire.sort_by(f64::total_cmp);
    total.sort_by(f64::total_cmp);
    println!(
        "  weights broadcast, {} ({} agents, {:.2} MB record): serialise+send+receive p50 {:.2} ms, +decode+load p50 {:.2} ms (p99 {:.2} ms, {broadcasts} broadcasts)",
        config.name,
        info.n_agents,
        size as f64 / 1e6,
        percentile(&wire, 0.5),
        percentile(&total, 0.5),
        percentile(&total, 0.99)
    );
    client.close();
    router.close();
    Ok(())
}
