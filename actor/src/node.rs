//! The actor process loop: join the bus, wait for the learner's weights, then step the envs
//! with agents that hear each other only through the bus, streaming chunks and episode
//! summaries to the learner, until `Control::Stop` or Ctrl-C.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use comix::config::Config;
use comix::explore::ActionSelection;
use comix::model::Policy;
use comix::replay::Chunk;
use comix::runner::{FinishedEpisode, Runner};
use proto::bus::SessionSettings;
use proto::{Control, EpisodeStats, Role, RunId, Status, TransitionChunk, Weights, keys};
use tracing::{info, warn};
use zenoh::Wait;
use zenoh::handlers::{FifoChannel, FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::{Sample, SampleKind};

use crate::Error;
use crate::agent::{Agent, Inbox, InboxCounters, StepId};
use crate::pace::Pacer;

/// How this actor joins the run.
#[derive(Clone, Debug)]
pub struct ActorOptions {
    /// Actor number (unique within the run).
    pub id: u32,
    /// The learner's endpoint, e.g. `tcp/127.0.0.1:7447`.
    pub learner: String,
    /// Env instances hosted (default: the config's `train.n_envs`).
    pub n_envs: Option<usize>,
    /// Give up if no learner answers for this long (None = wait forever).
    pub join_timeout: Option<Duration>,
}

/// What an actor did, returned when it stops.
#[derive(Clone, Debug, Default)]
pub struct ActorSummary {
    pub env_steps: u64,
    pub episodes: u64,
    pub chunks_sent: u64,
    pub epochs: u64,
    pub weights_version: u64,
    pub weights_applied: u64,
    pub weights_rejected: u64,
    pub control_decode_errors: u64,
    /// Times this actor had sent its share of a weights version and waited (see [`Pacer`]).
    pub pace_waits: u64,
    /// Of those, waits that ran out (`cluster.pace_wait_ms`) before newer weights came.
    pub pace_timeouts: u64,
    /// Seconds spent in those waits.
    pub pace_wait_s: f64,
    /// Status messages from the learner that failed to decode.
    pub status_decode_errors: u64,
    pub inbox: InboxCounters,
    pub stop_reason: String,
}

/// A fresh epoch id: differs between restarts of the same actor number.
fn new_epoch(id: u32) -> u64 {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0) as u64;
    let mut x = nanos ^ (u64::from(std::process::id()) << 32) ^ u64::from(id).rotate_left(17);
    // splitmix64 finaliser, so consecutive starts give unrelated ids.
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (x ^ (x >> 31)) & 0x000f_ffff_ffff_ffff
}

struct Bus {
    session: zenoh::Session,
    run: RunId,
    id: u32,
    transitions: Publisher<'static>,
    episodes: Publisher<'static>,
    weights: Subscriber<FifoChannelHandler<Sample>>,
    control: Subscriber<FifoChannelHandler<Sample>>,
    learners: Subscriber<FifoChannelHandler<Sample>>,
    /// The learner's status (actors alive, waiting for data); only the latest matter.
    status: Subscriber<RingChannelHandler<Sample>>,
    token: Option<LivelinessToken>,
}

fn bus_err(what: &'static str) -> impl Fn(zenoh::Error) -> Error {
    move |e| Error::Bus {
        what,
        message: e.to_string(),
    }
}

impl Bus {
    fn open(run: &RunId, id: u32, learner: &str) -> Result<Self, Error> {
        let session = crate::open_session(&SessionSettings::member(learner))?;
        let transitions = session
            .declare_publisher(keys::transitions(run, id))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(bus_err("declaring the transitions publisher"))?;
        let episodes = session
            .declare_publisher(keys::episodes(run, id))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(bus_err("declaring the episodes publisher"))?;
        let weights = session
            .declare_subscriber(keys::weights(run))
            .with(FifoChannel::new(8))
            .wait()
            .map_err(bus_err("subscribing to weights"))?;
        let control = session
            .declare_subscriber(keys::control(run))
            .with(FifoChannel::new(64))
            .wait()
            .map_err(bus_err("subscribing to control"))?;
        let learners = session
            .liveliness()
            .declare_subscriber(keys::alive_all(run))
            .history(true)
            .with(FifoChannel::new(256))
            .wait()
            .map_err(bus_err("subscribing to liveliness"))?;
        let status = session
            .declare_subscriber(keys::status(run))
            .with(RingChannel::new(4))
            .wait()
            .map_err(bus_err("subscribing to status"))?;
        Ok(Self {
            session,
            run: run.clone(),
            id,
            transitions,
            episodes,
            weights,
            control,
            learners,
            status,
            token: None,
        })
    }

    /// Announce this actor's epoch (replacing an earlier token).
    fn announce(&mut self, epoch: u64) -> Result<(), Error> {
        self.token = None;
        let key = keys::alive(&self.run, Role::Actor, format!("{}-{epoch}", self.id))?;
        let token = self
            .session
            .liveliness()
            .declare_token(key)
            .wait()
            .map_err(bus_err("declaring liveliness"))?;
        self.token = Some(token);
        Ok(())
    }

    /// Ask the learner's queryable for the latest weights.
    fn fetch_latest(&self, timeout: Duration) -> Option<Weights> {
        let replies = self
            .session
            .get(keys::weights_latest(&self.run))
            .timeout(timeout)
            .wait()
            .ok()?;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                match proto::decode::<Weights>(&sample.payload().to_bytes()) {
                    Ok(w) => return Some(w),
                    Err(e) => warn!(error = %e, "bad weights reply"),
                }
            }
        }
        None
    }
}

/// Learner presence as seen through liveliness tokens.
#[derive(Default)]
struct LearnerWatch {
    present: u32,
    lost: bool,
}

impl LearnerWatch {
    fn poll(&mut self, sub: &Subscriber<FifoChannelHandler<Sample>>) {
        while let Ok(Some(s)) = sub.try_recv() {
            if !matches!(
                keys::parse_alive(s.key_expr().as_str()),
                Some((Role::Learner, _))
            ) {
                continue;
            }
            match s.kind() {
                SampleKind::Put => self.present += 1,
                SampleKind::Delete => {
                    self.present = self.present.saturating_sub(1);
                    if self.present == 0 {
                        self.lost = true;
                    }
                }
            }
        }
    }
}

/// What the actor knows of the learner from its status messages.
#[derive(Default)]
struct LearnerView {
    /// Actors alive as the learner counts them (0 until the first status).
    actors: u32,
    /// When a status last said the learner was waiting for data.
    hungry_at: Option<Instant>,
    decode_errors: u64,
}

impl LearnerView {
    /// Read the statuses that arrived; returns the learner's latest intake, if any came.
    fn poll(&mut self, sub: &Subscriber<RingChannelHandler<Sample>>) -> Option<u64> {
        let mut ingested = None;
        while let Ok(Some(s)) = sub.try_recv() {
            match proto::decode::<Status>(&s.payload().to_bytes()) {
                Ok(st) => {
                    self.actors = st.actors;
                    ingested = Some(st.env_steps);
                    if st.waiting_for_data {
                        self.hungry_at = Some(Instant::now());
                    }
                }
                Err(e) => {
                    self.decode_errors += 1;
                    warn!(error = %e, "dropped a bad status message");
                }
            }
        }
        ingested
    }
}

/// Run an actor until Stop, Ctrl-C (`stop`) or a join timeout.
pub fn run(cfg: &Config, opts: &ActorOptions, stop: &AtomicBool) -> Result<ActorSummary, Error> {
    let run = RunId::new(cfg.name.clone())?;
    let info = cfg.env.info();
    let n = info.n_agents;
    let mut bus = Bus::open(&run, opts.id, &opts.learner)?;
    let mut agents: Vec<Agent> = (0..n)
        .map(|i| Agent::new(&bus.session, &run, opts.id, i as u16))
        .collect::<Result<_, _>>()?;
    let mut inbox = Inbox::new(&bus.session, &run, opts.id)?;
    let deadline = Duration::from_millis(cfg.cluster.step_deadline_ms);
    let mut summary = ActorSummary::default();
    let mut watch = LearnerWatch::default();

    // Join: wait for the learner's weights (with backoff), then build the policy from them.
    let mut epoch = new_epoch(opts.id);
    bus.announce(epoch)?;
    summary.epochs = 1;
    let Some(first) = wait_for_weights(&bus, opts, stop) else {
        summary.stop_reason = "no learner answered".into();
        return Ok(summary);
    };
    let mut policy =
        Policy::from_bytes(&cfg.agent, &info, &first.record).map_err(|e| Error::Weights {
            version: first.version,
            message: e.to_string(),
        })?;
    let mut version = first.version;
    let mut learner_env_steps = first.env_steps;
    summary.weights_version = version;
    info!(actor = opts.id, epoch, version, "joined the learner");

    let mut cfg_env = cfg.clone();
    if let Some(e) = opts.n_envs {
        cfg_env.train.n_envs = e;
    }
    let seed = cfg.seed ^ (u64::from(opts.id) + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ epoch;
    let mut runner = Runner::for_training(&cfg_env, &policy, seed);
    let e_count = runner.n_envs();
    let p = policy.msg_dim();
    let mut table = vec![0.0f32; e_count * n * p];
    let mut present = vec![false; e_count * n * n];
    let mut missing_pairs = vec![0u64; e_count];
    let mut seq = 0u64;
    let mut step = 0u64;
    let mut episodes_per_slot = vec![0u64; e_count];
    let mut pacer = Pacer::new(cfg, e_count);
    let mut learner_view = LearnerView::default();
    pacer.learner_ingested(first.env_steps, learner_view.actors);
    pacer.reopen();
    let mut paused_since: Option<Instant> = None;

    loop {
        if stop.load(Ordering::Relaxed) {
            summary.stop_reason = "interrupted".into();
            break;
        }
        if let Some(reason) = poll_control(&bus, &mut summary) {
            summary.stop_reason = reason;
            break;
        }
        // Newest weights between steps.
        while let Ok(Some(s)) = bus.weights.try_recv() {
            match proto::decode::<Weights>(&s.payload().to_bytes()) {
                Ok(w) if w.version > version => match policy.load_bytes(&w.record) {
                    Ok(()) => {
                        version = w.version;
                        learner_env_steps = w.env_steps;
                        summary.weights_applied += 1;
                        pacer.learner_ingested(w.env_steps, learner_view.actors);
                    }
                    Err(e) => {
                        summary.weights_rejected += 1;
                        warn!(version = w.version, error = %e, "weights do not fit; kept the current ones");
                    }
                },
                Ok(_) => {}
                Err(e) => {
                    summary.weights_rejected += 1;
                    warn!(error = %e, "dropped bad weights");
                }
            }
        }
        // Learner gone: stop streaming, rejoin with a new epoch and the latest weights.
        watch.poll(&bus.learners);
        if watch.lost {
            watch.lost = false;
            warn!(
                actor = opts.id,
                epoch, "learner vanished; waiting to rejoin"
            );
            runner.discard_open_chunks();
            epoch = new_epoch(opts.id);
            seq = 0;
            bus.announce(epoch)?;
            summary.epochs += 1;
            let Some(w) = wait_for_weights(&bus, opts, stop) else {
                summary.stop_reason = if stop.load(Ordering::Relaxed) {
                    "interrupted"
                } else {
                    "learner did not come back"
                }
                .into();
                break;
            };
            if let Err(e) = policy.load_bytes(&w.record) {
                return Err(Error::Weights {
                    version: w.version,
                    message: e.to_string(),
                });
            }
            version = w.version;
            learner_env_steps = w.env_steps;
            pacer.learner_ingested(w.env_steps, learner_view.actors);
            pacer.reopen();
            info!(actor = opts.id, epoch, version, "rejoined the learner");
        }

        // Pacing: once this actor's share of the version is sent, wait (bounded) for newer
        // weights or for a learner that says it waits for data; the loop's top polls both.
        if let Some(ingested) = learner_view.poll(&bus.status) {
            pacer.learner_ingested(ingested, learner_view.actors);
        }
        if pacer.must_wait(learner_view.actors) {
            let since = *paused_since.get_or_insert_with(|| {
                summary.pace_waits += 1;
                Instant::now()
            });
            let hungry = learner_view.hungry_at.is_some_and(|t| t > since);
            let timed_out = since.elapsed() >= Duration::from_millis(cfg.cluster.pace_wait_ms);
            if !(hungry || timed_out) {
                std::thread::sleep(Duration::from_millis(2));
                continue;
            }
            if hungry {
                pacer.reopen();
            } else {
                summary.pace_timeouts += 1;
                pacer.grant(learner_view.actors);
            }
        }
        if let Some(since) = paused_since.take() {
            summary.pace_wait_s += since.elapsed().as_secs_f64();
        }

        // One step: phase 1 → intents out over the bus → peers' intents in → phase 2 → env.
        let at = StepId {
            actor: opts.id,
            epoch,
            step,
        };
        // burn's kernels inline on this thread (see `comix::model::serial`): the actors share
        // the cores with each other and the learner.
        let own = comix::model::serial(|| runner.begin_step(&policy));
        let alive = runner.alive_before().to_vec();
        for agent in &mut agents {
            // An agent done in every env publishes nothing, and nobody waits for it.
            agent.publish_intent(at, version, n, own.messages(), own.greedy(), &alive)?;
        }
        let expect: Vec<bool> = (0..n)
            .map(|j| (0..e_count).any(|e| alive[e * n + j]))
            .collect();
        let got = inbox.collect(at, &expect, e_count, p, deadline, &mut table);
        for e in 0..e_count {
            for i in 0..n {
                let row = (e * n + i) * p;
                table[row..row + p].copy_from_slice(&own.messages()[row..row + p]);
                for j in 0..n {
                    let heard = i != j && alive[e * n + i] && alive[e * n + j] && got.arrived[j];
                    present[(e * n + i) * n + j] = heard;
                    if i != j && alive[e * n + i] && alive[e * n + j] && !got.arrived[j] {
                        missing_pairs[e] += 1;
                    }
                }
            }
        }
        let how = ActionSelection::training(&cfg.agent, learner_env_steps, cfg.train.env_steps);
        let report = comix::model::serial(|| {
            runner.finish_step(
                &policy,
                &own,
                &table,
                &present,
                how,
                cfg.agent.coord_sampling,
            )
        });
        step += 1;
        summary.env_steps += e_count as u64;
        pacer.sent(e_count as u64);

        for (slot, chunk) in report.chunks {
            let msg = to_wire(
                &chunk,
                opts.id,
                epoch,
                seq,
                version,
                slot,
                episodes_per_slot[slot],
            );
            seq += 1;
            let bytes = proto::encode(&msg)?;
            match bus.transitions.put(bytes).wait() {
                Ok(()) => summary.chunks_sent += 1,
                Err(e) => warn!(error = %e, "could not publish a chunk"),
            }
        }
        for ep in report.finished {
            episodes_per_slot[ep.env_slot] += 1;
            summary.episodes += 1;
            let stats = episode_stats(
                &ep,
                opts.id,
                epoch,
                version,
                missing_pairs[ep.env_slot],
                inbox.counters.late,
            );
            missing_pairs[ep.env_slot] = 0;
            let bytes = proto::encode(&stats)?;
            if let Err(e) = bus.episodes.put(bytes).wait() {
                warn!(error = %e, "could not publish episode stats");
            }
        }
    }
    summary.inbox = inbox.counters;
    summary.status_decode_errors = learner_view.decode_errors;
    summary.weights_version = version;
    info!(
        actor = opts.id,
        env_steps = summary.env_steps,
        chunks = summary.chunks_sent,
        pace_waits = summary.pace_waits,
        pace_timeouts = summary.pace_timeouts,
        pace_wait_s = format!("{:.1}", summary.pace_wait_s),
        reason = %summary.stop_reason,
        "actor stopped"
    );
    drop(bus.token.take());
    let _ = bus.session.close().wait();
    Ok(summary)
}

fn poll_control(bus: &Bus, summary: &mut ActorSummary) -> Option<String> {
    while let Ok(Some(s)) = bus.control.try_recv() {
        match proto::decode::<Control>(&s.payload().to_bytes()) {
            Ok(Control::Stop { reason }) => return Some(format!("stop: {reason}")),
            Ok(_) => {}
            Err(e) => {
                summary.control_decode_errors += 1;
                warn!(error = %e, "dropped a bad control message");
            }
        }
    }
    None
}

/// Poll the learner's queryable with backoff until weights come back (or stop / timeout).
fn wait_for_weights(bus: &Bus, opts: &ActorOptions, stop: &AtomicBool) -> Option<Weights> {
    let start = Instant::now();
    let mut backoff = Duration::from_millis(100);
    loop {
        if stop.load(Ordering::Relaxed) {
            return None;
        }
        if let Some(w) = bus.fetch_latest(Duration::from_millis(1000)) {
            return Some(w);
        }
        if opts.join_timeout.is_some_and(|t| start.elapsed() > t) {
            return None;
        }
        std::thread::sleep(backoff);
        // Capped at 500 ms: a learner that comes back is seen within half a second (the
        // query itself returns at once while no route to the learner exists).
        backoff = (backoff * 2).min(Duration::from_millis(500));
    }
}

fn to_wire(
    c: &Chunk,
    actor: u32,
    epoch: u64,
    seq: u64,
    version: u64,
    slot: usize,
    episode: u64,
) -> TransitionChunk {
    TransitionChunk {
        actor,
        epoch,
        seq,
        policy_version: version,
        env_slot: slot as u32,
        episode,
        t0: 0,
        n_agents: c.n_agents as u16,
        obs_dim: c.obs_dim as u16,
        n_actions: 5,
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

fn episode_stats(
    ep: &FinishedEpisode,
    actor: u32,
    epoch: u64,
    version: u64,
    missing: u64,
    late: u64,
) -> EpisodeStats {
    let s = &ep.summary;
    EpisodeStats {
        actor,
        epoch,
        policy_version: version,
        env_slot: ep.env_slot as u32,
        episode: 0,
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
