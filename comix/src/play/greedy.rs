//! The evaluation's chooser (docs/design.md "Evaluation and the random floor"): argmax Q
//! (ε-greedy with `eval.epsilon > 0`) and the Coordinator's argmax decisions, which
//! `eval.listen = all | none` overrides as a diagnostic.

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

use super::{Chooser, Listening};
use crate::config::{EvalConfig, EvalListen};
use crate::explore::{ActionSelection, select_actions};
use crate::model::{Policy, RecurrentState};
use crate::runner::fill_present;

/// Acts with one env's agents through `policy`, one step at a time (batch of one env row).
pub struct GreedyPolicy<'a> {
    policy: &'a Policy,
    how: ActionSelection,
    bias: Option<Vec<f32>>,
    n_actions: usize,
    rng: Xoshiro256PlusPlus,
    state: RecurrentState,
    alive: Vec<bool>,
    present: Vec<bool>,
    /// The last step's listening decisions `[n · n]`.
    listen: Vec<bool>,
}

impl<'a> GreedyPolicy<'a> {
    /// For `n` agents with `n_actions` actions; ε's draws seeded from the evaluation seed.
    pub fn new(
        policy: &'a Policy,
        eval: &EvalConfig,
        n: usize,
        n_actions: usize,
        seed: u64,
    ) -> Self {
        let how = if eval.epsilon > 0.0 {
            ActionSelection::EpsilonGreedy(eval.epsilon)
        } else {
            ActionSelection::Greedy
        };
        Self {
            policy,
            how,
            bias: listen_bias(eval.listen, n),
            n_actions,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed ^ 0xe7a1),
            state: RecurrentState::zeros(1, n, policy.hidden_len()),
            alive: vec![true; n],
            present: vec![false; n * n],
            listen: vec![false; n * n],
        }
    }
}

impl Chooser for GreedyPolicy<'_> {
    fn start_episode(&mut self) {
        self.state.reset_row(0);
    }

    fn listen_matrix(&self) -> Option<&[bool]> {
        Some(&self.listen)
    }

    /// Thesis §3.2.2's acting step for one env: own step (features, intent), the Coordinator
    /// over the present peers' intents, then the actions.
    fn choose(&mut self, obs: &[f32], done: &[bool], actions: &mut [usize]) -> Listening {
        let n = self.alive.len();
        for (a, d) in self.alive.iter_mut().zip(done) {
            *a = !d;
        }
        fill_present(&self.alive, n, &mut self.present);
        let own = self.policy.self_step(obs, &mut self.state);
        let acted = self.policy.coordinate(
            &own,
            own.messages(),
            &self.present,
            &mut self.state,
            self.bias.as_deref(),
        );
        select_actions(
            acted.q(),
            self.n_actions,
            n,
            &self.alive,
            self.how,
            &mut self.rng,
            actions,
        );
        self.listen.copy_from_slice(acted.listen());
        let a = self.alive.iter().filter(|&&x| x).count() as u64;
        Listening {
            listened: acted.listen().iter().filter(|&&l| l).count() as u64,
            alive_pairs: a * a.saturating_sub(1),
        }
    }
}

/// The fixed perturbation of the Coordinator's two logits `[1, n, n, 2]` that overrides its
/// argmax (`coordinate` adds it, as it adds Gumbel noise while training): +10³⁰ on "listen"
/// listens to every present peer, +10³⁰ on "ignore" to none; `None` keeps the argmax.
pub fn listen_bias(listen: EvalListen, n: usize) -> Option<Vec<f32>> {
    let pair: [f32; 2] = match listen {
        EvalListen::Coordinator => return None,
        EvalListen::All => [0.0, 1e30],
        EvalListen::Nobody => [1e30, 0.0],
    };
    Some(pair.repeat(n * n))
}
