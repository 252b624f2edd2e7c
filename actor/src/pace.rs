//! Pacing: an actor sends no more than its share of what the learner can consume.
//!
//! The learner holds the replay ratio ρ: it makes one update per 1/ρ ingested env steps and
//! publishes weights every K updates, so between two publications it takes in K/ρ env steps
//! from all actors together. An actor that steps faster only fills the learner's staging queue
//! with chunks that grow too old and get dropped, and on a small machine it takes the cores
//! the learner needs. So an actor keeps at most its share (`1 / actors`) of a window of
//! `slack · K / ρ` env steps sent but not yet taken in (the learner reports its intake with
//! every weights publication and status message), and waits once it has that much out — until
//! the learner's intake catches up, the learner says it waits for data (warm-up, a lost
//! actor), or `pace_wait_ms` runs out.

use comix::config::Config;

/// An actor's send window. Pure bookkeeping; the actor loop does the waiting.
#[derive(Clone, Debug)]
pub struct Pacer {
    /// `slack · K / ρ`: env steps all actors together may have sent beyond what the learner
    /// has taken in; `None` when pacing is off.
    window: Option<f64>,
    /// Env steps this actor has sent, all told.
    sent: u64,
    /// Env steps the learner had taken in, all actors together, as last reported.
    ingested: u64,
    /// `(sent, ingested)` when the window was last opened afresh.
    base: (u64, u64),
}

impl Pacer {
    pub fn new(cfg: &Config) -> Self {
        let c = &cfg.cluster;
        let window = c
            .pace
            .then(|| c.pace_slack * c.weights_every as f64 / cfg.train.replay_ratio);
        Self {
            window,
            sent: 0,
            ingested: 0,
            base: (0, 0),
        }
    }

    /// This actor's share of the window when `actors` actors are alive (at least 1 env step,
    /// so that an actor always makes progress; 0 actors = not yet known, counted as 1).
    pub fn share(&self, actors: u32) -> Option<u64> {
        self.window
            .map(|w| (w / f64::from(actors.max(1))).ceil().max(1.0) as u64)
    }

    /// `steps` env steps were sent.
    pub fn sent(&mut self, steps: u64) {
        self.sent += steps;
    }

    /// The learner reports `ingested` env steps taken in (from weights or a status). A count
    /// that went back means a restarted learner: the window opens afresh.
    pub fn learner_ingested(&mut self, ingested: u64) {
        if ingested < self.ingested {
            self.ingested = ingested;
            self.reopen();
        } else {
            self.ingested = ingested;
        }
    }

    /// Env steps this actor has sent that the learner has not yet taken in, counting this
    /// actor's part of the learner's intake as an equal share between `actors`.
    pub fn outstanding(&self, actors: u32) -> f64 {
        let sent = (self.sent - self.base.0) as f64;
        let taken = (self.ingested - self.base.1) as f64 / f64::from(actors.max(1));
        sent - taken
    }

    /// True when this actor has its share of the window outstanding and should wait.
    pub fn must_wait(&self, actors: u32) -> bool {
        self.share(actors)
            .is_some_and(|s| self.outstanding(actors) >= s as f64)
    }

    /// Open the window afresh: the learner asked for data, the wait ran out, or the actor
    /// (re)joined.
    pub fn reopen(&mut self) {
        self.base = (self.sent, self.ingested);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(pace: bool, every: u64, ratio: f64, slack: f64) -> Config {
        let mut c = Config::default();
        c.cluster.pace = pace;
        c.cluster.weights_every = every;
        c.cluster.pace_slack = slack;
        c.train.replay_ratio = ratio;
        c
    }

    #[test]
    fn the_share_is_the_window_split_between_actors() {
        // K = 10 updates per version at ρ = 0.02: the learner takes 500 env steps per
        // version; slack 2 lets two versions' worth be in flight.
        let p = Pacer::new(&cfg(true, 10, 0.02, 2.0));
        assert_eq!(p.share(1), Some(1000));
        assert_eq!(p.share(2), Some(500));
        assert_eq!(p.share(3), Some(334));
        assert_eq!(
            p.share(0),
            Some(1000),
            "unknown actor count = this one alone"
        );
    }

    #[test]
    fn an_actor_waits_with_its_share_outstanding_and_goes_on_as_the_learner_takes_it_in() {
        let mut p = Pacer::new(&cfg(true, 2, 0.5, 1.0)); // window 4, share 2 of 2 actors
        p.sent(1);
        assert!(!p.must_wait(2));
        p.sent(1);
        assert!(p.must_wait(2), "2 outstanding of a share of 2");
        assert!(!p.must_wait(1), "alone, its share is 4");
        // The learner took in 2 env steps from the two actors: 1 is this one's.
        p.learner_ingested(2);
        assert_eq!(p.outstanding(2), 1.0);
        assert!(!p.must_wait(2));
        p.sent(1);
        assert!(p.must_wait(2));
        // Sending in step with the intake never has to wait: sent 2k, learner took 4k.
        for k in 2..50u64 {
            p.learner_ingested(2 * k);
            p.sent(1);
            assert!(p.outstanding(2) <= 2.0);
        }
    }

    #[test]
    fn reopening_forgives_what_is_outstanding_and_a_restarted_learner_reopens() {
        let mut p = Pacer::new(&cfg(true, 2, 0.5, 1.0));
        // Joining a learner that has taken in 100 env steps already (the actor reopens).
        p.learner_ingested(100);
        p.reopen();
        p.sent(5);
        assert!(p.must_wait(1));
        p.reopen();
        assert!(!p.must_wait(1));
        p.sent(4);
        assert!(p.must_wait(1));
        // The learner came back from an older checkpoint: its count went back.
        p.learner_ingested(10);
        assert!(!p.must_wait(1));
        assert_eq!(p.outstanding(1), 0.0);
    }

    #[test]
    fn pacing_off_never_waits() {
        let mut p = Pacer::new(&cfg(false, 10, 0.02, 2.0));
        p.sent(1 << 40);
        assert_eq!(p.share(2), None);
        assert!(!p.must_wait(2));
    }
}
