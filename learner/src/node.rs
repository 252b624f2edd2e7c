//! The learner process: a Zenoh router that ingests actors' chunks and episode summaries,
//! holds the replay ratio, trains, and publishes versioned weights (also served on a
//! queryable for joining actors), until the budget is spent or it is told to stop.
//!
//! Bad input never stops it: an undecodable or ill-shaped chunk, one from an unknown actor
//! epoch or one older than `max_policy_lag` updates is counted and dropped.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use comix::config::Config;
use comix::replay::Chunk;
use proto::bus::SessionSettings;
use proto::{Control, EpisodeStats, Role, RunId, Status, TransitionChunk, Weights, keys};
use serde::Serialize;
use tracing::{info, warn};
use zenoh::Wait;
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::query::Queryable;
use zenoh::sample::{Sample, SampleKind};

use crate::Error;
use crate::core::{Core, EpisodeRecord, TrainSummary};

/// How the learner process runs.
#[derive(Clone, Debug)]
pub struct NodeOptions {
    pub run_dir: PathBuf,
    /// Listen endpoint, e.g. `tcp/0.0.0.0:7447`.
    pub listen: String,
    pub resume: bool,
    pub progress: bool,
}

/// Counters of the ingest path (all also written as `system` metrics).
#[derive(Clone, Debug, Default, Serialize, PartialEq, Eq)]
pub struct IngestCounters {
    pub chunks_received: u64,
    pub chunks_used: u64,
    pub decode_errors: u64,
    pub shape_errors: u64,
    pub unknown_epoch: u64,
    pub too_old: u64,
    pub seq_gaps: u64,
    pub episodes_received: u64,
    pub episode_decode_errors: u64,
    /// Times the update loop waited for data (the ratio was owed no update).
    pub waits_for_data: u64,
    /// Chunks dropped unread because the staging queue was over its bound (oldest first).
    pub backlog_dropped: u64,
}

/// Per-actor bookkeeping.
#[derive(Clone, Debug, Default)]
struct ActorInfo {
    epochs: HashSet<u64>,
    next_seq: HashMap<u64, u64>,
    env_steps: u64,
    chunks: u64,
}

fn bus_err(what: &'static str) -> impl Fn(zenoh::Error) -> Error {
    move |e| Error::Bus {
        what,
        message: e.to_string(),
    }
}

/// Open a Zenoh session from bus settings.
fn open_session(settings: &SessionSettings) -> Result<zenoh::Session, Error> {
    let mut config = zenoh::Config::default();
    for (key, value) in settings.json5_pairs() {
        config.insert_json5(key, &value).map_err(|e| Error::Bus {
            what: "configuring the session",
            message: format!("{key} = {value}: {e}"),
        })?;
    }
    zenoh::open(config)
        .wait()
        .map_err(bus_err("opening the session"))
}

struct Bus {
    session: zenoh::Session,
    transitions: Subscriber<FifoChannelHandler<Sample>>,
    episodes: Subscriber<FifoChannelHandler<Sample>>,
    alive: Subscriber<FifoChannelHandler<Sample>>,
    control_in: Subscriber<FifoChannelHandler<Sample>>,
    weights: Publisher<'static>,
    control: Publisher<'static>,
    status: Publisher<'static>,
    latest: Arc<Mutex<Option<Vec<u8>>>>,
    _queryable: Queryable<()>,
    _token: zenoh::liveliness::LivelinessToken,
}

impl Bus {
    fn open(run: &RunId, listen: &str) -> Result<Self, Error> {
        let session = open_session(&SessionSettings::learner(listen))?;
        let transitions = session
            .declare_subscriber(keys::transitions_all(run))
            .with(FifoChannel::new(256))
            .wait()
            .map_err(bus_err("subscribing to transitions"))?;
        let episodes = session
            .declare_subscriber(keys::episodes_all(run))
            .with(FifoChannel::new(1024))
            .wait()
            .map_err(bus_err("subscribing to episodes"))?;
        let alive = session
            .liveliness()
            .declare_subscriber(keys::alive_all(run))
            .history(true)
            .with(FifoChannel::new(1024))
            .wait()
            .map_err(bus_err("subscribing to liveliness"))?;
        let control_in = session
            .declare_subscriber(keys::control(run))
            .with(FifoChannel::new(64))
            .wait()
            .map_err(bus_err("subscribing to control"))?;
        let weights = session
            .declare_publisher(keys::weights(run))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(bus_err("declaring the weights publisher"))?;
        let control = session
            .declare_publisher(keys::control(run))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(bus_err("declaring the control publisher"))?;
        let status = session
            .declare_publisher(keys::status(run))
            .wait()
            .map_err(bus_err("declaring status"))?;
        let latest: Arc<Mutex<Option<Vec<u8>>>> = Arc::new(Mutex::new(None));
        let served = latest.clone();
        let queryable = session
            .declare_queryable(keys::weights_latest(run))
            .callback(move |query| {
                // The lock is held only to clone the bytes; no await happens under it.
                let bytes = served.lock().ok().and_then(|g| g.clone());
                if let Some(bytes) = bytes
                    && let Err(e) = query.reply(query.key_expr().clone(), bytes).wait()
                {
                    warn!(error = %e, "could not answer a weights query");
                }
            })
            .wait()
            .map_err(bus_err("declaring the weights queryable"))?;
        let token = session
            .liveliness()
            .declare_token(keys::alive(run, Role::Learner, "0")?)
            .wait()
            .map_err(bus_err("declaring liveliness"))?;
        Ok(Self {
            session,
            transitions,
            episodes,
            alive,
            control_in,
            weights,
            control,
            status,
            latest,
            _queryable: queryable,
            _token: token,
        })
    }
}

/// Turn a validated wire chunk into a replay chunk, checking it fits this run's network.
pub fn chunk_from_wire(
    m: &TransitionChunk,
    n_agents: usize,
    obs_dim: usize,
    msg_dim: usize,
    hidden_len: usize,
) -> Result<Chunk, String> {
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

/// Run the learner until its budget is spent, `Control::Stop` arrives, or `stop` is raised.
pub fn run(cfg: &Config, opts: &NodeOptions, stop: &AtomicBool) -> Result<TrainSummary, Error> {
    let run = RunId::new(cfg.name.clone()).map_err(|e| Error::RunDir {
        path: opts.run_dir.clone(),
        reason: e.to_string(),
    })?;
    let mut core = Core::new(cfg, &opts.run_dir, opts.resume, opts.progress)?;
    let bus = Bus::open(&run, &opts.listen)?;
    let dims = core.learner.dims();
    let (n, d, p, hl) = (
        dims.n_agents,
        dims.obs_dim,
        dims.msg_dim(),
        dims.hidden_len(),
    );
    let mut version = weights_version(&core);
    publish_weights(&bus, &mut core, version)?;
    info!(listen = %opts.listen, run = %run, version, "learner up");

    let mut counters = IngestCounters::default();
    let mut actors: BTreeMap<u32, ActorInfo> = BTreeMap::new();
    let mut live: HashSet<(u32, u64)> = HashSet::new();
    let mut lags: Vec<u64> = Vec::new();
    let mut last_status = Instant::now();
    let mut last_system = Instant::now();
    let weights_every = cfg.cluster.weights_every;
    let mut staged: VecDeque<Sample> = VecDeque::new();
    let mut staged_bytes = 0usize;

    let stop_reason: String = loop {
        if stop.load(Ordering::Relaxed) {
            break "interrupted".to_string();
        }
        if core.budget_spent() {
            break "budget spent".to_string();
        }
        if let Ok(Some(s)) = bus.control_in.try_recv()
            && let Ok(Control::Stop { reason }) = proto::decode::<Control>(&s.payload().to_bytes())
        {
            break format!("stop: {reason}");
        }

        // Presence: actors joining and leaving (token id = "<actor>-<epoch>").
        while let Ok(Some(s)) = bus.alive.try_recv() {
            let Some((Role::Actor, id)) = keys::parse_alive(s.key_expr().as_str()) else {
                continue;
            };
            let Some((a, e)) = id
                .split_once('-')
                .and_then(|(a, e)| Some((a.parse::<u32>().ok()?, e.parse::<u64>().ok()?)))
            else {
                continue;
            };
            match s.kind() {
                SampleKind::Put => {
                    info!(actor = a, epoch = e, "actor joined");
                    live.insert((a, e));
                    actors.entry(a).or_default().epochs.insert(e);
                }
                SampleKind::Delete => {
                    info!(actor = a, epoch = e, "actor left");
                    live.remove(&(a, e));
                }
            }
        }

        // Episode summaries → metrics.
        while let Ok(Some(s)) = bus.episodes.try_recv() {
            match proto::decode::<EpisodeStats>(&s.payload().to_bytes()) {
                Ok(m) => {
                    counters.episodes_received += 1;
                    let rec = EpisodeRecord {
                        team_return: m.team_return,
                        length: m.length as usize,
                        agent_returns: m.agent_returns,
                        success: m.success,
                        captures: m.captures,
                        listened_pairs: m.listened_pairs,
                        alive_pairs: m.alive_pairs,
                        actor: Some(m.actor),
                        intents_missing: m.intents_missing,
                    };
                    let lag = version.saturating_sub(m.policy_version) as f64;
                    core.record_episode(&rec, &[("lag/episode", lag)])?;
                }
                Err(e) => {
                    counters.episode_decode_errors += 1;
                    warn!(key = %s.key_expr(), error = %e, "dropped bad episode stats");
                }
            }
        }

        // Arrivals go to a staging queue at once, so the bus never backs up into the
        // transport while the learner is busy; the staged chunks enter the replay only as fast
        // as the replay ratio allows (the oldest are dropped, and counted, past the bound).
        while let Ok(Some(s)) = bus.transitions.try_recv() {
            stage(&mut staged, &mut staged_bytes, s, &mut counters);
        }
        // Updates owed by the replay ratio come first; otherwise take in data.
        if core.update_due() {
            if core.update_once()?.is_some() && core.st.updates.is_multiple_of(weights_every) {
                version = weights_version(&core);
                publish_weights(&bus, &mut core, version)?;
            }
        } else if let Some(s) = staged.pop_front() {
            staged_bytes -= s.payload().len();
            ingest(
                &s,
                &mut core,
                &mut counters,
                &mut actors,
                &live,
                &mut lags,
                version,
                cfg,
                (n, d, p, hl),
            );
        } else {
            match bus.transitions.recv_timeout(Duration::from_millis(20)) {
                Ok(Some(s)) => stage(&mut staged, &mut staged_bytes, s, &mut counters),
                Ok(None) => counters.waits_for_data += 1,
                Err(e) => {
                    warn!(error = %e, "transitions subscriber closed");
                    break "bus closed".to_string();
                }
            }
        }

        if last_status.elapsed() >= Duration::from_millis(500) {
            last_status = Instant::now();
            let status = status_of(&core, version, &live, &lags, &counters, staged.is_empty());
            if let Ok(bytes) = proto::encode(&status) {
                let _ = bus.status.put(bytes).wait();
            }
            let extra = format!(
                " | actors {} | lag {}/{:.1}/{} | dropped {} | bad {}",
                live.len(),
                status.lag_min,
                status.lag_mean,
                status.lag_max,
                counters.too_old + counters.unknown_epoch + counters.shape_errors,
                counters.decode_errors
            );
            core.maybe_progress(&extra);
        }
        if last_system.elapsed() >= Duration::from_millis(cfg.cluster.system_log_ms) {
            last_system = Instant::now();
            log_system(
                &mut core,
                version,
                &live,
                &mut lags,
                &counters,
                &actors,
                staged.len(),
            )?;
        }
    };

    info!(reason = %stop_reason, updates = core.st.updates, "learner stopping");
    if let Ok(bytes) = proto::encode(&Control::Stop {
        reason: stop_reason.clone(),
    }) {
        let _ = bus.control.put(bytes).wait();
    }
    log_system(
        &mut core,
        version,
        &live,
        &mut lags,
        &counters,
        &actors,
        staged.len(),
    )?;
    let counters_path = opts.run_dir.join("ingest.json");
    let text = serde_json::to_string_pretty(&counters).unwrap_or_default();
    crate::checkpoint::write_atomic(&counters_path, text.as_bytes())?;
    let interrupted = !core.budget_spent();
    let summary = core.finish(interrupted)?;
    let _ = bus.session.close().wait();
    Ok(summary)
}

/// Bound of the staging queue, in payload bytes.
const STAGING_BYTES: usize = 256 << 20;

fn stage(
    staged: &mut VecDeque<Sample>,
    bytes: &mut usize,
    s: Sample,
    counters: &mut IngestCounters,
) {
    *bytes += s.payload().len();
    staged.push_back(s);
    while *bytes > STAGING_BYTES {
        match staged.pop_front() {
            Some(old) => {
                *bytes -= old.payload().len();
                counters.backlog_dropped += 1;
            }
            None => break,
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn ingest(
    s: &Sample,
    core: &mut Core,
    counters: &mut IngestCounters,
    actors: &mut BTreeMap<u32, ActorInfo>,
    live: &HashSet<(u32, u64)>,
    lags: &mut Vec<u64>,
    version: u64,
    cfg: &Config,
    (n, d, p, hl): (usize, usize, usize, usize),
) {
    counters.chunks_received += 1;
    let m = match proto::decode::<TransitionChunk>(&s.payload().to_bytes()) {
        Ok(m) => m,
        Err(e) => {
            counters.decode_errors += 1;
            warn!(key = %s.key_expr(), error = %e, "dropped a bad chunk");
            return;
        }
    };
    if keys::parse_actor_from_transitions(s.key_expr().as_str()) != Some(m.actor) {
        counters.shape_errors += 1;
        warn!(key = %s.key_expr(), actor = m.actor, "chunk published under another actor's key");
        return;
    }
    let known = live.contains(&(m.actor, m.epoch))
        || actors
            .get(&m.actor)
            .is_some_and(|a| a.epochs.contains(&m.epoch));
    if !known {
        counters.unknown_epoch += 1;
        warn!(
            actor = m.actor,
            epoch = m.epoch,
            "dropped a chunk from an unknown actor epoch"
        );
        return;
    }
    let lag = version.saturating_sub(m.policy_version);
    if lag > cfg.cluster.max_policy_lag {
        counters.too_old += 1;
        return;
    }
    let chunk = match chunk_from_wire(&m, n, d, p, hl) {
        Ok(c) => c,
        Err(reason) => {
            counters.shape_errors += 1;
            warn!(actor = m.actor, %reason, "dropped a chunk that does not fit");
            return;
        }
    };
    let info = actors.entry(m.actor).or_default();
    let next = info.next_seq.entry(m.epoch).or_insert(0);
    if m.seq > *next {
        counters.seq_gaps += m.seq - *next;
    }
    *next = m.seq + 1;
    info.env_steps += chunk.len as u64;
    info.chunks += 1;
    lags.push(lag);
    counters.chunks_used += 1;
    let steps = chunk.len as u64;
    // One stream per actor epoch and env row: its chunks arrive in episode order.
    let stream = (u64::from(m.actor) << 48) ^ (m.epoch << 16) ^ u64::from(m.env_slot);
    core.push_chunk(stream, chunk);
    core.add_env_steps(steps);
}

/// The version of the weights after the current update: the update count plus one, with the
/// learner's restart count in the high bits, so versions only grow, also across a resume
/// from an older checkpoint. Policy lag is therefore measured in updates.
fn weights_version(core: &Core) -> u64 {
    (core.st.resumes << 40) + core.st.updates + 1
}

fn publish_weights(bus: &Bus, core: &mut Core, version: u64) -> Result<(), Error> {
    let record = core.learner.policy_bytes()?;
    let w = Weights::new(version, core.st.updates, core.st.env_steps, record);
    let bytes = proto::encode(&w).map_err(|e| Error::Bus {
        what: "encoding weights",
        message: e.to_string(),
    })?;
    if let Ok(mut g) = bus.latest.lock() {
        *g = Some(bytes.clone());
    }
    bus.weights
        .put(bytes)
        .wait()
        .map_err(bus_err("publishing weights"))
}

fn status_of(
    core: &Core,
    version: u64,
    live: &HashSet<(u32, u64)>,
    lags: &[u64],
    c: &IngestCounters,
    nothing_staged: bool,
) -> Status {
    let (lag_min, lag_max) = (
        lags.iter().copied().min().unwrap_or(0),
        lags.iter().copied().max().unwrap_or(0),
    );
    let lag_mean = if lags.is_empty() {
        0.0
    } else {
        lags.iter().sum::<u64>() as f32 / lags.len() as f32
    };
    let wall = core.wall().max(1e-9);
    Status {
        updates: core.st.updates,
        env_steps: core.st.env_steps,
        weights_version: version,
        actors: live.len() as u32,
        lag_min,
        lag_mean,
        lag_max,
        env_steps_per_s: (core.st.env_steps as f64 / wall) as f32,
        updates_per_s: (core.st.updates as f64 / wall) as f32,
        last_return: core.last_return.map(|r| r as f32),
        chunks_dropped: c.too_old + c.unknown_epoch + c.shape_errors,
        decode_errors: c.decode_errors,
        // Owed no update and nothing staged to take in: the next data is wanted now.
        waiting_for_data: !core.update_due() && nothing_staged,
    }
}

fn log_system(
    core: &mut Core,
    version: u64,
    live: &HashSet<(u32, u64)>,
    lags: &mut Vec<u64>,
    c: &IngestCounters,
    actors: &BTreeMap<u32, ActorInfo>,
    staged: usize,
) -> Result<(), Error> {
    let s = status_of(core, version, live, lags, c, staged == 0);
    let mut vals: Vec<(String, f64)> = vec![
        ("system/weights_version".into(), version as f64),
        ("system/actors".into(), f64::from(s.actors)),
        ("lag/min".into(), s.lag_min as f64),
        ("lag/mean".into(), f64::from(s.lag_mean)),
        ("lag/max".into(), s.lag_max as f64),
        ("system/chunks_received".into(), c.chunks_received as f64),
        ("system/chunks_used".into(), c.chunks_used as f64),
        ("system/decode_errors".into(), c.decode_errors as f64),
        ("system/shape_errors".into(), c.shape_errors as f64),
        ("system/unknown_epoch".into(), c.unknown_epoch as f64),
        ("system/too_old".into(), c.too_old as f64),
        ("system/seq_gaps".into(), c.seq_gaps as f64),
        ("system/waits_for_data".into(), c.waits_for_data as f64),
        (
            "system/episode_decode_errors".into(),
            c.episode_decode_errors as f64,
        ),
        ("system/backlog_dropped".into(), c.backlog_dropped as f64),
        ("system/staged_chunks".into(), staged as f64),
    ];
    for (a, info) in actors {
        vals.push((format!("system/actor_{a}_env_steps"), info.env_steps as f64));
        vals.push((format!("system/actor_{a}_chunks"), info.chunks as f64));
    }
    let refs: Vec<(&str, f64)> = vals.iter().map(|(k, v)| (k.as_str(), *v)).collect();
    core.log_system(&refs)?;
    lags.clear();
    Ok(())
}
