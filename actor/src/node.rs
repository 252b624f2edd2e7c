//! The actor process loop: join the bus, wait for the learner's weights, then step the envs
//! with agents that hear each other only through the bus, streaming chunks and episode
//! summaries to the learner, until `Control::Stop` or Ctrl-C.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bus::topic::Next;
use bus::wire::{Origin, batch_to_wire, chunk_to_wire, episode_stats, grouped_to_wire};
use bus::{Presence, PresenceEvent, Qos, Queue, Receiver, Sender, Session, Token};
use comix::config::{Algo, Config};
use comix::explore::ActionSelection;
use comix::model::Policy;
use comix::runner::{Runner, StepReport, heard_over_bus};
use proto::bus::SessionSettings;
use proto::{
    Control, EpisodeBatch, EpisodeStats, GroupedChunk, Role, RunId, Status, TransitionChunk,
    Weights, keys,
};
use tracing::{info, warn};

use crate::Error;
use crate::agent::{Agent, Inbox, InboxCounters, StepId};
use crate::atoc::{AtocReport, AtocSide};
use crate::ic3net::{Ic3Report, Ic3Side};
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
    /// The credentials (and TLS files) this actor presents (`bus::Secrets::client`);
    /// `Security::open()` on a bus without secrets.
    pub security: proto::security::Security,
}

/// What an actor did, returned when it stops.
#[derive(Clone, Debug, Default)]
pub struct ActorSummary {
    /// Env steps taken, summed over the hosted env instances.
    pub env_steps: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Transition chunks published to the learner.
    pub chunks_sent: u64,
    /// Epochs used: 1 for the join plus one per rejoin.
    pub epochs: u64,
    /// Version of the weights acting when it stopped.
    pub weights_version: u64,
    /// Weights broadcasts hot-swapped in between steps (the weights fetched at a join not
    /// counted).
    pub weights_applied: u64,
    /// Weights broadcasts that failed to decode or did not fit the network (the current weights
    /// kept).
    pub weights_rejected: u64,
    /// Weights broadcasts of another learner than the one joined (a record of an earlier
    /// learner replayed, or a learner replaced before its presence said so): not applied.
    pub weights_foreign: u64,
    /// Control messages that failed to decode.
    pub control_decode_errors: u64,
    /// Control messages of another learner than the one joined: ignored.
    pub control_foreign: u64,
    /// Times this actor had sent its share of a weights version and waited (see [`Pacer`]).
    pub pace_waits: u64,
    /// Of those, waits that ran out (`cluster.pace_wait_ms`) before newer weights came.
    pub pace_timeouts: u64,
    /// Seconds spent in those waits.
    pub pace_wait_s: f64,
    /// Status messages from the learner that failed to decode.
    pub status_decode_errors: u64,
    /// The A2A exchange's counters when it stopped.
    pub inbox: InboxCounters,
    /// Why it stopped, e.g. `stop: <reason>` (a `Control::Stop`), `interrupted` or
    /// `learner did not come back`.
    pub stop_reason: String,
    /// No learner answered within `join_timeout`, at the start or after losing it (a failure,
    /// not a stop).
    pub lost_learner: bool,
}

/// How far a weights broadcast's version may run ahead of the applied one: the learner
/// publishes one version at a time, so a jump past this is not its broadcast.
pub const MAX_VERSION_STEP: u64 = 1 << 20;

/// Whether a broadcast of version `offered` may follow the applied `current`.
pub fn believable_step(current: u64, offered: u64) -> bool {
    offered > current && offered - current <= MAX_VERSION_STEP
}

/// A fresh epoch id: differs between restarts of the same actor number.
fn new_epoch(id: u32) -> u64 {
    keys::fresh_epoch(u64::from(id))
}

/// How long a joining actor waits for another process up as its actor number to go before it
/// refuses to start: a killed predecessor's token lasts until the router's lease on its session
/// runs out (`transport/link/tx/lease`, 2 s; `proto::bus`).
const CLAIM_WAIT: Duration = Duration::from_secs(10);

/// How long a joining actor asks again when the learner's answer to who is up comes back
/// incomplete (`Links::claim`) before it refuses to start.
const CLAIM_CONFIRM: Duration = Duration::from_secs(30);

/// How often at most a broadcast of another learner makes the actor ask the queryable which
/// learner serves the run now.
const FOREIGN_CHECK: Duration = Duration::from_secs(5);

/// The actor's topics on the bus (the A2A ones belong to its [`Agent`]s and [`Inbox`]).
struct Links {
    session: Session,
    run: RunId,
    id: u32,
    transitions: Sender<TransitionChunk>,
    /// The IC3Net baseline's batches, on the same topic (an actor's training data).
    batches: Sender<EpisodeBatch>,
    /// The ATOC baseline's chunks, on the same topic.
    grouped: Sender<GroupedChunk>,
    episodes: Sender<EpisodeStats>,
    weights: Receiver<Weights>,
    control: Receiver<Control>,
    presence: Presence,
    /// The learner's status (actors alive, waiting for data); only the latest matter.
    status: Receiver<Status>,
    token: Option<Token>,
}

impl Links {
    /// Connect to the learner: retrying forever, or for `join_timeout` when given (then a
    /// learner that never listens is `Ok(None)`, as one that never answers).
    fn open(
        run: &RunId,
        id: u32,
        learner: &str,
        join_timeout: Option<Duration>,
        security: &proto::security::Security,
    ) -> Result<Option<Self>, Error> {
        let settings = SessionSettings::member(learner).with_security(security.clone());
        let session = match join_timeout {
            None => Session::open(&settings)?,
            Some(t) => match Session::open_bounded(&settings, t) {
                Ok(s) => s,
                Err(e) => {
                    warn!(actor = id, %learner, error = %e, "could not reach the learner");
                    return Ok(None);
                }
            },
        };
        Ok(Some(Self::on(session, run, id)?))
    }

    fn on(session: Session, run: &RunId, id: u32) -> Result<Self, Error> {
        Ok(Self {
            transitions: session.sender(keys::transitions(run, id), Qos::RELIABLE)?,
            batches: session.sender(keys::transitions(run, id), Qos::RELIABLE)?,
            grouped: session.sender(keys::transitions(run, id), Qos::RELIABLE)?,
            episodes: session.sender(keys::episodes(run, id), Qos::RELIABLE)?,
            weights: session.receiver(keys::weights(run), Queue::Fifo(8))?,
            control: session.receiver(keys::control(run), Queue::Fifo(64))?,
            presence: session.presence(keys::alive_all(run), 256)?,
            status: session.receiver(keys::status(run), Queue::Latest(4))?,
            session,
            run: run.clone(),
            id,
            token: None,
        })
    }

    /// Announce this actor's epoch, replacing an earlier token only once the new one is
    /// declared: this actor number is never without a token, so a second process claiming it
    /// during a rejoin still sees it (`claim`).
    fn announce(&mut self, epoch: u64) -> Result<(), Error> {
        let key = keys::alive(&self.run, Role::Actor, format!("{}-{epoch}", self.id))?;
        let token = self.session.announce(key)?;
        self.token = Some(token); // the previous token goes here, after the new one exists
        Ok(())
    }

    /// Epochs of other processes up as this actor number now, besides `epoch`; `None` when the
    /// answer is not complete. The router answers a liveliness query with every token it knows
    /// at once, so an answer without the token of `learner` (the learner whose weights this
    /// actor holds, up as the router) is a query that ran out of time on a loaded machine,
    /// not "nobody else": taken as empty it let a second actor 0 in.
    fn others_as_me(&self, epoch: u64, learner: u64, timeout: Duration) -> Option<Vec<u64>> {
        let up = self.session.alive_now(keys::alive_all(&self.run), timeout);
        let learner_id = learner.to_string();
        if !up
            .iter()
            .any(|(role, id)| *role == Role::Learner && *id == learner_id)
        {
            return None;
        }
        Some(
            up.into_iter()
                .filter(|(role, _)| *role == Role::Actor)
                .filter_map(|(_, id)| keys::parse_actor_token(&id))
                .filter(|&(a, e)| a == self.id && e != epoch)
                .map(|(_, e)| e)
                .collect(),
        )
    }

    /// Make sure no other process acts as this actor number (a second `--id 0` would feed the
    /// learner a second stream under one name): wait up to [`CLAIM_WAIT`] for one that is up
    /// to go (a killed predecessor), then refuse. Incomplete answers are asked again, with a
    /// longer timeout each time, for up to [`CLAIM_CONFIRM`]; then the actor refuses too.
    fn claim(&self, epoch: u64, learner: u64, stop: &AtomicBool) -> Result<(), Error> {
        let start = Instant::now();
        let mut timeout = Duration::from_secs(2);
        let mut first_seen = None;
        loop {
            let Some(others) = self.others_as_me(epoch, learner, timeout) else {
                if start.elapsed() >= CLAIM_CONFIRM || stop.load(Ordering::Relaxed) {
                    return Err(Error::ClaimUnconfirmed {
                        id: self.id,
                        waited_s: start.elapsed().as_secs(),
                    });
                }
                warn!(
                    actor = self.id,
                    timeout_s = timeout.as_secs(),
                    "the learner's list of who is up came back incomplete; asking again"
                );
                timeout = (timeout * 2).min(Duration::from_secs(8));
                continue;
            };
            let Some(&other) = others.first() else {
                return Ok(());
            };
            let since = *first_seen.get_or_insert_with(|| {
                info!(
                    actor = self.id,
                    other, "another process is up as this actor; waiting for it to go"
                );
                Instant::now()
            });
            if since.elapsed() >= CLAIM_WAIT || stop.load(Ordering::Relaxed) {
                return Err(Error::DuplicateId {
                    id: self.id,
                    epoch: other,
                    waited_s: since.elapsed().as_secs(),
                });
            }
            std::thread::sleep(Duration::from_millis(500));
        }
    }

    /// Poll the learner's queryable with backoff until weights come back (or stop / timeout).
    fn wait_for_weights(
        &self,
        join_timeout: Option<Duration>,
        stop: &AtomicBool,
    ) -> Option<Weights> {
        let start = Instant::now();
        let mut backoff = Duration::from_millis(100);
        loop {
            if stop.load(Ordering::Relaxed) {
                return None;
            }
            let key = keys::weights_latest(&self.run);
            if let Some(w) = self.session.fetch_latest(key, Duration::from_millis(1000)) {
                return Some(w);
            }
            if join_timeout.is_some_and(|t| start.elapsed() > t) {
                return None;
            }
            std::thread::sleep(backoff);
            // Capped at 500 ms: a learner that comes back is seen within half a second (the
            // query itself returns at once while no route to the learner exists).
            backoff = (backoff * 2).min(Duration::from_millis(500));
        }
    }

    fn close(mut self) {
        drop(self.token.take());
        self.session.close();
    }
}

/// Learner presence as seen through liveliness tokens: the learner tokens present, by id.
/// A set, not a count: after a network cut the router can announce a token again that this
/// actor never saw go, and a count would then stay above 0 when the learner dies.
#[derive(Default)]
struct LearnerWatch {
    present: std::collections::BTreeSet<String>,
    lost: bool,
}

impl LearnerWatch {
    fn poll(&mut self, presence: &Presence) {
        while let Some(ev) = presence.try_next() {
            self.take(ev);
        }
    }

    /// One presence change: lost when a learner token goes and none is left.
    fn take(&mut self, ev: PresenceEvent) {
        if ev.role != Role::Learner {
            return;
        }
        if ev.joined {
            self.present.insert(ev.id);
        } else {
            self.present.remove(&ev.id);
            self.lost |= self.present.is_empty();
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
}

impl LearnerView {
    /// Read the statuses that arrived; returns the learner's latest intake, if any came.
    fn poll(&mut self, status: &mut Receiver<Status>) -> Option<u64> {
        let mut ingested = None;
        while let Some(d) = status.try_next() {
            ingested = Some(self.take(&d.msg));
        }
        ingested
    }

    /// Take in one status; returns the learner's intake it reports.
    fn take(&mut self, s: &Status) -> u64 {
        self.actors = s.actors;
        if s.waiting_for_data {
            self.hungry_at = Some(Instant::now());
        }
        s.env_steps
    }
}

/// Per env row: the counters its chunks and episode summaries carry.
#[derive(Clone, Copy, Debug, Default)]
struct Slot {
    /// Episodes this row finished (the current one's number).
    episode: u64,
    /// Steps of the current episode so far.
    steps: u64,
    /// Alive pairs of the current episode whose intent did not arrive.
    missing_pairs: u64,
}

impl Slot {
    /// One step more in every env row's episode, with the alive pairs whose message did not
    /// arrive (`missing [E]`).
    fn count_step(slots: &mut [Slot], missing: &[u64]) {
        for (slot, m) in slots.iter_mut().zip(missing) {
            slot.missing_pairs += m;
            slot.steps += 1;
        }
    }
}

/// What acts: CoMix's policy and runner, the IC3Net baseline's on-policy side, or ATOC's.
// One per actor process, built once and never moved in a loop: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
enum Engine {
    Comix { policy: Policy, runner: Runner },
    Ic3(Ic3Side),
    Atoc(AtocSide),
}

impl Engine {
    /// The env rows hosted.
    fn n_envs(&self) -> usize {
        match self {
            Engine::Comix { runner, .. } => runner.n_envs(),
            Engine::Ic3(side) => side.n_envs(),
            Engine::Atoc(side) => side.n_envs(),
        }
    }

    /// Load a weights record of a newer version.
    fn load(&mut self, record: &[u8]) -> Result<(), comix::Error> {
        match self {
            Engine::Comix { policy, .. } => policy.load_bytes(record),
            Engine::Ic3(side) => side.load(record),
            Engine::Atoc(side) => side.load(record),
        }
    }

    /// Drop what is open (a rejoin: a new epoch never splices onto the old one).
    fn discard_open(&mut self) {
        match self {
            Engine::Comix { runner, .. } => runner.discard_open_chunks(),
            Engine::Ic3(side) => side.restart_batch(),
            Engine::Atoc(side) => side.discard_open(),
        }
    }
}

/// What one step produced.
enum Stepped {
    Comix(StepReport),
    Ic3(Box<Ic3Report>),
    Atoc(Box<AtocReport>),
}

/// Whether the actor may step now (see [`Pacer`]).
enum Pace {
    Go,
    Wait,
}

/// One actor process joined to a learner: its bus links, agents, policy, envs and pacing.
struct ActorNode<'a> {
    cfg: &'a Config,
    opts: &'a ActorOptions,
    stop: &'a AtomicBool,
    links: Links,
    agents: Vec<Agent>,
    inbox: Inbox,
    engine: Engine,
    /// The actor's epoch: new on every (re)join, so sequences never splice across one.
    epoch: u64,
    /// The epoch of the learner joined: only its weights and control are taken.
    learner: u64,
    /// A broadcast of another learner came since the last look (see [`FOREIGN_CHECK`]).
    foreign_seen: bool,
    last_foreign_check: Option<Instant>,
    /// Version of the weights acting now, and the learner's env steps when they were made.
    version: u64,
    learner_env_steps: u64,
    /// Chunks sent in this epoch; steps taken.
    seq: u64,
    step: u64,
    slots: Vec<Slot>,
    /// `[E, n, P]` the intents of the step; `[E, n, n]` who heard whom.
    table: Vec<f32>,
    present: Vec<bool>,
    pacer: Pacer,
    view: LearnerView,
    watch: LearnerWatch,
    paused_since: Option<Instant>,
    summary: ActorSummary,
}

/// Longest a paced actor sleeps on the status subscription before it looks at control,
/// weights and liveness again (the learner publishes a status every 500 ms).
const PACE_POLL: Duration = Duration::from_millis(50);

/// Run an actor until Stop, Ctrl-C (`stop`) or a join timeout.
pub fn run(cfg: &Config, opts: &ActorOptions, stop: &AtomicBool) -> Result<ActorSummary, Error> {
    let mut node = match ActorNode::join(cfg, opts, stop)? {
        Ok(node) => node,
        Err(summary) => return Ok(summary),
    };
    let reason = loop {
        if stop.load(Ordering::Relaxed) {
            break "interrupted".to_string();
        }
        if let Some(reason) = node.poll_control() {
            break reason;
        }
        node.apply_weights();
        if node.learner_lost()
            && let Some(reason) = node.rejoin()?
        {
            break reason;
        }
        if let Pace::Wait = node.pace() {
            node.wait_for_learner();
            continue;
        }
        let report = node.step()?;
        node.publish(report)?;
    };
    Ok(node.finish(reason))
}

impl<'a> ActorNode<'a> {
    /// Open the bus, announce an epoch, wait for the learner's weights and build the policy
    /// and the envs from them; `Err(summary)` when no learner answered.
    fn join(
        cfg: &'a Config,
        opts: &'a ActorOptions,
        stop: &'a AtomicBool,
    ) -> Result<Result<Self, ActorSummary>, Error> {
        let run = RunId::new(cfg.name.clone())?;
        let info = cfg.env.info();
        let no_learner = || ActorSummary {
            epochs: 1,
            stop_reason: "no learner answered".into(),
            lost_learner: true,
            ..ActorSummary::default()
        };
        let Some(mut links) = Links::open(
            &run,
            opts.id,
            &opts.learner,
            opts.join_timeout,
            &opts.security,
        )?
        else {
            return Ok(Err(no_learner()));
        };
        let agents: Vec<Agent> = (0..info.n_agents)
            .map(|i| Agent::new(&links.session, &run, opts.id, i as u16))
            .collect::<Result<_, _>>()?;
        let inbox = Inbox::new(&links.session, &run, opts.id)?;
        let epoch = new_epoch(opts.id);
        // The learner's answer shows the routes are up, so the claim's query sees every token.
        let Some(first) = links.wait_for_weights(opts.join_timeout, stop) else {
            return Ok(Err(no_learner()));
        };
        links.claim(epoch, first.learner, stop)?;
        links.announce(epoch)?;
        let weights_error = |e: comix::Error| Error::Weights {
            version: first.version,
            message: e.to_string(),
        };
        let mut cfg_env = cfg.clone();
        if let Some(e) = opts.n_envs {
            cfg_env.train.n_envs = e;
        }
        let seed = cfg.seed ^ (u64::from(opts.id) + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ epoch;
        let (engine, p) = match cfg.agent.algo {
            Algo::Ic3net => {
                let side = Ic3Side::new(cfg, &first.record, cfg_env.train.n_envs, seed)?;
                let p = side.msg_dim();
                (Engine::Ic3(side), p)
            }
            Algo::Atoc => {
                let side = AtocSide::new(cfg, &first.record, cfg_env.train.n_envs, seed)?;
                let p = side.msg_dim();
                (Engine::Atoc(side), p)
            }
            _ => {
                let policy =
                    Policy::from_bytes(&cfg.agent, &info, &first.record).map_err(weights_error)?;
                let runner = Runner::for_training(&cfg_env, &policy, seed);
                let p = policy.msg_dim();
                (Engine::Comix { policy, runner }, p)
            }
        };
        info!(
            actor = opts.id,
            epoch,
            version = first.version,
            learner = first.learner,
            "joined the learner"
        );
        let (e_count, n) = (engine.n_envs(), info.n_agents);
        let mut pacer = Pacer::new(cfg, e_count);
        pacer.learner_ingested(first.env_steps, 0);
        pacer.reopen();
        Ok(Ok(Self {
            cfg,
            opts,
            stop,
            links,
            agents,
            inbox,
            engine,
            epoch,
            learner: first.learner,
            foreign_seen: false,
            last_foreign_check: None,
            version: first.version,
            learner_env_steps: first.env_steps,
            seq: 0,
            step: 0,
            slots: vec![Slot::default(); e_count],
            table: vec![0.0; e_count * n * p],
            present: vec![false; e_count * n * n],
            pacer,
            view: LearnerView::default(),
            watch: LearnerWatch::default(),
            paused_since: None,
            summary: ActorSummary {
                epochs: 1,
                weights_version: first.version,
                ..ActorSummary::default()
            },
        }))
    }

    /// A `Control::Stop` of the learner joined, if one came (other control messages are for
    /// other processes; those of another learner, replayed or forged, are counted and ignored).
    fn poll_control(&mut self) -> Option<String> {
        let mut reason = None;
        while let Some(d) = self.links.control.try_next() {
            if d.msg.learner() != self.learner {
                self.summary.control_foreign += 1;
                if self.summary.control_foreign.is_power_of_two() {
                    warn!(
                        learner = d.msg.learner(),
                        joined = self.learner,
                        count = self.summary.control_foreign,
                        "ignored a control message of another learner"
                    );
                }
                continue;
            }
            if let Control::Stop { reason: r, .. } = d.msg {
                reason = Some(format!("stop: {r}"));
                break;
            }
        }
        self.summary.control_decode_errors = self.links.control.decode_errors();
        reason
    }

    /// Hot-swap to the newest weights that arrived (between steps).
    fn apply_weights(&mut self) {
        while let Some(frame) = self.links.weights.try_frame() {
            let Some(w) = self.links.weights.decode(&frame) else {
                self.summary.weights_rejected += 1;
                continue;
            };
            if w.learner != self.learner {
                // Not the learner joined: an earlier learner's record replayed, or a new
                // learner whose presence has not reached this actor yet (`learner_lost` asks).
                self.summary.weights_foreign += 1;
                self.foreign_seen = true;
                if self.summary.weights_foreign.is_power_of_two() {
                    warn!(
                        learner = w.learner,
                        joined = self.learner,
                        count = self.summary.weights_foreign,
                        "weights of another learner; kept the current ones"
                    );
                }
                continue;
            }
            if w.version <= self.version {
                continue;
            }
            if !believable_step(self.version, w.version) {
                // A replayed record with a forged version would otherwise take this actor over
                // for good (nothing the learner publishes later would be newer). A learner
                // restart moves the version further, but through a rejoin (`rejoin`).
                self.summary.weights_rejected += 1;
                if self.summary.weights_rejected.is_power_of_two() {
                    warn!(
                        version = w.version,
                        current = self.version,
                        rejected = self.summary.weights_rejected,
                        "weights too far ahead of the learner's; kept the current ones"
                    );
                }
                continue;
            }
            match self.engine.load(&w.record) {
                Ok(()) => {
                    self.version = w.version;
                    self.learner_env_steps = w.env_steps;
                    self.summary.weights_applied += 1;
                    self.pacer.learner_ingested(w.env_steps, self.view.actors);
                }
                Err(e) => {
                    self.summary.weights_rejected += 1;
                    warn!(version = w.version, error = %e, "weights do not fit; kept the current ones");
                }
            }
        }
    }

    /// Whether the learner's presence went away since the last look, or the run's weights
    /// queryable answers for another learner than the one joined (asked after a broadcast of
    /// another learner, at most every [`FOREIGN_CHECK`]).
    fn learner_lost(&mut self) -> bool {
        self.watch.poll(&self.links.presence);
        std::mem::take(&mut self.watch.lost) || self.learner_replaced()
    }

    fn learner_replaced(&mut self) -> bool {
        if !self.foreign_seen
            || self
                .last_foreign_check
                .is_some_and(|t| t.elapsed() < FOREIGN_CHECK)
        {
            return false;
        }
        self.foreign_seen = false;
        self.last_foreign_check = Some(Instant::now());
        let key = keys::weights_latest(&self.links.run);
        let serving = self
            .links
            .session
            .fetch_latest::<Weights>(key, Duration::from_millis(1000));
        serving.is_some_and(|w| w.learner != self.learner)
    }

    /// The learner went away: stop streaming, rejoin with a new epoch and the latest
    /// weights. `Some(reason)` when it did not come back (or this process was stopped).
    fn rejoin(&mut self) -> Result<Option<String>, Error> {
        warn!(
            actor = self.opts.id,
            epoch = self.epoch,
            "learner vanished; waiting to rejoin"
        );
        self.engine.discard_open();
        self.epoch = new_epoch(self.opts.id);
        self.seq = 0;
        self.links.announce(self.epoch)?;
        self.summary.epochs += 1;
        let Some(w) = self
            .links
            .wait_for_weights(self.opts.join_timeout, self.stop)
        else {
            let reason = if self.stop.load(Ordering::Relaxed) {
                "interrupted"
            } else {
                self.summary.lost_learner = true;
                "learner did not come back"
            };
            return Ok(Some(reason.into()));
        };
        self.engine.load(&w.record).map_err(|e| Error::Weights {
            version: w.version,
            message: e.to_string(),
        })?;
        self.version = w.version;
        self.learner = w.learner;
        self.learner_env_steps = w.env_steps;
        self.pacer.learner_ingested(w.env_steps, self.view.actors);
        self.pacer.reopen();
        info!(
            actor = self.opts.id,
            epoch = self.epoch,
            version = self.version,
            learner = self.learner,
            "rejoined the learner"
        );
        Ok(None)
    }

    /// Pacing: once this actor's share of the version is sent, wait (bounded) for newer
    /// weights or for a learner that says it waits for data; the loop's top polls both.
    fn pace(&mut self) -> Pace {
        if let Some(ingested) = self.view.poll(&mut self.links.status) {
            self.pacer.learner_ingested(ingested, self.view.actors);
        }
        if let Engine::Ic3(side) = &self.engine {
            // On-policy: after a batch, the next version (or, past the wait, more episodes of
            // this one for a learner still short of its batch).
            let wait = Duration::from_millis(self.cfg.cluster.pace_wait_ms);
            if side.waiting(self.version, wait) {
                self.paused_since.get_or_insert_with(|| {
                    self.summary.pace_waits += 1;
                    Instant::now()
                });
                return Pace::Wait;
            }
            if let Some(since) = self.paused_since.take() {
                self.summary.pace_wait_s += since.elapsed().as_secs_f64();
                if side.sent_version() >= Some(self.version) {
                    self.summary.pace_timeouts += 1; // no newer weights: one more batch
                }
            }
            return Pace::Go;
        }
        if self.pacer.must_wait(self.view.actors) {
            let since = *self.paused_since.get_or_insert_with(|| {
                self.summary.pace_waits += 1;
                Instant::now()
            });
            let hungry = self.view.hungry_at.is_some_and(|t| t > since);
            let timed_out = since.elapsed() >= Duration::from_millis(self.cfg.cluster.pace_wait_ms);
            if !(hungry || timed_out) {
                return Pace::Wait;
            }
            if hungry {
                self.pacer.reopen();
            } else {
                self.summary.pace_timeouts += 1;
                self.pacer.grant(self.view.actors);
            }
        }
        if let Some(since) = self.paused_since.take() {
            self.summary.pace_wait_s += since.elapsed().as_secs_f64();
        }
        Pace::Go
    }

    /// While paced: sleep until the learner's next status (its intake moved, or it waits for
    /// data) or [`PACE_POLL`], whichever comes first, then go round the loop again (control,
    /// weights and liveness are checked there).
    fn wait_for_learner(&mut self) {
        if let Next::Msg(d) = self.links.status.next_timeout(PACE_POLL) {
            let ingested = self.view.take(&d.msg);
            self.pacer.learner_ingested(ingested, self.view.actors);
        }
    }

    /// One step: phase 1 → intents out over the bus → peers' intents in → phase 2 → env (the
    /// IC3Net baseline: its messages out and in, then its network and the envs).
    fn step(&mut self) -> Result<Stepped, Error> {
        let at = StepId {
            actor: self.opts.id,
            epoch: self.epoch,
            step: self.step,
        };
        let deadline = Duration::from_millis(self.cfg.cluster.step_deadline_ms);
        let (policy, runner) = match &mut self.engine {
            Engine::Comix { policy, runner } => (policy, runner),
            Engine::Ic3(side) => {
                let report = side.step(
                    at,
                    self.version,
                    &mut self.agents,
                    &mut self.inbox,
                    deadline,
                )?;
                Slot::count_step(&mut self.slots, &report.missing);
                self.step += 1;
                self.summary.env_steps += report.env_steps;
                return Ok(Stepped::Ic3(Box::new(report)));
            }
            Engine::Atoc(side) => {
                let how = ActionSelection::training(
                    &self.cfg.agent,
                    self.learner_env_steps,
                    self.cfg.train.env_steps,
                );
                let report = side.step(
                    at,
                    self.version,
                    how,
                    &mut self.agents,
                    &mut self.inbox,
                    deadline,
                )?;
                Slot::count_step(&mut self.slots, &report.missing);
                let e_count = side.n_envs() as u64;
                self.step += 1;
                self.summary.env_steps += e_count;
                self.pacer.sent(e_count);
                return Ok(Stepped::Atoc(Box::new(report)));
            }
        };
        let (e_count, n, p) = (runner.n_envs(), self.agents.len(), policy.msg_dim());
        // burn's kernels inline on this thread (see `comix::fast::serial`): the actors share
        // the cores with each other and the learner.
        let own = comix::fast::serial(|| runner.begin_step(policy));
        let alive = runner.alive_before().to_vec();
        for agent in &mut self.agents {
            // An agent done in every env publishes nothing, and nobody waits for it.
            agent.publish_intent(at, self.version, n, own.messages(), own.greedy(), &alive)?;
        }
        let expect: Vec<bool> = (0..n)
            .map(|j| (0..e_count).any(|e| alive[e * n + j]))
            .collect();
        let got = self
            .inbox
            .collect(at, &expect, e_count, p, deadline, &mut self.table);
        let missing = heard_over_bus(
            own.messages(),
            &alive,
            &got.arrived,
            &mut self.table,
            &mut self.present,
        );
        Slot::count_step(&mut self.slots, &missing);
        let how = ActionSelection::training(
            &self.cfg.agent,
            self.learner_env_steps,
            self.cfg.train.env_steps,
        );
        let sampling = self.cfg.agent.coord_sampling;
        let report = comix::fast::serial(|| {
            runner.finish_step(policy, &own, &self.table, &self.present, how, sampling)
        });
        self.step += 1;
        self.summary.env_steps += e_count as u64;
        self.pacer.sent(e_count as u64);
        Ok(Stepped::Comix(report))
    }

    /// Stream the step's finished chunks (or batch) and episode summaries to the learner.
    fn publish(&mut self, stepped: Stepped) -> Result<(), Error> {
        let finished = match stepped {
            Stepped::Comix(report) => {
                self.publish_chunks(report.chunks);
                report.finished
            }
            Stepped::Ic3(report) => {
                if let Some(batch) = &report.batch {
                    self.publish_batch(batch);
                }
                report.finished
            }
            Stepped::Atoc(report) => self.publish_grouped(*report),
        };
        self.publish_episodes(finished);
        Ok(())
    }

    fn publish_chunks(&mut self, chunks: Vec<(usize, comix::replay::Chunk)>) {
        let n_actions = self.cfg.env.info().n_actions;
        for (env_slot, chunk) in chunks {
            let slot = self.slots[env_slot];
            let t0 = slot.steps.saturating_sub(chunk.len as u64) as u32;
            let msg = chunk_to_wire(&chunk, self.origin(env_slot), self.seq, t0, n_actions);
            self.seq += 1;
            match self.links.transitions.put(&msg) {
                Ok(()) => self.summary.chunks_sent += 1,
                Err(e) => warn!(error = %e, "could not publish a chunk"),
            }
        }
    }

    /// An IC3Net batch, acted with the version it was begun with.
    fn publish_batch(&mut self, batch: &comix::baseline::ic3net_train::Rollout) {
        let Engine::Ic3(side) = &self.engine else {
            return;
        };
        let from = Origin {
            policy_version: side.sent_version().unwrap_or(self.version),
            ..self.origin(0)
        };
        let msg = batch_to_wire(
            batch,
            side.dims(),
            from,
            self.seq,
            self.cfg.ic3net.detach_gap,
        );
        self.seq += 1;
        match self.links.batches.put(&msg) {
            Ok(()) => self.summary.chunks_sent += 1,
            Err(e) => warn!(error = %e, "could not publish an episode batch"),
        }
    }

    /// ATOC's chunks, each ending episode's labelled thoughts with its last chunk; the
    /// episodes as the other engines' for their summaries.
    fn publish_grouped(&mut self, report: AtocReport) -> Vec<comix::runner::FinishedEpisode> {
        let n_actions = self.cfg.env.info().n_actions;
        for (e, chunk) in &report.chunks {
            let labelled = report
                .episodes
                .iter()
                .find(|ep| ep.env_slot == *e)
                .map_or(&[][..], |ep| &ep.labelled[..]);
            let msg = grouped_to_wire(chunk, labelled, n_actions, self.origin(*e), self.seq);
            self.seq += 1;
            match self.links.grouped.put(&msg) {
                Ok(()) => self.summary.chunks_sent += 1,
                Err(err) => warn!(error = %err, "could not publish a chunk"),
            }
        }
        report
            .episodes
            .into_iter()
            .map(|ep| comix::runner::FinishedEpisode {
                env_slot: ep.env_slot,
                summary: ep.summary,
                listened_pairs: ep.listened_pairs,
                alive_pairs: ep.alive_pairs,
            })
            .collect()
    }

    fn publish_episodes(&mut self, finished: Vec<comix::runner::FinishedEpisode>) {
        for ep in finished {
            let stats = episode_stats(
                &ep,
                self.origin(ep.env_slot),
                self.inbox.counters.late,
                self.slots[ep.env_slot].missing_pairs,
            );
            let slot = &mut self.slots[ep.env_slot];
            *slot = Slot {
                episode: slot.episode + 1,
                ..Slot::default()
            };
            self.summary.episodes += 1;
            if let Err(e) = self.links.episodes.put(&stats) {
                warn!(error = %e, "could not publish episode stats");
            }
        }
    }

    fn origin(&self, env_slot: usize) -> Origin {
        Origin {
            actor: self.opts.id,
            epoch: self.epoch,
            policy_version: self.version,
            env_slot,
            episode: self.slots[env_slot].episode,
        }
    }

    /// Leave the bus and say what this actor did.
    fn finish(mut self, reason: String) -> ActorSummary {
        let mut summary = std::mem::take(&mut self.summary);
        summary.stop_reason = reason;
        summary.inbox = self.inbox.counters;
        summary.status_decode_errors = self.links.status.decode_errors();
        summary.control_decode_errors = self.links.control.decode_errors();
        summary.weights_version = self.version;
        info!(
            actor = self.opts.id,
            env_steps = summary.env_steps,
            chunks = summary.chunks_sent,
            pace_waits = summary.pace_waits,
            pace_timeouts = summary.pace_timeouts,
            pace_wait_s = format!("{:.1}", summary.pace_wait_s),
            reason = %summary.stop_reason,
            "actor stopped"
        );
        self.links.close();
        summary
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(role: Role, id: &str, joined: bool) -> PresenceEvent {
        PresenceEvent {
            role,
            id: id.into(),
            joined,
        }
    }

    #[test]
    fn a_learner_announced_twice_is_lost_when_its_token_goes_once() {
        let mut watch = LearnerWatch::default();
        watch.take(event(Role::Learner, "1", true));
        // Announced again after a network cut, never seen to go in between.
        watch.take(event(Role::Learner, "1", true));
        watch.take(event(Role::Actor, "0-7", false));
        assert!(!watch.lost, "an actor's token is not the learner's");
        watch.take(event(Role::Learner, "1", false));
        assert!(watch.lost, "the learner's one token went");
        // A second learner's token keeps it found.
        let mut watch = LearnerWatch::default();
        watch.take(event(Role::Learner, "1", true));
        watch.take(event(Role::Learner, "2", true));
        watch.take(event(Role::Learner, "1", false));
        assert!(!watch.lost, "learner 2 is still there");
        watch.take(event(Role::Learner, "2", false));
        assert!(watch.lost);
    }

    #[test]
    fn a_broadcast_is_believed_one_bounded_step_ahead_only() {
        assert!(believable_step(5, 6));
        assert!(believable_step(5, 5 + MAX_VERSION_STEP));
        assert!(!believable_step(5, 5), "not newer");
        assert!(!believable_step(5, 4), "older");
        assert!(!believable_step(5, 6 + MAX_VERSION_STEP), "too far ahead");
        assert!(
            !believable_step(0, 1 << 62),
            "the replayed record of the attack"
        );
    }
}
