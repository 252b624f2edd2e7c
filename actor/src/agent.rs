//! The agent's boundary on the bus: an [`Agent`] turns its rows of a step's phase-1 output
//! into an [`Intent`] and publishes it; the [`Inbox`] gathers the intents of one step from the
//! bus, under a deadline, into the message table and the "heard" matrix the Coordinator uses.
//!
//! Nothing here knows where a peer runs: today the agents of one environment live in one actor
//! process, but their intents still travel over Zenoh, so placing agents in different
//! processes only changes which agents a process hosts.

use std::time::{Duration, Instant};

use bus::topic::Next;
use bus::{Qos, Queue, Receiver, Sender, Session};
use proto::{Intent, RunId, keys};

use crate::Error;

/// Where a step of an actor stands: intents are matched on all three.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepId {
    /// Actor number (`ActorOptions::id`).
    pub actor: u32,
    /// The actor's current epoch (new on every start or rejoin).
    pub epoch: u64,
    /// Acting step count of the actor (all env rows step together).
    pub step: u64,
}

/// One decentralised agent of an actor: agent index `i` of every env row the actor hosts.
pub struct Agent {
    index: u16,
    sender: Sender<Intent>,
    sent: u64,
}

impl Agent {
    /// Agent `index` of actor `actor`, publishing its intents on
    /// `comix/<run>/a2a/<actor>/<index>`.
    pub fn new(session: &Session, run: &RunId, actor: u32, index: u16) -> Result<Self, Error> {
        let sender = session.sender(keys::a2a(run, actor, index), Qos::INTENT)?;
        Ok(Self {
            index,
            sender,
            sent: 0,
        })
    }

    /// This agent's index i.
    pub fn index(&self) -> usize {
        usize::from(self.index)
    }

    /// Publish m_i for every env row: `messages [E, n, P]`, `greedy [E, n]`, `alive [E, n]`
    /// are the whole step's tables; this agent sends its own rows (zeros where it is done).
    /// An agent done in every env sends nothing (docs/design.md "Acting and exploration": a done agent sends nothing; no
    /// peer waits for it) and this returns `false`.
    pub fn publish_intent(
        &mut self,
        at: StepId,
        policy_version: u64,
        n_agents: usize,
        messages: &[f32],
        greedy: &[usize],
        alive: &[bool],
    ) -> Result<bool, Error> {
        let i = self.index();
        let n_envs = alive.len() / n_agents;
        if !(0..n_envs).any(|e| alive[e * n_agents + i]) {
            return Ok(false);
        }
        let p = messages.len() / (n_envs * n_agents);
        let mut rows = Vec::with_capacity(n_envs * p);
        let mut present = Vec::with_capacity(n_envs);
        let mut actions = Vec::with_capacity(n_envs);
        for e in 0..n_envs {
            let row = e * n_agents + i;
            let is_alive = alive[row];
            present.push(is_alive);
            actions.push(greedy[row] as u8);
            if is_alive {
                rows.extend_from_slice(&messages[row * p..(row + 1) * p]);
            } else {
                rows.extend(std::iter::repeat_n(0.0, p));
            }
        }
        let intent = Intent {
            actor: at.actor,
            agent: self.index,
            epoch: at.epoch,
            step: at.step,
            policy_version,
            n_envs: n_envs as u16,
            msg_dim: p as u16,
            present,
            rows,
            greedy_actions: actions,
        };
        self.sender.put(&intent)?;
        self.sent += 1;
        Ok(true)
    }
}

/// Counters of the A2A exchange.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct InboxCounters {
    /// Intents received for a step already finished (they arrived after the deadline).
    pub late: u64,
    /// (step, sender) intents that had not arrived by the deadline.
    pub missing: u64,
    /// Payloads that failed to decode or validate.
    pub decode_errors: u64,
    /// Intents whose shapes did not fit this actor (wrong n_envs / msg_dim / agent index).
    pub rejected: u64,
    /// Frames dropped because the inbox was full (a flood; the inbox never makes its own
    /// agents' puts wait).
    pub dropped: u64,
}

/// The intents of one step that arrived in time.
pub struct Received {
    /// `[n]`: sender j's intent arrived.
    pub arrived: Vec<bool>,
    /// Time spent waiting.
    pub waited: Duration,
}

/// Subscribes to `comix/<run>/a2a/<actor>/*` and gathers each step's intents.
pub struct Inbox {
    receiver: Receiver<Intent>,
    /// What the exchange has counted so far.
    pub counters: InboxCounters,
}

impl Inbox {
    /// Subscribe to the intents of actor `actor`'s agents (`comix/<run>/a2a/<actor>/*`, 4096
    /// frames in order, more dropped and counted: this thread is also what publishes the
    /// agents' intents into it, so a full queue must not make it wait).
    pub fn new(session: &Session, run: &RunId, actor: u32) -> Result<Self, Error> {
        let receiver = session.receiver(keys::a2a_actor(run, actor), Queue::Dropping(4096))?;
        Ok(Self {
            receiver,
            counters: InboxCounters::default(),
        })
    }

    /// Wait until every sender in `expect` (`[n]`) has delivered its intent for `at`, or the
    /// deadline passes. Fills `messages [E, n, P]` with the senders' rows (zeros otherwise).
    pub fn collect(
        &mut self,
        at: StepId,
        expect: &[bool],
        n_envs: usize,
        msg_dim: usize,
        deadline: Duration,
        messages: &mut [f32],
    ) -> Received {
        let n = expect.len();
        let start = Instant::now();
        let mut arrived = vec![false; n];
        messages.fill(0.0);
        let mut outstanding = expect.iter().filter(|&&x| x).count();
        while outstanding > 0 {
            let left = deadline.saturating_sub(start.elapsed());
            if left.is_zero() {
                break;
            }
            // A bad frame is counted and skipped by the receiver.
            let intent = match self.receiver.next_timeout(left) {
                Next::Msg(d) => d.msg,
                Next::Timeout | Next::Closed => break,
            };
            if intent.actor != at.actor || intent.epoch != at.epoch || intent.step < at.step {
                self.counters.late += 1;
                continue;
            }
            let j = usize::from(intent.agent);
            if intent.step > at.step
                || j >= n
                || usize::from(intent.n_envs) != n_envs
                || usize::from(intent.msg_dim) != msg_dim
            {
                self.counters.rejected += 1;
                continue;
            }
            if arrived[j] {
                continue;
            }
            arrived[j] = true;
            if expect[j] {
                outstanding -= 1;
            }
            for e in 0..n_envs {
                if intent.present[e] {
                    let dst = (e * n + j) * msg_dim;
                    messages[dst..dst + msg_dim]
                        .copy_from_slice(&intent.rows[e * msg_dim..(e + 1) * msg_dim]);
                }
            }
        }
        self.counters.decode_errors = self.receiver.decode_errors();
        self.counters.dropped = self.receiver.dropped();
        self.counters.missing += expect
            .iter()
            .zip(&arrived)
            .filter(|&(&x, &a)| x && !a)
            .count() as u64;
        Received {
            arrived,
            waited: start.elapsed(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A session on its own (peer mode, nothing to connect to): Zenoh routes its publications
    /// to its own subscribers, which is all an actor's agents and inbox need here.
    fn session() -> Session {
        Session::open_isolated().unwrap()
    }

    #[test]
    fn a_done_agent_sends_nothing_and_only_intents_past_their_step_count_as_late() {
        let s = session();
        let run = RunId::new("agent-test").unwrap();
        let (n, e, p) = (2, 2, 3);
        let mut agents: Vec<Agent> = (0..n)
            .map(|i| Agent::new(&s, &run, 7, i as u16).unwrap())
            .collect();
        let mut inbox = Inbox::new(&s, &run, 7).unwrap();
        let messages: Vec<f32> = (0..e * n * p).map(|x| x as f32).collect();
        let greedy = vec![0usize; e * n];
        // Agent 1 is done in both envs: only agent 0 is expected, and only it publishes.
        let alive = vec![true, false, true, false];
        let expect = [true, false];
        let deadline = Duration::from_secs(5);
        let mut table = vec![0.0f32; e * n * p];
        for step in 0..3 {
            let at = StepId {
                actor: 7,
                epoch: 1,
                step,
            };
            let sent: Vec<bool> = agents
                .iter_mut()
                .map(|a| {
                    a.publish_intent(at, 1, n, &messages, &greedy, &alive)
                        .unwrap()
                })
                .collect();
            assert_eq!(sent, [true, false]);
            let got = inbox.collect(at, &expect, e, p, deadline, &mut table);
            assert_eq!(got.arrived, [true, false]);
            assert_eq!(&table[..p], &messages[..p], "env 0, agent 0's row");
        }
        assert_eq!(
            inbox.counters,
            InboxCounters::default(),
            "nothing late or missing"
        );
        // An intent for step 3 published after step 3's wait ran out arrives late at step 4.
        let at3 = StepId {
            actor: 7,
            epoch: 1,
            step: 3,
        };
        let got = inbox.collect(at3, &expect, e, p, Duration::from_millis(20), &mut table);
        assert_eq!(got.arrived, [false, false]);
        assert_eq!(inbox.counters.missing, 1);
        agents[0]
            .publish_intent(at3, 1, n, &messages, &greedy, &alive)
            .unwrap();
        let at4 = StepId { step: 4, ..at3 };
        agents[0]
            .publish_intent(at4, 1, n, &messages, &greedy, &alive)
            .unwrap();
        let got = inbox.collect(at4, &expect, e, p, deadline, &mut table);
        assert_eq!(got.arrived, [true, false]);
        assert_eq!(inbox.counters.late, 1);
        assert_eq!(inbox.counters.missing, 1);
    }

    #[test]
    fn a_flood_on_the_inbox_is_dropped_and_counted_and_never_blocks_a_put() {
        let s = std::sync::Arc::new(session());
        let run = RunId::new("flood-test").unwrap();
        let (n, e, p) = (2, 1, 3);
        let mut inbox = Inbox::new(&s, &run, 7).unwrap();
        let messages = vec![0.5f32; e * n * p];
        let (greedy, alive) = (vec![0usize; e * n], vec![true; e * n]);
        let old = StepId {
            actor: 7,
            epoch: 1,
            step: 0,
        };
        // 10 000 intents of an old step (a duplicate actor id does this by accident) while
        // nobody reads: with a queue that makes the put wait, this never returns.
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        let flooder = {
            let (s, run, messages) = (s.clone(), run.clone(), messages.clone());
            let (greedy, alive) = (greedy.clone(), alive.clone());
            std::thread::spawn(move || {
                let mut agent = Agent::new(&s, &run, 7, 1).unwrap();
                for _ in 0..10_000 {
                    agent
                        .publish_intent(old, 1, n, &messages, &greedy, &alive)
                        .unwrap();
                }
                done_tx.send(()).unwrap();
            })
        };
        done_rx
            .recv_timeout(Duration::from_secs(20))
            .expect("the flood's puts returned");
        flooder.join().unwrap();
        // The queue holds the first 4096; the rest were dropped and counted.
        let at = StepId { step: 5, ..old };
        let got = inbox.collect(
            at,
            &[true, false],
            e,
            p,
            Duration::from_millis(200),
            &mut vec![0.0; e * n * p],
        );
        assert_eq!(got.arrived, [false, false]);
        assert_eq!(inbox.counters.dropped, 10_000 - 4096);
        assert_eq!(inbox.counters.late, 4096);
        // The next step's intent arrives as usual.
        let mut agent = Agent::new(&s, &run, 7, 0).unwrap();
        let next = StepId { step: 6, ..old };
        agent
            .publish_intent(next, 1, n, &messages, &greedy, &alive)
            .unwrap();
        let mut table = vec![0.0f32; e * n * p];
        let got = inbox.collect(
            next,
            &[true, false],
            e,
            p,
            Duration::from_secs(5),
            &mut table,
        );
        assert_eq!(got.arrived, [true, false]);
        assert_eq!(&table[..p], &messages[..p]);
    }
}
