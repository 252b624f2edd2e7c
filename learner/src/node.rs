//! The learner process: a Zenoh router that ingests actors' chunks and episode summaries,
//! holds the replay ratio, trains, and publishes versioned weights (also served on a
//! queryable for joining actors), until the budget is spent or it is told to stop.
//!
//! Bad input never stops it: an undecodable or ill-shaped chunk, one from an unknown actor
//! epoch or one older than `max_policy_lag` updates is counted and dropped.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bus::wire::{ChunkShape, chunk_from_wire};
use bus::{Encoded, Frame, LatestServer, Presence, Qos, Queue, Receiver, Sender, Session, Token};
use comix::config::{Algo, Config};
use proto::bus::SessionSettings;
use proto::{
    Control, EpisodeBatch, EpisodeStats, GroupedChunk, Message, Role, RunId, Status,
    TransitionChunk, Weights, keys,
};
use serde::Serialize;
use tracing::{info, warn};

use crate::Error;
use crate::atoc_core::AtocCore;
use crate::core::{Core, TrainSummary};
use crate::ic3net_node::Ic3Core;
use crate::record::EpisodeRecord;

/// What the learner process trains: CoMix's [`Core`] (replay, QMIX updates) or the IC3Net
/// baseline's on-policy [`Ic3Core`]. The process around it — bus, presence, intake checks,
/// weights, status, stop — is the same ([`LearnerNode`]).
pub(crate) trait Trainer: Sized {
    /// The training data an actor sends on its transitions topic.
    type Data: Message + Sent;
    /// `(updates, env_steps, resumes)`.
    fn counters(&self) -> (u64, u64, u64);
    /// Seconds of training so far.
    fn wall(&self) -> f64;
    /// The last episode's team return.
    fn last_return(&self) -> Option<f64>;
    /// `train.env_steps` reached.
    fn budget_spent(&self) -> bool;
    /// An update is owed now.
    fn update_due(&self) -> bool;
    /// One update; `true` when new weights are to be published now.
    fn update_once(&mut self) -> Result<bool, Error>;
    /// Take in one admitted message acted `lag` versions ago; `Err` (shape) drops it.
    fn take(&mut self, m: &Self::Data, lag: u64) -> Result<(), String>;
    /// The policy lag past which data is dropped as too old.
    fn max_lag(&self) -> u64;
    /// Log a finished episode (and evaluate on the schedule).
    fn record_episode(&mut self, ep: &EpisodeRecord, extra: &[(&str, f64)]) -> Result<(), Error>;
    /// The acting weights' record for the actors.
    fn acting_bytes(&self) -> Result<Vec<u8>, Error>;
    /// A `system` metrics record.
    fn log_system(&mut self, values: &[(&str, f64)]) -> Result<(), Error>;
    /// The progress line on its period.
    fn maybe_progress(&mut self, extra: &str);
    /// Final checkpoint, evaluation and summary.
    fn finish(self, interrupted: bool) -> Result<TrainSummary, Error>;
}

/// Where a message of an actor's training data comes from (the intake's checks).
pub(crate) trait Sent {
    /// Actor number, epoch, sequence number, weights version acted with.
    fn sent(&self) -> (u32, u64, u64, u64);
    /// Env steps it carries.
    fn env_steps(&self) -> u64;
}

impl Sent for TransitionChunk {
    fn sent(&self) -> (u32, u64, u64, u64) {
        (self.actor, self.epoch, self.seq, self.policy_version)
    }
    fn env_steps(&self) -> u64 {
        u64::from(self.len)
    }
}

impl Sent for GroupedChunk {
    fn sent(&self) -> (u32, u64, u64, u64) {
        (self.actor, self.epoch, self.seq, self.policy_version)
    }
    fn env_steps(&self) -> u64 {
        u64::from(self.len)
    }
}

impl Sent for EpisodeBatch {
    fn sent(&self) -> (u32, u64, u64, u64) {
        (self.actor, self.epoch, self.seq, self.policy_version)
    }
    fn env_steps(&self) -> u64 {
        self.env_steps
    }
}

/// CoMix's learner in the process: chunks into the replay at the replay ratio.
struct ComixTrainer {
    core: Core,
    shape: ChunkShape,
}

impl Trainer for ComixTrainer {
    type Data = TransitionChunk;

    fn counters(&self) -> (u64, u64, u64) {
        let st = &self.core.st;
        (st.updates, st.env_steps, st.resumes)
    }
    fn wall(&self) -> f64 {
        self.core.wall()
    }
    fn last_return(&self) -> Option<f64> {
        self.core.rec.last_return
    }
    fn budget_spent(&self) -> bool {
        self.core.budget_spent()
    }
    fn update_due(&self) -> bool {
        self.core.update_due()
    }
    fn update_once(&mut self) -> Result<bool, Error> {
        let every = self.core.cfg.cluster.weights_every;
        Ok(self.core.update_once()?.is_some() && self.core.st.updates.is_multiple_of(every))
    }
    fn take(&mut self, m: &TransitionChunk, _lag: u64) -> Result<(), String> {
        let chunk = chunk_from_wire(m, self.shape)?;
        let steps = chunk.len as u64;
        // One stream per actor epoch and env row: its chunks arrive in episode order.
        let stream = (u64::from(m.actor) << 48) ^ (m.epoch << 16) ^ u64::from(m.env_slot);
        self.core.push_chunk(stream, chunk);
        self.core.add_env_steps(steps);
        Ok(())
    }
    fn max_lag(&self) -> u64 {
        self.core.cfg.cluster.max_policy_lag
    }
    fn record_episode(&mut self, ep: &EpisodeRecord, extra: &[(&str, f64)]) -> Result<(), Error> {
        self.core.record_episode(ep, extra)
    }
    fn acting_bytes(&self) -> Result<Vec<u8>, Error> {
        Ok(self.core.learner.acting_bytes()?)
    }
    fn log_system(&mut self, values: &[(&str, f64)]) -> Result<(), Error> {
        self.core.log_system(values)
    }
    fn maybe_progress(&mut self, extra: &str) {
        self.core.maybe_progress(extra);
    }
    fn finish(self, interrupted: bool) -> Result<TrainSummary, Error> {
        self.core.finish(interrupted)
    }
}

/// How the learner process runs.
#[derive(Clone, Debug)]
pub struct NodeOptions {
    /// The run directory, `runs/<name>`.
    pub run_dir: PathBuf,
    /// Listen endpoint, e.g. `tcp/0.0.0.0:7447`.
    pub listen: String,
    /// Continue from the checkpoint in `run_dir`.
    pub resume: bool,
    /// Print a progress line to stderr.
    pub progress: bool,
    /// TLS, the user dictionary and the ACL the router enforces (`bus::Secrets::learner`);
    /// `Security::open()` on a loopback bus without secrets.
    pub security: proto::security::Security,
}

/// Counters of the ingest path (all also written as `system` metrics).
#[derive(Clone, Debug, Default, Serialize, PartialEq, Eq)]
pub struct IngestCounters {
    /// Transition frames taken from the staging queue and checked, whatever the outcome.
    pub chunks_received: u64,
    /// Chunks admitted into the replay.
    pub chunks_used: u64,
    /// Frames that did not decode as a `TransitionChunk`.
    pub decode_errors: u64,
    /// Chunks that do not fit the run's shapes, or came under another actor's key.
    pub shape_errors: u64,
    /// Chunks from an actor epoch never seen on presence.
    pub unknown_epoch: u64,
    /// Chunks more than `cluster.max_policy_lag` updates behind the published weights.
    pub too_old: u64,
    /// Sequence numbers skipped between admitted chunks of one actor epoch: chunks lost on the
    /// way, and also those dropped here before admission (backlog, lag, shape).
    pub seq_gaps: u64,
    /// Episode summaries (`EpisodeStats`) received.
    pub episodes_received: u64,
    /// Episode frames that did not decode (the episodes receiver's count).
    pub episode_decode_errors: u64,
    /// Times the update loop waited for data (the ratio was owed no update).
    pub waits_for_data: u64,
    /// Chunks dropped unread because the staging queue was over its bound (oldest first).
    pub backlog_dropped: u64,
    /// Chunks (or episodes) acted with a weights version this learner has not published: a
    /// forgery or another run's data, dropped (a lag cannot be negative).
    pub future_version: u64,
    /// Episode summaries from an actor epoch never seen on presence, or under another actor's
    /// key: dropped.
    pub episodes_unknown: u64,
    /// Times an actor number joined with a new epoch while another epoch of it was still up:
    /// a restart seen before the old token expired, or a second process with the same `--id`.
    pub epochs_superseded: u64,
    /// Chunks and episodes from an actor epoch that a newer epoch of the same actor number
    /// replaced while both were up: dropped (one process per actor number feeds the replay).
    pub superseded: u64,
    /// Transition frames the subscription dropped because the learner had not read the
    /// earlier ones yet (a flood, or a learner far behind): dropped, never queued without end.
    pub arrivals_dropped: u64,
    /// Episode frames dropped the same way.
    pub episode_arrivals_dropped: u64,
    /// Control messages naming another learner (a replayed or forged stop): ignored.
    pub control_foreign: u64,
}

/// Per-actor bookkeeping.
#[derive(Clone, Debug, Default)]
struct ActorInfo {
    epochs: HashSet<u64>,
    /// Epochs that were still up when a newer epoch of this actor number joined: they feed
    /// nothing from then on.
    replaced: HashSet<u64>,
    next_seq: HashMap<u64, u64>,
    env_steps: u64,
    chunks: u64,
}

/// The learner's topics on the bus; `M` is the kind of training data actors send.
struct Links<M: Message> {
    session: Session,
    transitions: Receiver<M>,
    episodes: Receiver<EpisodeStats>,
    presence: Presence,
    control_in: Receiver<Control>,
    weights: Sender<Weights>,
    control: Sender<Control>,
    status: Sender<Status>,
    latest: LatestServer<Weights>,
    /// This learner's epoch: its liveliness id, and the `learner` of its weights and control.
    epoch: u64,
    _token: Token,
}

/// Bounds of the learner's subscriptions, in frames: past them, arrivals are dropped and
/// counted ([`Queue::Dropping`]), so a flood never holds up the router's transport. Pacing keeps
/// honest actors far below them (a few chunks per env row and weights version).
const TRANSITIONS_QUEUE: usize = 4096;
const EPISODES_QUEUE: usize = 4096;

impl<M: Message> Links<M> {
    fn open(
        run: &RunId,
        listen: &str,
        security: &proto::security::Security,
    ) -> Result<Self, Error> {
        let settings = SessionSettings::learner(listen).with_security(security.clone());
        let session = Session::open(&settings)?;
        let epoch = keys::fresh_epoch(0);
        Ok(Self {
            transitions: session.receiver(
                keys::transitions_all(run),
                Queue::Dropping(TRANSITIONS_QUEUE),
            )?,
            episodes: session.receiver(keys::episodes_all(run), Queue::Dropping(EPISODES_QUEUE))?,
            presence: session.presence(keys::alive_all(run), 1024)?,
            control_in: session.receiver(keys::control(run), Queue::Dropping(64))?,
            weights: session.sender(keys::weights(run), Qos::RELIABLE)?,
            control: session.sender(keys::control(run), Qos::RELIABLE)?,
            status: session.sender(keys::status(run), Qos::DROPPABLE)?,
            latest: session.serve_latest(keys::weights_latest(run))?,
            _token: session.announce(keys::alive(run, Role::Learner, epoch)?)?,
            epoch,
            session,
        })
    }
}

/// Bound of the staging queue, in payload bytes.
const STAGING_BYTES: usize = 256 << 20;

/// The ingest path: arrivals staged at once, then checked one by one (known actor epoch, the
/// actor's own key, policy lag, shape, sequence) before they enter the replay.
struct Intake {
    max_policy_lag: u64,
    counters: IngestCounters,
    actors: BTreeMap<u32, ActorInfo>,
    /// Actor epochs whose liveliness token is up.
    live: HashSet<(u32, u64)>,
    /// Policy lags of the chunks taken in since the last system record.
    lags: Vec<u64>,
    staged: VecDeque<Frame>,
    staged_bytes: usize,
}

impl Intake {
    fn new(max_policy_lag: u64) -> Self {
        Self {
            max_policy_lag,
            counters: IngestCounters::default(),
            actors: BTreeMap::new(),
            live: HashSet::new(),
            lags: Vec::new(),
            staged: VecDeque::new(),
            staged_bytes: 0,
        }
    }

    /// Queue a frame; past the bound the oldest are dropped (and counted).
    fn stage(&mut self, frame: Frame) {
        self.staged_bytes += frame.len();
        self.staged.push_back(frame);
        while self.staged_bytes > STAGING_BYTES {
            match self.staged.pop_front() {
                Some(old) => {
                    self.staged_bytes -= old.len();
                    self.counters.backlog_dropped += 1;
                }
                None => break,
            }
        }
    }

    fn unstage(&mut self) -> Option<Frame> {
        let frame = self.staged.pop_front()?;
        self.staged_bytes -= frame.len();
        Some(frame)
    }

    /// An actor epoch joined or left (token id `<actor>-<epoch>`).
    fn presence(&mut self, actor: u32, epoch: u64, joined: bool) {
        if joined {
            info!(actor, epoch, "actor joined");
            let others: Vec<u64> = self
                .live
                .iter()
                .filter(|&&(a, e)| a == actor && e != epoch)
                .map(|&(_, e)| e)
                .collect();
            if !others.is_empty() {
                self.counters.epochs_superseded += 1;
                warn!(
                    actor,
                    epoch,
                    up = ?others,
                    "actor joined again while an earlier epoch of it is still up: a restart \
                     (the old token not expired yet) or a second process with the same --id; \
                     only the newest epoch feeds the replay"
                );
            }
            self.live.insert((actor, epoch));
            let info = self.actors.entry(actor).or_default();
            info.epochs.insert(epoch);
            info.replaced.extend(others);
        } else {
            info!(actor, epoch, "actor left");
            self.live.remove(&(actor, epoch));
        }
    }

    /// Whether `(actor, epoch)` was ever seen on presence (live now, or earlier).
    fn known(&self, actor: u32, epoch: u64) -> bool {
        self.live.contains(&(actor, epoch))
            || self
                .actors
                .get(&actor)
                .is_some_and(|a| a.epochs.contains(&epoch))
    }

    /// Whether a newer epoch of `actor` joined while `epoch` was still up: one process per
    /// actor number feeds the run (the newest), whatever else holds its credentials or `--id`.
    /// An actor that rejoins drops its old token first, so its late chunks still count.
    fn superseded(&self, actor: u32, epoch: u64) -> bool {
        self.actors
            .get(&actor)
            .is_some_and(|a| a.replaced.contains(&epoch))
    }

    /// Actor numbers with an epoch up (what the pacing share divides by).
    fn live_actors(&self) -> usize {
        let ids: HashSet<u32> = self.live.iter().map(|&(a, _)| a).collect();
        ids.len()
    }

    /// Count a dropped chunk or episode of a superseded epoch (logged at powers of two).
    fn drop_superseded(&mut self, actor: u32, epoch: u64) {
        self.counters.superseded += 1;
        if self.counters.superseded.is_power_of_two() {
            warn!(
                actor,
                epoch,
                count = self.counters.superseded,
                "dropped data of an actor epoch replaced by a newer one"
            );
        }
    }

    /// Check one staged message against the run at weights `version` and hand it to
    /// `trainer`; dropped (counted and logged) when it fails a check.
    fn admit<T: Trainer>(
        &mut self,
        frame: &Frame,
        rx: &mut Receiver<T::Data>,
        version: u64,
        trainer: &mut T,
    ) {
        self.counters.chunks_received += 1;
        let Some(m) = rx.decode(frame) else {
            self.counters.decode_errors += 1;
            return;
        };
        let (actor, epoch, seq, policy_version) = m.sent();
        let known = self.known(actor, epoch);
        let c = &mut self.counters;
        if keys::parse_actor_from_transitions(frame.key()) != Some(actor) {
            c.shape_errors += 1;
            if c.shape_errors.is_power_of_two() {
                warn!(key = %frame.key(), actor, count = c.shape_errors,
                    "{} published under another actor's key", T::Data::NAME);
            }
            return;
        }
        if !known {
            c.unknown_epoch += 1;
            if c.unknown_epoch.is_power_of_two() {
                warn!(
                    actor,
                    epoch,
                    count = c.unknown_epoch,
                    "dropped a {} from an unknown actor epoch",
                    T::Data::NAME
                );
            }
            return;
        }
        if self.superseded(actor, epoch) {
            self.drop_superseded(actor, epoch);
            return;
        }
        let c = &mut self.counters;
        if policy_version > version {
            c.future_version += 1;
            if c.future_version.is_power_of_two() {
                warn!(
                    actor,
                    policy_version,
                    version,
                    count = c.future_version,
                    "dropped a {} acted with weights not published yet",
                    T::Data::NAME
                );
            }
            return;
        }
        let lag = version - policy_version;
        if lag > self.max_policy_lag {
            c.too_old += 1;
            return;
        }
        if let Err(reason) = trainer.take(&m, lag) {
            c.shape_errors += 1;
            if c.shape_errors.is_power_of_two() {
                warn!(actor, %reason, count = c.shape_errors,
                    "dropped a {} that does not fit", T::Data::NAME);
            }
            return;
        }
        let (steps, chunks) = (m.env_steps(), 1);
        let info = self.actors.entry(actor).or_default();
        let next = info.next_seq.entry(epoch).or_insert(0);
        if seq > *next {
            c.seq_gaps += seq - *next;
        }
        *next = seq + 1;
        info.env_steps += steps;
        info.chunks += chunks;
        self.lags.push(lag);
        c.chunks_used += 1;
    }

    /// `(min, mean, max)` of the lags since the last system record.
    fn lag_stats(&self) -> (u64, f32, u64) {
        let min = self.lags.iter().copied().min().unwrap_or(0);
        let max = self.lags.iter().copied().max().unwrap_or(0);
        let mean = if self.lags.is_empty() {
            0.0
        } else {
            self.lags.iter().sum::<u64>() as f32 / self.lags.len() as f32
        };
        (min, mean, max)
    }

    /// Chunks dropped by a check or, unread, by the staging bound (not the decode errors).
    fn dropped(&self) -> u64 {
        let c = &self.counters;
        c.too_old
            + c.unknown_epoch
            + c.shape_errors
            + c.backlog_dropped
            + c.superseded
            + c.arrivals_dropped
    }
}

/// The learner process: its [`Trainer`] (CoMix's replay and updates, or a baseline's),
/// bus links and intake.
struct LearnerNode<'a, T: Trainer> {
    cfg: &'a Config,
    opts: &'a NodeOptions,
    core: T,
    links: Links<T::Data>,
    intake: Intake,
    /// Version of the weights last published.
    version: u64,
    last_status: Instant,
    last_system: Instant,
}

/// Run the learner until its budget is spent, `Control::Stop` arrives, or `stop` is raised:
/// CoMix, or the IC3Net baseline (`agent.algo`); ATOC trains in one process only so far.
pub fn run(cfg: &Config, opts: &NodeOptions, stop: &AtomicBool) -> Result<TrainSummary, Error> {
    match cfg.agent.algo {
        Algo::Comix => {
            let core = Core::new(cfg, &opts.run_dir, opts.resume, opts.progress)?;
            let dims = core.learner.dims();
            let shape = ChunkShape {
                n_agents: dims.n_agents,
                obs_dim: dims.obs_dim,
                msg_dim: dims.msg_dim(),
                hidden_len: dims.hidden_len(),
            };
            serve(cfg, opts, stop, ComixTrainer { core, shape })
        }
        Algo::Ic3net => {
            let core = Ic3Core::new(cfg, &opts.run_dir, opts.resume, opts.progress)?;
            serve(cfg, opts, stop, core)
        }
        Algo::Atoc => {
            let core = AtocCore::new(cfg, &opts.run_dir, opts.resume, opts.progress)?;
            serve(cfg, opts, stop, core)
        }
    }
}

fn serve<T: Trainer>(
    cfg: &Config,
    opts: &NodeOptions,
    stop: &AtomicBool,
    trainer: T,
) -> Result<TrainSummary, Error> {
    let mut node = LearnerNode::start(cfg, opts, trainer)?;
    let reason = loop {
        if stop.load(Ordering::Relaxed) {
            break "interrupted".to_string();
        }
        if node.core.budget_spent() {
            break "budget spent".to_string();
        }
        if let Some(reason) = node.poll_control() {
            break reason;
        }
        node.poll_presence();
        node.take_episodes()?;
        node.stage_arrivals();
        if let Some(reason) = node.work()? {
            break reason;
        }
        node.report()?;
    };
    node.finish(reason)
}

impl<'a, T: Trainer> LearnerNode<'a, T> {
    /// Join the bus as the run's router and publish the first weights.
    fn start(cfg: &'a Config, opts: &'a NodeOptions, core: T) -> Result<Self, Error> {
        let run = RunId::new(cfg.name.clone()).map_err(|e| Error::RunDir {
            path: opts.run_dir.clone(),
            reason: e.to_string(),
        })?;
        let links = Links::open(&run, &opts.listen, &opts.security)?;
        let mut node = Self {
            cfg,
            opts,
            version: weights_version(core.counters()),
            intake: Intake::new(core.max_lag()),
            core,
            links,
            last_status: Instant::now(),
            last_system: Instant::now(),
        };
        node.publish_weights()?;
        info!(listen = %opts.listen, run = %run, version = node.version, "learner up");
        Ok(node)
    }

    /// A `Control::Stop` naming this learner, if one came (one message per turn of the loop;
    /// a stop of another learner, replayed or forged, is counted and ignored).
    fn poll_control(&mut self) -> Option<String> {
        let msg = self.links.control_in.try_next()?.msg;
        if msg.learner() != self.links.epoch {
            let c = &mut self.intake.counters;
            c.control_foreign += 1;
            if c.control_foreign.is_power_of_two() {
                warn!(
                    learner = msg.learner(),
                    count = c.control_foreign,
                    "ignored a control message of another learner"
                );
            }
            return None;
        }
        match msg {
            Control::Stop { reason, .. } => Some(format!("stop: {reason}")),
            _ => None,
        }
    }

    /// Presence: actors joining and leaving.
    fn poll_presence(&mut self) {
        while let Some(ev) = self.links.presence.try_next() {
            if let Some((actor, epoch)) = ev.actor_epoch() {
                self.intake.presence(actor, epoch, ev.joined);
            }
        }
    }

    /// Episode summaries → metrics.
    fn take_episodes(&mut self) -> Result<(), Error> {
        while let Some(d) = self.links.episodes.try_next() {
            let m = d.msg;
            self.intake.counters.episodes_received += 1;
            // Like chunks: from a known actor epoch, under that actor's own key (a stranger's
            // episodes would trigger evaluations and fill the metrics).
            let own_key = keys::parse_actor_from_episodes(&d.key) == Some(m.actor);
            if own_key && self.intake.superseded(m.actor, m.epoch) {
                self.intake.drop_superseded(m.actor, m.epoch);
                continue;
            }
            if !own_key || !self.intake.known(m.actor, m.epoch) {
                self.intake.counters.episodes_unknown += 1;
                if self.intake.counters.episodes_unknown.is_power_of_two() {
                    warn!(
                        key = %d.key,
                        actor = m.actor,
                        epoch = m.epoch,
                        count = self.intake.counters.episodes_unknown,
                        "dropped an episode from an unknown actor epoch or another actor's key"
                    );
                }
                continue;
            }
            if m.policy_version > self.version {
                // Not acted with anything this learner published: not this run's episode.
                self.intake.counters.future_version += 1;
                continue;
            }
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
                intents_late: m.intents_late,
            };
            let lag = (self.version - m.policy_version) as f64;
            self.core.record_episode(&rec, &[("lag/episode", lag)])?;
        }
        self.intake.counters.episode_decode_errors = self.links.episodes.decode_errors();
        self.intake.counters.episode_arrivals_dropped = self.links.episodes.dropped();
        Ok(())
    }

    /// Arrivals go to the staging queue at once, so the bus never backs up into the
    /// transport while the learner is busy; they enter the replay only as fast as the replay
    /// ratio allows.
    fn stage_arrivals(&mut self) {
        while let Some(frame) = self.links.transitions.try_frame() {
            self.intake.stage(frame);
        }
        self.intake.counters.arrivals_dropped = self.links.transitions.dropped();
    }

    /// Updates owed (by the replay ratio, or a full on-policy batch) come first; otherwise
    /// take in one staged message, or wait briefly for one. `Some(reason)` when the bus closed.
    fn work(&mut self) -> Result<Option<String>, Error> {
        if self.core.update_due() {
            if self.core.update_once()? {
                self.version = weights_version(self.core.counters());
                self.publish_weights()?;
            }
        } else if let Some(frame) = self.intake.unstage() {
            self.intake.admit(
                &frame,
                &mut self.links.transitions,
                self.version,
                &mut self.core,
            );
        } else {
            match self
                .links
                .transitions
                .frame_timeout(Duration::from_millis(20))
            {
                Ok(Some(frame)) => self.intake.stage(frame),
                Ok(None) => self.intake.counters.waits_for_data += 1,
                Err(e) => {
                    warn!(error = %e, "transitions subscriber closed");
                    return Ok(Some("bus closed".to_string()));
                }
            }
        }
        Ok(None)
    }

    /// The status for actors and the launcher every 500 ms, a `system` record on its period.
    fn report(&mut self) -> Result<(), Error> {
        if self.last_status.elapsed() >= Duration::from_millis(500) {
            self.last_status = Instant::now();
            let status = self.status();
            if let Err(e) = self.links.status.put(&status) {
                warn!(error = %e, "could not publish the status");
            }
            let extra = format!(
                " | actors {} | lag {}/{:.1}/{} | dropped {} | bad {}",
                self.intake.live_actors(),
                status.lag_min,
                status.lag_mean,
                status.lag_max,
                self.intake.dropped(),
                self.intake.counters.decode_errors
            );
            self.core.maybe_progress(&extra);
        }
        if self.last_system.elapsed() >= Duration::from_millis(self.cfg.cluster.system_log_ms) {
            self.last_system = Instant::now();
            self.log_system()?;
        }
        Ok(())
    }

    /// Encode the acting policy once; publish it and serve it to joining actors.
    fn publish_weights(&mut self) -> Result<(), Error> {
        let record = self.core.acting_bytes()?;
        let (updates, env_steps, _) = self.core.counters();
        let w = Weights::new(self.version, updates, env_steps, record).by(self.links.epoch);
        let frame = Encoded::new(&w)?;
        self.links.latest.set(&frame);
        Ok(self.links.weights.put_encoded(&frame)?)
    }

    fn status(&self) -> Status {
        let (lag_min, lag_mean, lag_max) = self.intake.lag_stats();
        let core = &self.core;
        let wall = core.wall().max(1e-9);
        let (updates, env_steps, _) = core.counters();
        Status {
            updates,
            env_steps,
            weights_version: self.version,
            actors: self.intake.live_actors() as u32,
            lag_min,
            lag_mean,
            lag_max,
            env_steps_per_s: (env_steps as f64 / wall) as f32,
            updates_per_s: (updates as f64 / wall) as f32,
            last_return: core.last_return().map(|r| r as f32),
            chunks_dropped: self.intake.dropped(),
            decode_errors: self.intake.counters.decode_errors,
            // Owed no update and nothing staged to take in: the next data is wanted now.
            waiting_for_data: !core.update_due() && self.intake.staged.is_empty(),
        }
    }

    fn log_system(&mut self) -> Result<(), Error> {
        let s = self.status();
        let c = &self.intake.counters;
        let mut vals: Vec<(String, f64)> = vec![
            ("system/weights_version".into(), self.version as f64),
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
            ("system/superseded".into(), c.superseded as f64),
            ("system/arrivals_dropped".into(), c.arrivals_dropped as f64),
            (
                "system/episode_arrivals_dropped".into(),
                c.episode_arrivals_dropped as f64,
            ),
            ("system/control_foreign".into(), c.control_foreign as f64),
            (
                "system/staged_chunks".into(),
                self.intake.staged.len() as f64,
            ),
        ];
        for (a, info) in &self.intake.actors {
            vals.push((format!("system/actor_{a}_env_steps"), info.env_steps as f64));
            vals.push((format!("system/actor_{a}_chunks"), info.chunks as f64));
        }
        let refs: Vec<(&str, f64)> = vals.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        self.core.log_system(&refs)?;
        self.intake.lags.clear();
        Ok(())
    }

    /// Tell every process to stop, write the last records and the ingest counters, evaluate
    /// and leave the bus.
    fn finish(mut self, reason: String) -> Result<TrainSummary, Error> {
        info!(reason = %reason, updates = self.core.counters().0, "learner stopping");
        let stop = Control::Stop {
            learner: self.links.epoch,
            reason,
        };
        if let Err(e) = self.links.control.put(&stop) {
            warn!(error = %e, "could not tell the actors to stop");
        }
        self.log_system()?;
        let counters_path = self.opts.run_dir.join("ingest.json");
        let text = serde_json::to_string_pretty(&self.intake.counters).unwrap_or_default();
        crate::checkpoint::write_atomic(&counters_path, text.as_bytes())?;
        let interrupted = !self.core.budget_spent();
        let summary = self.core.finish(interrupted)?;
        self.links.session.close();
        Ok(summary)
    }
}

/// The version of the weights after the current update: the update count plus one, with the
/// learner's restart count in the high bits, so versions only grow, also across a resume
/// from an older checkpoint. Policy lag is therefore measured in updates.
fn weights_version((updates, _, resumes): (u64, u64, u64)) -> u64 {
    (resumes << 40) + updates + 1
}

#[cfg(test)]
mod tests {
    use super::*;

    fn intake() -> Intake {
        Intake::new(10)
    }

    #[test]
    fn a_newer_epoch_of_an_actor_number_replaces_the_one_still_up() {
        let mut i = intake();
        i.presence(0, 11, true);
        i.presence(1, 20, true);
        assert!(!i.superseded(0, 11) && !i.superseded(1, 20));
        // A second process as actor 0 (or a restart seen before the old token expired).
        i.presence(0, 12, true);
        assert_eq!(i.counters.epochs_superseded, 1);
        assert!(i.superseded(0, 11), "the older epoch feeds nothing now");
        assert!(!i.superseded(0, 12));
        assert_eq!(i.live_actors(), 2, "two actor numbers, not three processes");
        // The old token goes, then the new one: the replaced epoch stays out, the newer one's
        // late chunks still count.
        i.presence(0, 11, false);
        i.presence(0, 12, false);
        assert!(i.superseded(0, 11));
        assert!(!i.superseded(0, 12) && i.known(0, 12));
        assert_eq!(i.live_actors(), 1);
        // A rejoin drops its token first: it replaces nothing, and the old epoch's chunks still
        // on the way are taken.
        i.presence(1, 20, false);
        i.presence(1, 21, true);
        assert_eq!(i.counters.epochs_superseded, 1);
        assert!(!i.superseded(1, 20) && !i.superseded(1, 21));
    }
}
