//! Pacing: an actor sends no more than its share of what the learner can consume.
//!
//! The learner holds the replay ratio ρ: it makes one update per 1/ρ ingested env steps and
//! publishes weights every K updates, so between two publications it takes in K/ρ env steps
//! from all actors together. An actor that steps faster only fills the learner's staging queue
//! with chunks that grow too old and get dropped, and on a small machine it takes the cores
//! the learner needs. So an actor keeps at most its share (`1 / actors`) of a window of
//! `slack · K / ρ` env steps stepped but not yet taken in (the learner reports its intake with
//! every weights publication and status message), plus the steps its own open chunks can hold
//! (`E · chunk_len`: stepped, not yet sent), and waits once it has that much out — until the
//! learner's intake catches up, or the learner says it waits for data (warm-up, a lost actor:
//! the window opens afresh). If neither comes within `pace_wait_ms` the actor steps one more
//! share and waits again; what it has out still counts, so a backlog drains once the learner
//! is back. The learner's intake is credited to this actor as it comes in, an equal share of
//! each increment between the actors alive at that moment, so a peer that leaves or joins
//! changes how later intake is split, never what was already credited.

use comix::config::Config;

/// An actor's send window. Pure bookkeeping; the actor loop does the waiting.
#[derive(Clone, Debug)]
pub struct Pacer {
    /// `slack · K / ρ`: env steps all actors together may have sent beyond what the learner
    /// has taken in; `None` when pacing is off.
    window: Option<f64>,
    /// Env steps this actor's open chunks hold at most: stepped, not yet sent.
    open: u64,
    /// Env steps this actor has stepped, all told.
    sent: u64,
    /// Env steps the learner had taken in, all actors together, as last reported.
    ingested: u64,
    /// `sent` when the window was last opened afresh.
    base_sent: u64,
    /// This actor's share of what the learner took in since then.
    taken: f64,
    /// After a wait ran out, the actor may step on until `sent` reaches this.
    granted_until: u64,
}

impl Pacer {
    /// Pacing for an actor with `n_envs` env instances under `cfg`.
    pub fn new(cfg: &Config, n_envs: usize) -> Self {
        let c = &cfg.cluster;
        let (ratio, chunk_len) = cfg.replay_pace();
        let window = c
            .pace
            .then(|| c.pace_slack * c.weights_every as f64 / ratio);
        Self {
            window,
            open: (n_envs * chunk_len) as u64,
            sent: 0,
            ingested: 0,
            base_sent: 0,
            taken: 0.0,
            granted_until: 0,
        }
    }

    /// This actor's share of the window when `actors` actors are alive (0 = not yet known,
    /// counted as 1), plus what its open chunks hold.
    pub fn share(&self, actors: u32) -> Option<u64> {
        self.window
            .map(|w| (w / f64::from(actors.max(1))).ceil() as u64 + self.open.max(1))
    }

    /// `steps` env steps were stepped (their transitions are sent as their chunks close).
    pub fn sent(&mut self, steps: u64) {
        self.sent += steps;
    }

    /// The learner reports `ingested` env steps taken in (from weights or a status), with
    /// `actors` alive (0 = not yet known, counted as 1): this actor is credited an equal share
    /// of what came in since the last report. A count that went back means a restarted
    /// learner: the window opens afresh.
    pub fn learner_ingested(&mut self, ingested: u64, actors: u32) {
        if ingested < self.ingested {
            self.ingested = ingested;
            self.reopen();
        } else {
            self.taken += (ingested - self.ingested) as f64 / f64::from(actors.max(1));
            self.ingested = ingested;
        }
    }

    /// Env steps this actor has sent that the learner has not yet taken in (by its share).
    pub fn outstanding(&self) -> f64 {
        (self.sent - self.base_sent) as f64 - self.taken
    }

    /// True when this actor has its share of the window outstanding and should wait.
    pub fn must_wait(&self, actors: u32) -> bool {
        self.sent >= self.granted_until
            && self
                .share(actors)
                .is_some_and(|s| self.outstanding() >= s as f64)
    }

    /// Open the window afresh: the learner asked for data (so nothing of this actor's waits
    /// there), or the actor (re)joined.
    pub fn reopen(&mut self) {
        self.base_sent = self.sent;
        self.taken = 0.0;
    }

    /// The wait ran out without word from the learner: step one more share, keeping count
    /// of what is out.
    pub fn grant(&mut self, actors: u32) {
        self.granted_until = self.sent + self.share(actors).unwrap_or(0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A config with chunk_len 1, so a test's actor with 1 env holds 1 open step.
    fn cfg(pace: bool, every: u64, ratio: f64, slack: f64) -> Config {
        let mut c = Config::default();
        c.cluster.pace = pace;
        c.cluster.weights_every = every;
        c.cluster.pace_slack = slack;
        c.train.replay.ratio = ratio;
        c.train.replay.chunk_len = 1;
        c
    }

    #[test]
    fn the_share_is_the_window_split_between_actors_plus_the_open_chunks() {
        // K = 10 updates per version at ρ = 0.02: the learner takes 500 env steps per
        // version; slack 2 lets two versions' worth be out. 4 envs × chunk_len 20 on top.
        let mut c = cfg(true, 10, 0.02, 2.0);
        c.train.replay.chunk_len = 20;
        let p = Pacer::new(&c, 4);
        assert_eq!(p.share(1), Some(1000 + 80));
        assert_eq!(p.share(2), Some(500 + 80));
        assert_eq!(p.share(3), Some(334 + 80));
        assert_eq!(
            p.share(0),
            Some(1080),
            "unknown actor count = this one alone"
        );
    }

    #[test]
    fn an_atoc_actor_keeps_to_the_ratio_and_chunks_of_its_own_learner() {
        // ATOC's learner updates at `atoc.ratio` on `atoc.chunk_len` chunks, not CoMix's.
        let mut c = cfg(true, 10, 0.02, 2.0);
        c.agent.algo = comix::config::Algo::Atoc;
        c.atoc.ratio = 0.05;
        c.atoc.chunk_len = 10;
        assert_eq!(Pacer::new(&c, 4).share(1), Some(400 + 40));
    }

    #[test]
    fn an_actor_waits_with_its_share_outstanding_and_goes_on_as_the_learner_takes_it_in() {
        // Window 4; of 2 actors, share 2 + 1 open step.
        let mut p = Pacer::new(&cfg(true, 2, 0.5, 1.0), 1);
        p.sent(2);
        assert!(!p.must_wait(2));
        p.sent(1);
        assert!(p.must_wait(2), "3 outstanding of a share of 3");
        assert!(!p.must_wait(1), "alone, its share is 5");
        // The learner took in 2 env steps from the two actors: 1 is this one's.
        p.learner_ingested(2, 2);
        assert_eq!(p.outstanding(), 2.0);
        assert!(!p.must_wait(2));
        p.sent(1);
        assert!(p.must_wait(2));
        // Stepping in step with the intake keeps the same amount out.
        for k in 2..50u64 {
            p.learner_ingested(2 * k, 2);
            p.sent(1);
            assert_eq!(p.outstanding(), 3.0);
        }
    }

    #[test]
    fn reopening_forgives_what_is_outstanding_and_a_restarted_learner_reopens() {
        let mut p = Pacer::new(&cfg(true, 2, 0.5, 1.0), 1); // share 4 + 1, alone
        // Joining a learner that has taken in 100 env steps already (the actor reopens).
        p.learner_ingested(100, 1);
        p.reopen();
        p.sent(5);
        assert!(p.must_wait(1));
        p.reopen();
        assert!(!p.must_wait(1));
        p.sent(5);
        assert!(p.must_wait(1));
        // The learner came back from an older checkpoint: its count went back.
        p.learner_ingested(10, 1);
        assert!(!p.must_wait(1));
        assert_eq!(p.outstanding(), 0.0);
    }

    #[test]
    fn a_wait_that_runs_out_lets_one_share_out_and_keeps_count_of_it() {
        let mut p = Pacer::new(&cfg(true, 2, 0.5, 1.0), 1); // share 5, alone
        p.sent(5);
        assert!(p.must_wait(1));
        p.grant(1);
        for _ in 0..5 {
            assert!(!p.must_wait(1));
            p.sent(1);
        }
        assert!(p.must_wait(1), "one share granted, no more");
        assert_eq!(p.outstanding(), 10.0);
        // The learner is back and takes in 4: 6 still out, so it waits for more intake.
        p.learner_ingested(4, 1);
        assert!(p.must_wait(1));
        p.learner_ingested(6, 1);
        assert!(!p.must_wait(1));
    }

    #[test]
    fn a_peer_that_leaves_changes_how_later_intake_is_split_not_what_was_credited() {
        // Window 40; of 2 actors, share 20 + 1 open step.
        let mut p = Pacer::new(&cfg(true, 10, 0.5, 2.0), 1);
        // A long run in step with a peer: 1 000 env steps each, 1 960 taken in all told.
        p.sent(1000);
        p.learner_ingested(1960, 2);
        assert_eq!(p.outstanding(), 20.0);
        assert!(!p.must_wait(2));
        // The peer is gone. Its 20 still queued do not count as this actor's...
        assert_eq!(p.outstanding(), 20.0);
        // ... so alone (share 41) it may step 21 more, not the 980 that splitting the whole
        // intake since it joined between 1 actor instead of 2 would have freed.
        p.sent(21);
        assert!(p.must_wait(1));
        // From now on the whole intake is its own.
        p.learner_ingested(1970, 1);
        assert_eq!(p.outstanding(), 31.0);
        assert!(!p.must_wait(1));
    }

    #[test]
    fn pacing_off_never_waits() {
        let mut p = Pacer::new(&cfg(false, 10, 0.02, 2.0), 8);
        p.sent(1 << 40);
        assert_eq!(p.share(2), None);
        assert!(!p.must_wait(2));
    }
}
