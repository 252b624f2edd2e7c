//! Typed experiment configuration: TOML → serde structs with defaults (thesis values),
//! `--set key=value` overrides, and one `validate()` that reports every problem at once.
//!
//! Layering: built-in defaults ← the file ← `--set` overrides, each later layer winning. Unknown
//! keys and wrong types fail at load (`deny_unknown_fields`, enums for every choice), so a typo
//! never silently becomes a default. [`Config::load`] is the entry point.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::Error;
use crate::env::EnvConfig;

/// The whole experiment: one file under `configs/` resolves to exactly this.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Run name: results go to `runs/<name>/`; also the Zenoh run id (`comix/<name>/…`).
    pub name: String,
    /// Master seed: env seeds, network initialisation, exploration and replay sampling derive from it.
    pub seed: u64,
    /// The environment table `[env]`: its `kind` and that task's keys (Switch by default).
    pub env: EnvConfig,
    /// The agent network and acting behaviour (`[agent]`).
    pub agent: AgentConfig,
    /// Losses, optimisers, replay and schedule (`[train]`).
    pub train: TrainConfig,
    /// Evaluation during and after training (`[eval]`).
    pub eval: EvalConfig,
    /// Distributed mode: bus endpoint, deadlines, pacing (`[cluster]`).
    pub cluster: ClusterConfig,
    /// IC3Net's values (`[ic3net]`), read when `agent.algo = "ic3net"`.
    pub ic3net: crate::baseline::ic3net_train::Ic3Settings,
    /// ATOC's values (`[atoc]`), read when `agent.algo = "atoc"`.
    pub atoc: crate::baseline::atoc_train::AtocSettings,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            name: "switch".into(),
            seed: 0,
            env: EnvConfig::default(),
            agent: AgentConfig::default(),
            train: TrainConfig::default(),
            eval: EvalConfig::default(),
            cluster: ClusterConfig::default(),
            ic3net: Default::default(),
            atoc: Default::default(),
        }
    }
}

/// Which method trains the agents (thesis §4.3: CoMix and its baselines).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algo {
    /// CoMix (thesis ch. 3), every key of `[agent]` and `[train]`.
    Comix,
    /// IC3Net (Singh et al. 2019; docs/design.md "Baselines"): `[ic3net]`, `train.env_steps`,
    /// `train.n_envs` (episodes per update), `[eval]`; one process only so far.
    Ic3net,
    /// ATOC (Jiang & Lu 2018, discrete; docs/design.md "Baselines"): `[atoc]`,
    /// `train.env_steps`, `train.n_envs`, `[agent]`'s ε schedule, `[eval]`; one process only
    /// so far.
    Atoc,
}

impl Algo {
    /// The name the config writes (`agent.algo`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Comix => "comix",
            Self::Ic3net => "ic3net",
            Self::Atoc => "atoc",
        }
    }
}

/// How an agent's self value and coordinated value are combined (docs/design.md "The agent network").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Combine {
    /// Thesis eq. 3.1: `Q_i = Q_self_i + head2_i(GRU2_i(mean intents, h'_i))`.
    Additive,
    /// docs/design.md "The agent network": `Q_i = Q_self_i ⊙ (1 + σ(F_i([h'_i, mean intents])))`.
    Gated,
}

/// The QMIX mixer's hidden activation (docs/design.md "The mixer").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MixerAct {
    /// The release's (REFERENCE-IMPLEMENTATION.md §2.6): `z = ReLU(qᵀW1 + b1)`.
    #[default]
    Relu,
    /// pymarl's QMIX (Rashid et al. 2018): `z = ELU(qᵀW1 + b1)`, whose slope `exp(min(x, 0))`
    /// is never 0, so a unit pushed below 0 still passes gradient and can come back.
    Elu,
}

/// Which per-agent parts of the network share one set of weights across agents (issue 27;
/// docs/design.md "Sharing"). The thesis gives every agent its own (`none`); the QMIX/pymarl
/// convention shares them and tells the agents apart by an id input.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Share {
    /// Thesis: GRU_i, Q_self head, E_i, the combination and the Coordinator per agent.
    #[default]
    None,
    /// One Coordinator for every receiver (one set of weights per direction); the receiver is
    /// told apart by the one-hot id in its own message m_i.
    Coord,
    /// Every per-agent part shared; the feature extractor reads the agent's one-hot id
    /// beside its observation.
    All,
}

/// How the Coordinator's two logits become a listen/ignore decision while training.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CoordSampling {
    /// Thesis §3.2.2: hard Gumbel-softmax sample.
    Gumbel,
    /// Release: deterministic argmax (always used in evaluation).
    Argmax,
}

/// Action exploration while training (docs/design.md "Acting and exploration").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Exploration {
    /// Thesis: ε-greedy, ε linear from `eps_start` to `eps_end` over `eps_anneal_frac` of the budget.
    EpsilonGreedy,
    /// Release: sample softmax(Q / τ), τ = `boltzmann_tau`.
    Boltzmann,
}

/// The CoMix agent network and its acting behaviour (docs/design.md "The agent network", "Acting and exploration").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AgentConfig {
    /// The method: `comix` (default) or a baseline, `ic3net` or `atoc`.
    pub algo: Algo,
    /// h: feature size = GRU size = intent size (Switch 128, Predator-Prey 256).
    pub hidden: usize,
    /// hc: Coordinator GRU size per direction.
    pub coord_hidden: usize,
    /// hm: QMIX mixer embedding size.
    pub mixer_hidden: usize,
    /// The mixer's hidden activation: `relu` (default, the release) or `elu` (pymarl's QMIX).
    pub mixer_act: MixerAct,
    /// κ ≥ 0 of a skip term `κ · Σ_i q_i` added to the mixer's Q_tot: every agent's gain
    /// ∂Q_tot/∂q_i is then at least κ, so the agents' values stay tied to the team's
    /// (docs/design.md "The mixer"). 0 (default) = the thesis's mixer.
    pub mixer_skip: f32,
    /// Feature-extractor depth: 2 = d→2h→h (release hs=1), 3 = d→4h→2h→h (hs=0).
    pub fe_layers: usize,
    /// LayerNorm in the Q networks and the Coordinator (Predator-Prey: on).
    pub layer_norm: bool,
    /// How Q_self and the listened intents combine: `additive` (default, thesis eq. 3.1) or
    /// `gated` (the release).
    pub combine: Combine,
    /// `false` = the "no comm" ablation: Q_i = Q_self_i, no Coordinator.
    pub comm: bool,
    /// Per-agent weights (`none`, the thesis) or shared across agents (`coord`, `all`).
    pub share: Share,
    /// With `share = all`: every agent keeps its own Q_self head (and the additive Q_coord
    /// head), h·A + A weights each. Predators that start stacked see the same observation, and
    /// with every weight shared they move as one block until the id in the FE input tells them
    /// apart; own heads give them different greedy actions from the first step, as the thesis's
    /// per-agent networks do (docs/design.md "Sharing"). `false` (default) shares the heads too.
    pub own_heads: bool,
    /// How the Coordinator decides while training: `gumbel` (default, hard Gumbel-softmax,
    /// thesis §3.2.2) or `argmax` (the release); evaluation always takes the argmax.
    pub coord_sampling: CoordSampling,
    /// Gumbel-softmax temperature.
    pub gumbel_tau: f32,
    /// Action exploration while training: `epsilon_greedy` (default, thesis §3.2.2) or
    /// `boltzmann` (the release).
    pub exploration: Exploration,
    /// ε at the first env step (default 0.9, thesis §3.2.2).
    pub eps_start: f32,
    /// ε once the anneal is over, kept to the end (default 0.05, thesis §3.2.2).
    pub eps_end: f32,
    /// Fraction of the training budget (env steps) over which ε anneals.
    pub eps_anneal_frac: f32,
    /// Boltzmann temperature while training.
    pub boltzmann_tau: f32,
    /// Per-env ε ladder (Ape-X, Horgan et al. 2018, α = 7 there): env slot e of E explores
    /// with ε(t)^(1 + α·e/(E−1)) instead of ε(t), so some slots act nearly greedily while
    /// others keep exploring. 0 = off: every slot uses ε(t) (the thesis).
    pub eps_ladder: f32,
    /// An exploration floor: env slots `0..eps_floor_envs` of each acting process keep ε at
    /// least this after the anneal, the rest follow ε(t) (docs/design.md "Exploration
    /// floor"). 0 = off (the thesis).
    pub eps_floor: f32,
    /// How many env slots of each process keep the floor (default 1).
    pub eps_floor_envs: usize,
}

impl Default for AgentConfig {
    fn default() -> Self {
        Self {
            algo: Algo::Comix,
            hidden: 128,
            coord_hidden: 128,
            mixer_hidden: 16,
            mixer_act: MixerAct::Relu,
            mixer_skip: 0.0,
            fe_layers: 2,
            layer_norm: false,
            combine: Combine::Additive,
            comm: true,
            share: Share::None,
            own_heads: false,
            coord_sampling: CoordSampling::Gumbel,
            gumbel_tau: 1.0,
            exploration: Exploration::EpsilonGreedy,
            eps_start: 0.9,
            eps_end: 0.05,
            eps_anneal_frac: 0.6,
            boltzmann_tau: 1.0,
            eps_ladder: 0.0,
            eps_floor: 0.0,
            eps_floor_envs: 1,
        }
    }
}

/// TD loss on `Q_tot − y` (docs/design.md "The update").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TdLoss {
    /// Thesis eq. 3.7.
    L1,
    /// Release.
    Mse,
    /// Huber loss with threshold `huber_delta`: ½x² up to δ, linear above.
    Huber,
}

/// Which communication the target network's Q'_i(τ_{t+1}, ·) is evaluated under in the TD
/// target (`train.td.target_masks`; docs/design.md "Target masks").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetMasks {
    /// The target network's own unroll: fresh messages from its features and the argmax
    /// Coordinator's decisions at every step (thesis §3.2; the release's target pass).
    #[default]
    Own,
    /// The communication the online agents used: the stored messages and masks at the steps
    /// the chunk stored, and at the bootstrap step C the online net's fresh messages and
    /// argmax decisions, those double Q chose a* under. No Coordinator in the target pass.
    Stored,
}

/// How target networks follow the online networks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetUpdate {
    /// Thesis: θ' ← τθ + (1−τ)θ' after every update.
    Soft,
    /// Release: hard copy every `train.target.hard_every` updates.
    Hard,
}

/// Optimiser of the Q networks and mixer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Optimizer {
    /// Thesis: Adam (L2-style weight decay).
    Adam,
    /// Release: RMSprop, α = 0.97, ε = 1e-8.
    RmsProp,
}

/// How `train.optim.weight_decay` acts in Adam / RMSprop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightDecayMode {
    /// L2: λθ added to the gradient before the moments (thesis Adam; PyTorch's
    /// `weight_decay`). For a weight whose gradient is small the step is then ≈ lr·sign(θ).
    L2,
    /// Decoupled (AdamW): θ ← θ − lr·λ·θ beside the Adam step.
    Decoupled,
}

/// What the Polyak average of `train.optim.ema_tau` is used for (docs/design.md "Action gap").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EmaFor {
    /// Acting, the weights broadcast, evaluation and the saved policies all use θ̄.
    #[default]
    Acting,
    /// Acting and the weights broadcast use the online θ (the data are those of a run without
    /// an average); evaluation, checkpoints' `policy.bin`, `best/` and the final policy use θ̄.
    Evaluation,
}

/// Coordinator loss variants (thesis eq. 3.8 and docs/design.md "The update").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CoordLoss {
    /// Flip each decision (i,k) alone (the recommended opt-out refinement).
    Optout,
    /// One alternative: the whole mask inverted.
    Inverse,
    /// One alternative: listen to everybody.
    True,
}

/// What L_C does with a decision's gain (docs/design.md "The update").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CoordObjective {
    /// π · gain (thesis eq. 3.8 weighted by the chosen option's probability π): the gradient
    /// on the decision's logit is π(1 − π) · gain, nothing once π saturates.
    #[default]
    Expected,
    /// −ln(1 − π) · gain: the cross-entropy of the alternative, weighted by the gain. The same
    /// fixed point (every gain 0), but the gradient is π · gain: largest for a confident
    /// decision that the flip would beat.
    CrossEntropy,
}

/// The most env instances one process hosts (`train.n_envs`, `comix actor --envs`).
pub const MAX_ENVS: usize = 4096;

/// Training (`[train]`): the budget and logging here, the rest in sections (docs/design.md "The update").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Training budget in environment steps (all env instances together).
    pub env_steps: u64,
    /// E: environment instances stepped together (batched inference).
    pub n_envs: usize,
    /// Log metrics every this many updates.
    pub log_every: u64,
    /// Write a checkpoint every this many updates (and at the end / on Ctrl-C).
    pub checkpoint_every: u64,
    /// `[train.td]`: the TD target and its loss (thesis eq. 3.7, docs/design.md "The update").
    pub td: TdConfig,
    /// `[train.target]`: how the target networks follow the online ones.
    pub target: TargetConfig,
    /// `[train.optim]`: the Q networks' and the mixer's optimiser and rate schedule (thesis §3.2.2).
    pub optim: OptimConfig,
    /// `[train.coord]`: the Coordinator's loss and rate (thesis eq. 3.8, §3.2.2).
    pub coord: CoordTrainConfig,
    /// `[train.replay]`: sequence replay: chunks, batches, capacity and ratio.
    pub replay: ReplayConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            env_steps: 1_000_000,
            n_envs: 8,
            log_every: 50,
            checkpoint_every: 2_000,
            td: TdConfig::default(),
            target: TargetConfig::default(),
            optim: OptimConfig::default(),
            coord: CoordTrainConfig::default(),
            replay: ReplayConfig::default(),
        }
    }
}

/// The TD target and its loss (`[train.td]`; thesis eq. 3.7, docs/design.md "The update").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TdConfig {
    /// Discount factor γ of the TD target (default 0.99; thesis eq. 3.7).
    pub gamma: f32,
    /// n of the n-step TD target (R2D2 uses 5): y_t = Σ_{k<m} γ^k r_{t+k} + γ^m Q'_tot(s_{t+m}),
    /// m = min(n, steps left in the chunk), no bootstrap past an episode's end. 1 = the thesis.
    pub n_step: usize,
    /// Cut the n-step sum before a step where an alive agent's stored action is not the online
    /// network's argmax there (Watkins's Q(λ) cut): the target then values the greedy policy,
    /// not the ε-greedy one that made the data ("push and wait for the blocker's random move").
    /// Needs `double_q` (the argmax is the double-Q step's). `false` = uncorrected (R2D2).
    pub n_step_cut: bool,
    /// Double Q (thesis "as in standard DDQN"); `false` = target's own max (release).
    pub double_q: bool,
    /// The communication Q'_tot(s_{t+1}, a*) is evaluated under: `own` (default, the thesis:
    /// the target network's own messages and argmax Coordinator) or `stored` (the messages and
    /// masks the online agents used; needs `double_q`; no Coordinator in the target pass, a
    /// saving on Predator-Prey with many agents — docs/design.md "Target masks").
    pub target_masks: TargetMasks,
    /// Bootstrap from the final observation at a time-limit end (docs/design.md "The update", default). `false`
    /// treats it as terminal, as the release does — the right target when the observation
    /// holds t/T (Switch): the time-augmented state at t = T is then a true terminal, and
    /// bootstrapping from it reads a value no transition ever trains (measured in
    /// docs/results.md: Q stays inflated while the greedy return is 0).
    pub bootstrap_truncation: bool,
    /// α of advantage learning (Bellemare et al. 2016): the TD target subtracts
    /// α (Q'_tot(s_t, a*) − Q'_tot(s_t, a_t)), which widens every non-greedy action's gap by
    /// 1/(1 − α) and keeps the greedy policy. 0 = off (the thesis).
    pub advantage_alpha: f32,
    /// Weight w of the steps whose Q_tot already exceeds its target y (Q_tot − y > 0); the
    /// others carry 1. Below 1 it is Weighted QMIX's optimistic weighting (Rashid et al. 2020)
    /// with the target standing in for its unrestricted Q*, and with `loss = "l1"` it regresses
    /// Q_tot to the 1/(1 + w) quantile of its targets: a joint action that pays rarely (a
    /// Predator-Prey capture under the others' exploration) is no longer valued at its median
    /// (docs/design.md "Optimistic weighting"). 1 = off (the thesis).
    pub optimistic_weight: f32,
    /// λ_ind of an auxiliary per-agent TD loss beside the team's (docs/design.md "Individual
    /// utilities"): each agent's chosen Q_i(τ_i, a_i) regressed, with `loss`, on its own reward
    /// r_i + γ (1 − terminal) Q'_i(τ'_i, a*_i), a*_i the double-Q argmax (or the target's max).
    /// It ties each utility's scale and action preferences to what the agent is paid, which the
    /// mixer's gain alone does not (docs/results.md "Predator-Prey"). 0 = off (the thesis).
    pub individual: f32,
    /// TD loss on `Q_tot − y`: `l1` (default, thesis eq. 3.7), `mse` (the release) or `huber`.
    pub loss: TdLoss,
    /// δ of the Huber loss, in units of team value (default 1; only with `loss = "huber"`).
    pub huber_delta: f32,
    /// Weight of the TD loss; per-step weight is `lambda_q / chunk_len` (release 10, thesis 1).
    pub lambda_q: f32,
}

impl Default for TdConfig {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            n_step: 1,
            n_step_cut: false,
            double_q: true,
            target_masks: TargetMasks::Own,
            bootstrap_truncation: true,
            advantage_alpha: 0.0,
            optimistic_weight: 1.0,
            individual: 0.0,
            loss: TdLoss::L1,
            huber_delta: 1.0,
            lambda_q: 1.0,
        }
    }
}

/// How the target networks follow the online ones (`[train.target]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TargetConfig {
    /// How the target networks follow the online ones: `soft` (default, rate `target_tau`
    /// every update) or `hard` (a copy every `train.target.hard_every` updates, the release).
    pub update: TargetUpdate,
    /// τ of the soft target update θ' ← τθ + (1−τ)θ', per update (default 0.005; only with
    /// `target_update = "soft"`).
    pub tau: f32,
    /// Hard copy interval in updates (only with `target_update = "hard"`).
    pub hard_every: u64,
}

impl Default for TargetConfig {
    fn default() -> Self {
        Self {
            update: TargetUpdate::Soft,
            tau: 0.005,
            hard_every: 200,
        }
    }
}

/// The Q networks' and the mixer's optimiser and rate schedule (`[train.optim]`; thesis §3.2.2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimConfig {
    /// Optimiser of the Q networks and the mixer: `adam` (default, thesis §3.2.2) or `rms_prop`
    /// (the release). The Coordinator always uses its own Adam.
    pub kind: Optimizer,
    /// Learning rate of the Q networks' and the mixer's optimiser (default 7e-4, thesis §3.2.2).
    pub lr: f64,
    /// Both learning rates fall linearly from their value to `lr_final_frac ×` it over the
    /// planned updates (`train.env_steps × train.replay.ratio`), then stay there; 1 = constant (thesis).
    pub lr_final_frac: f64,
    /// Fraction of the planned updates after which that fall starts (0 = from the first
    /// update): the rates stay at their value before it.
    pub lr_decay_start: f64,
    /// Weight decay λ of the Q networks' and the mixer's optimiser (default 1e-4, thesis §3.2.2;
    /// 0 = none). The Coordinator has none.
    pub weight_decay: f32,
    /// How `weight_decay` acts: `l2` (default, added to the gradient, the thesis's Adam) or
    /// `decoupled` (AdamW); docs/design.md "Optimiser options".
    pub weight_decay_mode: WeightDecayMode,
    /// Adam's ε (all three optimisers; PyTorch's 1e-8 by default). A larger ε keeps
    /// gradients of noise size from moving weights by ≈ lr.
    pub adam_eps: f32,
    /// Adam's β₂ (all three optimisers; default 0.999, PyTorch's and the thesis's Adam). The
    /// second moment remembers ≈ 1 / (1 − β₂) updates: after a burst of large gradients (an
    /// unclipped loss on rare large rewards) every later step is divided by that burst's size
    /// for as long (docs/design.md "Optimiser options").
    pub adam_beta2: f32,
    /// Polyak averaging of the acting weights: after every update θ̄ ← (1 − τ)θ̄ + τθ, and
    /// acting, evaluation, checkpoints' `policy.bin`, `best/` and the weights broadcast use θ̄
    /// (the online weights keep training). 0 = off: they use θ.
    pub ema_tau: f32,
    /// What θ̄ is used for: `acting` (default: everything above) or `evaluation` (acting keeps
    /// the online weights; only the evaluated and saved policies are the average).
    pub ema_for: EmaFor,
    /// Fraction of the planned updates before which θ̄ follows θ exactly (θ̄ ← θ); the average
    /// runs from there on (0 = from the first update). An average across the updates in which θ
    /// changes solutions is neither solution (docs/design.md "Optimiser options").
    pub ema_start: f64,
    /// Global L2 norm clip of the Q-network and mixer gradients (each group separately).
    pub grad_clip: f32,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            kind: Optimizer::Adam,
            lr: 7e-4,
            lr_final_frac: 1.0,
            lr_decay_start: 0.0,
            weight_decay: 1e-4,
            weight_decay_mode: WeightDecayMode::L2,
            adam_eps: 1e-8,
            adam_beta2: 0.999,
            ema_tau: 0.0,
            ema_for: EmaFor::Acting,
            ema_start: 0.0,
            grad_clip: 10.0,
        }
    }
}

/// The Coordinator's loss and rate (`[train.coord]`; thesis eq. 3.8, §3.2.2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoordTrainConfig {
    /// Learning rate of the Coordinator's Adam (default 8e-5, thesis §3.2.2; 0 = frozen).
    pub lr: f64,
    /// The Coordinator's rate alone also falls, linearly from `lr_decay_start` to
    /// `lr_decay_end` of the planned updates, to `lr_final_frac ×` it (0 = the
    /// Coordinator frozen from there on), on top of `train.optim`'s schedule of both rates. With
    /// argmax listening the Q networks train under one listening pattern only, so L_C's
    /// alternatives are values nothing trained; late in a run that moves the argmax pattern
    /// away from the one the Q networks know (docs/results.md). The defaults (1, 1, 1) leave
    /// the rate alone.
    pub lr_decay_start: f64,
    /// Where the Coordinator's extra fall ends, as a fraction of the planned updates
    /// (default 1; see `lr_decay_start`).
    pub lr_decay_end: f64,
    /// Multiplier the Coordinator's rate reaches at `lr_decay_end` and keeps (default 1 =
    /// no extra fall; 0 = frozen; see `lr_decay_start`).
    pub lr_final_frac: f64,
    /// Alternative masks L_C compares with (thesis eq. 3.8): `optout` (default, each decision
    /// flipped alone, thesis §3.2.1's per-agent refinement), `inverse` or `true`.
    pub loss: CoordLoss,
    /// How a decision's gain enters L_C: `expected` (default, π · gain) or `cross_entropy`
    /// (−ln(1 − π) · gain, whose gradient does not vanish when π saturates).
    pub objective: CoordObjective,
    /// Chunks of each batch the Coordinator loss is computed on (the first k of the random
    /// sample); 0 = all B. Fewer cuts the update's most expensive part — the Coordinator's
    /// BiGRU with gradient — at the price of a noisier L_C (the release trains the
    /// Coordinator on one acting step at a time).
    pub batch: usize,
    /// Weight each agent's gain by w̄_i from the target mixer (`false` = "no weights" ablation).
    pub weights: bool,
    /// Counterfactual masks: the probability that each stored listen decision of a present
    /// pair is flipped before the update (default 0 = the stored masks). The Q networks then
    /// also train on masks the Coordinator did not choose, which L_C's gains compare with
    /// (docs/design.md "Counterfactual masks"; issue 26's candidate causes). The flipped mask
    /// is the update's reference throughout: the Q pass, L_C's gains and its π.
    pub mask_flip: f64,
}

impl Default for CoordTrainConfig {
    fn default() -> Self {
        Self {
            lr: 8e-5,
            lr_decay_start: 1.0,
            lr_decay_end: 1.0,
            lr_final_frac: 1.0,
            loss: CoordLoss::Optout,
            objective: CoordObjective::Expected,
            batch: 0,
            weights: true,
            mask_flip: 0.0,
        }
    }
}

/// Sequence replay: chunks, batches, capacity and ratio (`[train.replay]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// C: steps per replayed sequence chunk.
    pub chunk_len: usize,
    /// B: chunks per update.
    pub batch_size: usize,
    /// Replay capacity in environment steps.
    pub capacity: usize,
    /// No updates before the buffer holds this many environment steps.
    pub warmup_steps: usize,
    /// Updates per environment step (0.02 = one update per 50 env steps).
    pub ratio: f64,
    /// Store the recurrent state at each chunk's start (R2D2); `false` = zeros (release).
    pub stored_state: bool,
    /// Burn-in steps at the start of a chunk (no loss on them).
    pub burn_in: usize,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            chunk_len: 2,
            batch_size: 32,
            capacity: 20_000,
            warmup_steps: 1_000,
            ratio: 0.02,
            stored_state: true,
            burn_in: 0,
        }
    }
}

/// Greedy evaluation during and after training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// Evaluate every this many training episodes (0 = only at the end).
    pub every_episodes: u64,
    /// Episodes per evaluation (default 100), on env seeds derived from `seed + seed_offset`.
    pub episodes: usize,
    /// ε during evaluation (0 = greedy).
    pub epsilon: f32,
    /// Env seeds for evaluation are derived from `seed + seed_offset`, apart from training's.
    pub seed_offset: u64,
    /// Whom agents listen to in evaluation. `coordinator` (the default) is the evaluation docs/design.md "Evaluation and the random floor"
    /// measures; `all` and `none` override the Coordinator's decisions, as a diagnostic of what
    /// those decisions are worth (`comix eval --checkpoint runs/<name> --set eval.listen=all`).
    pub listen: EvalListen,
    /// Keep every evaluation's policy in `runs/<name>/evals/<env steps>/` (as `best/`: config,
    /// policy, the evaluation), so that a dip can be traced after the run (`comix eval
    /// --checkpoint runs/<name>/evals/<env steps> --trace …`); off by default.
    pub keep_policies: bool,
}

/// Whom agents listen to in evaluation ([`EvalConfig::listen`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalListen {
    /// The Coordinator's argmax decisions (thesis §3.2.2).
    #[default]
    Coordinator,
    /// Every present peer, whatever the Coordinator's logits.
    All,
    /// No peer: Q_i = Q_self_i.
    #[serde(rename = "none")]
    Nobody,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            every_episodes: 200,
            episodes: 100,
            epsilon: 0.0,
            seed_offset: 1_000_003,
            listen: EvalListen::Coordinator,
            keep_policies: false,
        }
    }
}

/// Distributed mode: the bus, deadlines and the learner's bookkeeping (ARCHITECTURE.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClusterConfig {
    /// How long an agent waits for its peers' intents of a step, in milliseconds.
    pub step_deadline_ms: u64,
    /// The learner drops chunks produced by a policy older than this many updates.
    pub max_policy_lag: u64,
    /// Publish weights every this many updates.
    pub weights_every: u64,
    /// Learner listen endpoint for the local cluster (`tcp/HOST:PORT`, or `quic/HOST:PORT`
    /// with secrets).
    pub learner_endpoint: String,
    /// A secrets directory (`comix secrets`) every process of the run authenticates with;
    /// `""`: none (the local cluster then makes its own per launch). Flag: `--secrets`.
    pub secrets: String,
    /// The learner writes a `system` metrics record (lag, drops, per-actor steps) this often.
    pub system_log_ms: u64,
    /// Actors keep at most their share of `pace_slack · weights_every / train.replay.ratio` env
    /// steps (plus what their open chunks hold) stepped but not yet taken in by the learner,
    /// then wait for its intake to catch up or for a learner waiting for data; after
    /// `pace_wait_ms` without either they step one more share (actor `pace` module).
    pub pace: bool,
    /// The window in weights versions' worth of the learner's intake (≥ 1): how much data
    /// may wait in the learner's staging queue.
    pub pace_slack: f64,
    /// Longest an actor waits before it steps one more share anyway, in milliseconds (a safety
    /// valve: a learner busy evaluating is simply waited for).
    pub pace_wait_ms: u64,
}

impl Default for ClusterConfig {
    fn default() -> Self {
        Self {
            step_deadline_ms: 50,
            max_policy_lag: 50,
            weights_every: 10,
            learner_endpoint: "tcp/127.0.0.1:7447".into(),
            secrets: String::new(),
            system_log_ms: 5_000,
            pace: true,
            pace_slack: 2.0,
            pace_wait_ms: 10_000,
        }
    }
}

impl Config {
    /// The replay ratio and chunk length of the run's off-policy learner: CoMix's
    /// `train.replay.{ratio, chunk_len}`, ATOC's `atoc.{ratio, chunk_len}` (IC3Net is
    /// on-policy and has none; CoMix's are returned).
    pub fn replay_pace(&self) -> (f64, usize) {
        match self.agent.algo {
            Algo::Atoc => (f64::from(self.atoc.ratio), self.atoc.chunk_len),
            _ => (self.train.replay.ratio, self.train.replay.chunk_len),
        }
    }

    /// Load `path`, apply `--set key=value` overrides, validate. Every problem is reported
    /// together in one [`Error`], naming the file and the key.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, Error> {
        Self::load_noting(path, overrides).map(|(cfg, _)| cfg)
    }

    /// [`Self::load`], also returning one note per old key read under its new name
    /// ([`MOVED`]), for the caller to show.
    pub fn load_noting(path: &Path, overrides: &[String]) -> Result<(Self, Vec<String>), Error> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str_noting(&text, path, overrides)
    }

    /// Parse TOML text (as if read from `origin`), apply overrides, validate.
    pub fn from_toml_str(text: &str, origin: &Path, overrides: &[String]) -> Result<Self, Error> {
        Self::from_toml_str_noting(text, origin, overrides).map(|(cfg, _)| cfg)
    }

    /// [`Self::from_toml_str`], also returning the notes of [`Self::load_noting`].
    pub fn from_toml_str_noting(
        text: &str,
        origin: &Path,
        overrides: &[String],
    ) -> Result<(Self, Vec<String>), Error> {
        let invalid = |problems| Error::Invalid {
            path: origin.to_path_buf(),
            problems,
        };
        let table = parse_table(text, origin)?;
        let mut table = with_base(table, origin, 0)?;
        let (mut notes, mut problems) = (Vec::new(), Vec::new());
        move_old_train_keys(&mut table, &mut notes, &mut problems);
        // Unknown keys of the file, all at once, before the overrides add their own.
        let known = known_keys(&table);
        unknown_keys(&table, &known, &known, "", &mut |key, hint| {
            problems.push(format!("{key}: unknown key{hint}"));
        });
        let mut set_problems = Vec::new();
        for ov in overrides {
            if let Err(p) = apply_override(&mut table, ov, &mut notes) {
                set_problems.push(p);
            }
        }
        let known = known_keys(&table);
        for ov in overrides {
            let key = ov.split_once('=').map_or(ov.as_str(), |(k, _)| k.trim());
            let key = key
                .strip_prefix("train.")
                .and_then(moved)
                .map_or(key.to_string(), |new| format!("train.{new}"));
            if let Some(hint) = unknown_key(&known, &key) {
                set_problems.push(format!("--set {key}: unknown key{hint}"));
            }
        }
        if !set_problems.is_empty() && problems.is_empty() {
            return Err(Error::Overrides {
                problems: set_problems,
            });
        }
        problems.extend(set_problems);
        if !problems.is_empty() {
            return Err(invalid(problems));
        }
        let mut cfg: Config =
            toml::Value::Table(table)
                .try_into()
                .map_err(|e: toml::de::Error| Error::Parse {
                    path: origin.to_path_buf(),
                    message: e.to_string(),
                })?;
        // Per-run Switch starts are one draw for the whole run (every env, actor, evaluation).
        if let EnvConfig::Switch(sw) = &mut cfg.env {
            sw.start_seed.get_or_insert(cfg.seed);
        }
        let problems = cfg.validate();
        if problems.is_empty() {
            Ok((cfg, notes))
        } else {
            Err(invalid(problems))
        }
    }

    /// Every problem of the resolved config, each naming its key; empty = valid.
    pub fn validate(&self) -> Vec<String> {
        let mut r = Rules(self.env.validate());
        r.check(
            !self.name.is_empty()
                && self.name.len() <= 64
                && self
                    .name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_'),
            format!(
                "name: must be 1..=64 characters of [A-Za-z0-9_-], got {:?}",
                self.name
            ),
        );
        self.agent.validate(&mut r);
        self.train.validate(&mut r);
        self.eval.validate(&mut r);
        self.cluster.validate(&mut r);
        let ic = &self.ic3net;
        r.count("ic3net.hidden", ic.hidden, 1, 4096);
        r.count("ic3net.comm_passes", ic.comm_passes, 1, 8);
        r.count("ic3net.detach_gap", ic.detach_gap, 1, 100_000);
        for (key, v, allowed) in [
            ("ic3net.lr", ic.lr, "> 0"),
            ("ic3net.rms_eps", ic.rms_eps, "> 0"),
            ("ic3net.gamma", ic.gamma, "(0, 1]"),
            ("ic3net.value_coef", ic.value_coef, "≥ 0"),
            ("ic3net.entropy_coef", ic.entropy_coef, "≥ 0"),
        ] {
            r.real(key, f64::from(v), &v, allowed);
        }
        let at = &self.atoc;
        r.count("atoc.thought", at.thought, 2, 4096);
        r.check(
            at.thought.is_multiple_of(2),
            format!(
                "atoc.thought: must be even (the channel's two directions are half each), got {}",
                at.thought
            ),
        );
        r.count("atoc.max_collaborators", at.max_collaborators, 1, 63);
        r.count("atoc.group_every", at.group_every, 1, 100_000);
        r.count("atoc.batch_size", at.batch_size, 1, 4096);
        r.count("atoc.chunk_len", at.chunk_len, 1, 1000);
        r.count("atoc.capacity", at.capacity, 1, 100_000_000);
        r.count("atoc.attention_batch", at.attention_batch, 1, 65_536);
        r.count(
            "atoc.attention_capacity",
            at.attention_capacity,
            1,
            10_000_000,
        );
        for (key, v, allowed) in [
            ("atoc.threshold", at.threshold, "[0, 1)"),
            ("atoc.lr", at.lr, "> 0"),
            ("atoc.attention_lr", at.attention_lr, "≥ 0"),
            ("atoc.grad_clip", at.grad_clip, "> 0"),
            ("atoc.gamma", at.gamma, "[0, 1]"),
            ("atoc.tau", at.tau, "(0, 1]"),
            ("atoc.ratio", at.ratio, "> 0"),
            ("atoc.force_initiate", at.force_initiate, "[0, 1]"),
        ] {
            r.real(key, f64::from(v), &v, allowed);
        }
        r.0
    }

    /// The resolved config as TOML (what `comix config show` prints and runs save).
    pub fn to_toml(&self) -> String {
        // Serialising plain structs of numbers, strings and enums cannot fail.
        toml::to_string_pretty(self)
            .unwrap_or_else(|e| format!("# could not serialise config: {e}\n"))
    }

    /// Where this run writes its results.
    pub fn run_dir(&self, root: &Path) -> PathBuf {
        root.join(&self.name)
    }
}

/// Keys that moved from `[train]` into its sections, `(old, new)` below `train.`: files and
/// `--set` overrides with the old names still load, each with a note saying the new name
/// (saved runs' `config.toml` from before the sections resume as they were).
pub const MOVED: &[(&str, &str)] = &[
    ("gamma", "td.gamma"),
    ("n_step", "td.n_step"),
    ("n_step_cut", "td.n_step_cut"),
    ("double_q", "td.double_q"),
    ("bootstrap_truncation", "td.bootstrap_truncation"),
    ("advantage_alpha", "td.advantage_alpha"),
    ("loss", "td.loss"),
    ("huber_delta", "td.huber_delta"),
    ("lambda_q", "td.lambda_q"),
    ("target_update", "target.update"),
    ("target_tau", "target.tau"),
    ("hard_target_every", "target.hard_every"),
    ("optimizer", "optim.kind"),
    ("lr_q", "optim.lr"),
    ("lr_final_frac", "optim.lr_final_frac"),
    ("lr_decay_start", "optim.lr_decay_start"),
    ("weight_decay", "optim.weight_decay"),
    ("weight_decay_mode", "optim.weight_decay_mode"),
    ("adam_eps", "optim.adam_eps"),
    ("ema_tau", "optim.ema_tau"),
    ("grad_clip", "optim.grad_clip"),
    ("lr_coord", "coord.lr"),
    ("coord_lr_decay_start", "coord.lr_decay_start"),
    ("coord_lr_decay_end", "coord.lr_decay_end"),
    ("coord_lr_final_frac", "coord.lr_final_frac"),
    ("coord_loss", "coord.loss"),
    ("coord_batch", "coord.batch"),
    ("coord_weights", "coord.weights"),
    ("chunk_len", "replay.chunk_len"),
    ("batch_size", "replay.batch_size"),
    ("buffer_capacity", "replay.capacity"),
    ("warmup_steps", "replay.warmup_steps"),
    ("replay_ratio", "replay.ratio"),
    ("stored_state", "replay.stored_state"),
    ("burn_in", "replay.burn_in"),
];

/// The new name of a moved `[train]` key (`key` without the `train.` prefix).
fn moved(key: &str) -> Option<&'static str> {
    MOVED
        .iter()
        .find(|(old, _)| *old == key)
        .map(|(_, new)| *new)
}

/// Move every old flat key of the file's `[train]` table into its section, noting each; an old
/// key given beside its new name is a problem (which one was meant is unclear).
/// The most `extends` levels one config may stack (a cycle stops here).
const MAX_EXTENDS: usize = 8;

/// TOML text as a table; a syntax error names `origin`.
fn parse_table(text: &str, origin: &Path) -> Result<toml::Table, Error> {
    text.parse().map_err(|e: toml::de::Error| Error::Parse {
        path: origin.to_path_buf(),
        message: e.to_string(),
    })
}

/// A config's own table laid over the file its top-level `extends = "PATH"` names (relative to
/// the config's directory; the base may itself extend another): what the ablation presets use
/// to be "the CoMix preset with one key changed" (configs/ablations/).
fn with_base(mut table: toml::Table, origin: &Path, depth: usize) -> Result<toml::Table, Error> {
    let Some(base) = table.remove("extends") else {
        return Ok(table);
    };
    let invalid = |problem: String| Error::Invalid {
        path: origin.to_path_buf(),
        problems: vec![problem],
    };
    let toml::Value::String(rel) = base else {
        return Err(invalid(format!(
            "extends: expected the path of a config file, found {base}"
        )));
    };
    if depth >= MAX_EXTENDS {
        return Err(invalid(format!(
            "extends: more than {MAX_EXTENDS} levels of `extends` (a cycle?)"
        )));
    }
    let path = origin.parent().unwrap_or(Path::new(".")).join(&rel);
    let text = std::fs::read_to_string(&path).map_err(|source| Error::Read {
        path: path.clone(),
        source,
    })?;
    let base = with_base(parse_table(&text, &path)?, &path, depth + 1)?;
    Ok(merge_tables(base, table))
}

/// `over` laid on `base`: tables merge key by key, any other value replaces the base's.
fn merge_tables(mut base: toml::Table, over: toml::Table) -> toml::Table {
    for (key, value) in over {
        match (base.remove(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => {
                base.insert(key, toml::Value::Table(merge_tables(b, o)));
            }
            (_, v) => {
                base.insert(key, v);
            }
        }
    }
    base
}

fn move_old_train_keys(
    table: &mut toml::Table,
    notes: &mut Vec<String>,
    problems: &mut Vec<String>,
) {
    let Some(train) = table.get_mut("train").and_then(toml::Value::as_table_mut) else {
        return;
    };
    let old_keys: Vec<String> = train
        .keys()
        .filter(|k| moved(k).is_some())
        .cloned()
        .collect();
    for old in old_keys {
        let (Some(new), Some(value)) = (moved(&old), train.remove(&old)) else {
            continue;
        };
        match insert_path(train, new, value) {
            Ok(false) => notes.push(format!(
                "train.{old} is now train.{new}: read as that (rename it in the file)"
            )),
            Ok(true) => problems.push(format!(
                "train.{old} and train.{new} are both given: {old} is the old name of {new}; keep one"
            )),
            Err(e) => problems.push(format!("train.{old}: {e}")),
        }
    }
}

/// Every key a config can have: the defaults as a table, with the env section of the table's
/// `env.kind` and the keys that are not written when unset.
fn known_keys(table: &toml::Table) -> toml::Table {
    let kind = table
        .get("env")
        .and_then(|e| e.get("kind"))
        .and_then(toml::Value::as_str);
    let mut cfg = Config::default();
    if kind == Some("predator_prey") {
        cfg.env = EnvConfig::PredatorPrey(Default::default());
    }
    let mut known = toml::Table::try_from(&cfg).unwrap_or_default();
    if let (Some(env), EnvConfig::Switch(_)) = (
        known.get_mut("env").and_then(toml::Value::as_table_mut),
        &cfg.env,
    ) {
        env.insert("start_seed".into(), toml::Value::Integer(0));
    }
    known
}

/// Call `report(key, hint)` for every key of `table` that `known` lacks (`hint`: a "did you
/// mean" suffix, or empty).
fn unknown_keys(
    table: &toml::Table,
    known: &toml::Table,
    root: &toml::Table,
    prefix: &str,
    report: &mut dyn FnMut(String, String),
) {
    for (k, v) in table {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match (known.get(k), v) {
            (None, _) => report(path.clone(), suggestion(&all_paths(root, ""), &path)),
            (Some(toml::Value::Table(kt)), toml::Value::Table(vt)) => {
                unknown_keys(vt, kt, root, &path, report);
            }
            _ => {}
        }
    }
}

/// The hint for dotted `key` if `known` lacks it (`None`: the key exists).
fn unknown_key(known: &toml::Table, key: &str) -> Option<String> {
    let mut cur = known;
    let parts: Vec<&str> = key.split('.').collect();
    for (i, part) in parts.iter().enumerate() {
        match cur.get(*part) {
            Some(toml::Value::Table(t)) if i + 1 < parts.len() => cur = t,
            Some(_) if i + 1 == parts.len() => return None,
            _ => return Some(suggestion(&all_paths(known, ""), key)),
        }
    }
    None
}

/// Every dotted leaf path of `table`.
fn all_paths(table: &toml::Table, prefix: &str) -> Vec<String> {
    let mut out = Vec::new();
    for (k, v) in table {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => out.extend(all_paths(t, &path)),
            _ => out.push(path),
        }
    }
    out
}

/// `" (did you mean X?)"` for the known path closest to `key` (Jaro-Winkler on the whole path
/// or on its last part), or empty when none is close.
fn suggestion(paths: &[String], key: &str) -> String {
    let last = |p: &str| p.rsplit('.').next().unwrap_or(p).to_string();
    let score = |p: &String| {
        strsim::jaro_winkler(key, p).max(strsim::jaro_winkler(&last(key), &last(p)) - 0.02)
    };
    paths
        .iter()
        .map(|p| (score(p), p))
        .filter(|(s, _)| *s >= 0.85)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map_or(String::new(), |(_, p)| format!(" (did you mean {p}?)"))
}

/// Set the dotted `path` below `table` to `value`, creating tables on the way; whether a value
/// was already there (it is replaced).
fn insert_path(table: &mut toml::Table, path: &str, value: toml::Value) -> Result<bool, String> {
    let parts: Vec<&str> = path.split('.').collect();
    let (last, parents) = parts.split_last().ok_or_else(|| "empty key".to_string())?;
    let mut cur = table;
    for part in parents {
        let entry = cur
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = entry
            .as_table_mut()
            .ok_or_else(|| format!("`{part}` is not a table"))?;
    }
    Ok(cur.insert(last.to_string(), value).is_some())
}

/// Apply one `key.path=value` override to the raw table (an old `train.` key under its new
/// name, noted). The value is parsed as a TOML value (`3`, `0.5`, `true`, `"gated"`,
/// `[1, 2]`); a bare word that is not valid TOML is taken as a string.
fn apply_override(
    table: &mut toml::Table,
    ov: &str,
    notes: &mut Vec<String>,
) -> Result<(), String> {
    let (key, raw) = ov
        .split_once('=')
        .ok_or_else(|| format!("--set {ov:?}: expected key=value"))?;
    let (key, raw) = (key.trim(), raw.trim());
    if key.is_empty() {
        return Err(format!("--set {ov:?}: empty key"));
    }
    let renamed = key
        .strip_prefix("train.")
        .and_then(moved)
        .map(|new| format!("train.{new}"));
    if let Some(new) = &renamed {
        notes.push(format!("--set {key}: now {new}, read as that"));
    }
    let path = renamed.as_deref().unwrap_or(key);
    insert_path(table, path, parse_value(raw))
        .map(|_| ())
        .map_err(|e| format!("--set {key}: {e}"))
}

fn parse_value(raw: &str) -> toml::Value {
    let doc = format!("v = {raw}");
    match doc.parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}

/// Every problem found, one message each naming its key ([`Config::validate`]).
struct Rules(Vec<String>);

impl Rules {
    fn check(&mut self, ok: bool, msg: String) {
        if !ok {
            self.0.push(msg);
        }
    }

    /// `key` must lie in `allowed`: an interval `"[a, b]"`, `"(a, b]"`, `"[a, b)"`, `"(a, b)"`
    /// or a bound `"> a"`, `"≥ a"`; the message says so with the value.
    fn real(&mut self, key: &str, value: f64, shown: &dyn std::fmt::Display, allowed: &str) {
        if !within(value, allowed) {
            let how = if allowed.starts_with(['[', '(']) {
                "must be in "
            } else {
                "must be "
            };
            self.0.push(format!("{key}: {how}{allowed}, got {shown}"));
        }
    }

    /// `key` must lie in `lo..=hi`.
    fn count(&mut self, key: &str, value: usize, lo: usize, hi: usize) {
        if !(lo..=hi).contains(&value) {
            self.0
                .push(format!("{key}: must be in {lo}..={hi}, got {value}"));
        }
    }

    /// `key` must be ≥ 1.
    fn at_least_one(&mut self, key: &str, value: u64) {
        self.check(value >= 1, format!("{key}: must be ≥ 1"));
    }
}

/// Whether `v` lies in the interval or bound written as text (see [`Rules::real`]).
fn within(v: f64, allowed: &str) -> bool {
    let num = |t: &str| t.trim().parse::<f64>().unwrap_or(f64::NAN);
    if let Some(lo) = allowed.strip_prefix("> ") {
        return v > num(lo);
    }
    if let Some(lo) = allowed.strip_prefix("≥ ") {
        return v >= num(lo);
    }
    let (open_lo, open_hi) = (allowed.starts_with('('), allowed.ends_with(')'));
    let inner = &allowed[1..allowed.len() - 1];
    let Some((lo, hi)) = inner.split_once(',') else {
        return false;
    };
    let (lo, hi) = (num(lo), num(hi));
    let above = if open_lo { v > lo } else { v >= lo };
    let below = if open_hi { v < hi } else { v <= hi };
    above && below
}

/// One rule per row: key, value, what is allowed (see [`Rules::real`]).
macro_rules! reals {
    ($r:expr, $( ($key:literal, $v:expr, $allowed:literal) ),* $(,)?) => {
        $( $r.real($key, f64::from($v), &$v, $allowed); )*
    };
}

impl AgentConfig {
    fn validate(&self, r: &mut Rules) {
        r.count("agent.hidden", self.hidden, 1, 4096);
        r.check(
            !self.own_heads || self.share == Share::All,
            format!(
                "agent.own_heads: only with agent.share = \"all\" (the heads are per agent otherwise), got share = {:?}",
                self.share
            ),
        );
        r.count("agent.coord_hidden", self.coord_hidden, 1, 4096);
        r.count("agent.mixer_hidden", self.mixer_hidden, 1, 1024);
        r.real(
            "agent.mixer_skip",
            f64::from(self.mixer_skip),
            &self.mixer_skip,
            "[0, 100]",
        );
        r.check(
            matches!(self.fe_layers, 2 | 3),
            format!("agent.fe_layers: must be 2 or 3, got {}", self.fe_layers),
        );
        r.check(
            (0.0..=1.0).contains(&self.eps_start) && (0.0..=1.0).contains(&self.eps_end),
            format!(
                "agent.eps_start/eps_end: must be in [0, 1], got {} / {}",
                self.eps_start, self.eps_end
            ),
        );
        reals!(
            r,
            ("agent.gumbel_tau", self.gumbel_tau, "> 0"),
            ("agent.eps_anneal_frac", self.eps_anneal_frac, "[0, 1]"),
            ("agent.eps_ladder", self.eps_ladder, "[0, 64]"),
            ("agent.eps_floor", self.eps_floor, "[0, 1]"),
            ("agent.boltzmann_tau", self.boltzmann_tau, "> 0"),
        );
    }
}

impl TrainConfig {
    fn validate(&self, r: &mut Rules) {
        r.at_least_one("train.env_steps", self.env_steps);
        r.count("train.n_envs", self.n_envs, 1, MAX_ENVS);
        r.at_least_one("train.log_every", self.log_every);
        r.at_least_one("train.checkpoint_every", self.checkpoint_every);
        self.td.validate(r, &self.replay);
        self.target.validate(r);
        self.optim.validate(r);
        self.coord.validate(r);
        self.replay.validate(r);
    }
}

impl TdConfig {
    fn validate(&self, r: &mut Rules, replay: &ReplayConfig) {
        r.check(
            (1..=replay.chunk_len.max(1)).contains(&self.n_step),
            format!(
                "train.td.n_step: must be in 1..=train.replay.chunk_len ({}), got {}",
                replay.chunk_len, self.n_step
            ),
        );
        r.check(
            !self.n_step_cut || self.double_q,
            "train.td.n_step_cut: needs train.td.double_q = true (the cut compares with its argmax)"
                .into(),
        );
        r.check(
            self.target_masks == TargetMasks::Own || self.double_q,
            "train.td.target_masks = \"stored\": needs train.td.double_q = true (step C's masks are the double-Q step's)"
                .into(),
        );
        reals!(
            r,
            ("train.td.gamma", self.gamma, "[0, 1]"),
            ("train.td.huber_delta", self.huber_delta, "> 0"),
            ("train.td.lambda_q", self.lambda_q, "> 0"),
            ("train.td.advantage_alpha", self.advantage_alpha, "[0, 1)"),
            ("train.td.individual", self.individual, "[0, 100]"),
            (
                "train.td.optimistic_weight",
                self.optimistic_weight,
                "(0, 1]"
            ),
        );
    }
}

impl TargetConfig {
    fn validate(&self, r: &mut Rules) {
        r.at_least_one("train.target.hard_every", self.hard_every);
        reals!(r, ("train.target.tau", self.tau, "(0, 1]"));
    }
}

impl OptimConfig {
    fn validate(&self, r: &mut Rules) {
        reals!(
            r,
            ("train.optim.lr", self.lr, "(0, 1)"),
            ("train.optim.lr_final_frac", self.lr_final_frac, "(0, 1]"),
            ("train.optim.lr_decay_start", self.lr_decay_start, "[0, 1)"),
            ("train.optim.weight_decay", self.weight_decay, "≥ 0"),
            ("train.optim.ema_tau", self.ema_tau, "[0, 1]"),
            ("train.optim.ema_start", self.ema_start, "[0, 1)"),
            ("train.optim.adam_eps", self.adam_eps, "(0, 1)"),
            ("train.optim.adam_beta2", self.adam_beta2, "(0, 1)"),
            ("train.optim.grad_clip", self.grad_clip, "> 0"),
        );
    }
}

impl CoordTrainConfig {
    fn validate(&self, r: &mut Rules) {
        reals!(
            r,
            ("train.coord.lr", self.lr, "[0, 1)"),
            ("train.coord.lr_final_frac", self.lr_final_frac, "[0, 1]"),
            ("train.coord.mask_flip", self.mask_flip, "[0, 1]"),
        );
        r.check(
            (0.0..=1.0).contains(&self.lr_decay_start)
                && (self.lr_decay_start..=1.0).contains(&self.lr_decay_end),
            format!(
                "train.coord.lr_decay_start, train.coord.lr_decay_end: must satisfy 0 ≤ start ≤ end ≤ 1, got {} and {}",
                self.lr_decay_start, self.lr_decay_end
            ),
        );
    }
}

impl ReplayConfig {
    /// The replay's sizes agree with each other.
    fn validate(&self, r: &mut Rules) {
        r.count("train.replay.chunk_len", self.chunk_len, 1, 1000);
        r.check(
            self.burn_in < self.chunk_len,
            format!(
                "train.replay.burn_in: must be < chunk_len ({}), got {}",
                self.chunk_len, self.burn_in
            ),
        );
        r.count("train.replay.batch_size", self.batch_size, 1, 4096);
        r.check(
            self.capacity >= self.chunk_len * self.batch_size,
            format!(
                "train.replay.capacity: must hold at least batch_size × chunk_len = {} steps, got {}",
                self.chunk_len * self.batch_size,
                self.capacity
            ),
        );
        r.check(
            self.warmup_steps <= self.capacity,
            format!(
                "train.replay.warmup_steps: must be ≤ capacity ({}), got {}",
                self.capacity, self.warmup_steps
            ),
        );
        reals!(r, ("train.replay.ratio", self.ratio, "(0, 100]"));
    }
}

impl EvalConfig {
    fn validate(&self, r: &mut Rules) {
        r.count("eval.episodes", self.episodes, 1, 100_000);
        reals!(r, ("eval.epsilon", self.epsilon, "[0, 1]"));
    }
}

impl ClusterConfig {
    fn validate(&self, r: &mut Rules) {
        r.check(
            (1..=60_000).contains(&self.step_deadline_ms),
            format!(
                "cluster.step_deadline_ms: must be in 1..=60000, got {}",
                self.step_deadline_ms
            ),
        );
        r.at_least_one("cluster.weights_every", self.weights_every);
        r.at_least_one("cluster.max_policy_lag", self.max_policy_lag);
        r.check(
            self.learner_endpoint.starts_with("tcp/") || self.learner_endpoint.starts_with("quic/"),
            format!(
                "cluster.learner_endpoint: must be a Zenoh TCP or QUIC endpoint like tcp/127.0.0.1:7447, got {:?}",
                self.learner_endpoint
            ),
        );
        r.check(
            self.pace_slack.is_finite() && (1.0..=1000.0).contains(&self.pace_slack),
            format!(
                "cluster.pace_slack: must be in [1, 1000], got {}",
                self.pace_slack
            ),
        );
        r.check(
            (1..=600_000).contains(&self.pace_wait_ms),
            format!(
                "cluster.pace_wait_ms: must be in 1..=600000, got {}",
                self.pace_wait_ms
            ),
        );
        r.check(
            (10..=3_600_000).contains(&self.system_log_ms),
            format!(
                "cluster.system_log_ms: must be in 10..=3600000, got {}",
                self.system_log_ms
            ),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every row of [`MOVED`] names a key the sectioned `[train]` has, and no old name is left
    /// at its top; an old key loads to the value its new name would.
    #[test]
    fn moved_keys_name_real_sections() {
        let shown: toml::Table = Config::default().to_toml().parse().unwrap();
        let train = shown["train"].as_table().unwrap();
        for (old, new) in MOVED {
            let (section, key) = new.split_once('.').unwrap();
            assert!(train[section].get(key).is_some(), "train.{new}");
            assert!(train.get(*old).is_none(), "train.{old}");
        }
        let (old, notes) = Config::from_toml_str_noting(
            "[train]\nn_step = 3\nchunk_len = 6\n",
            Path::new("o.toml"),
            &[],
        )
        .unwrap();
        let new = Config::from_toml_str(
            "[train.td]\nn_step = 3\n[train.replay]\nchunk_len = 6\n",
            Path::new("n.toml"),
            &[],
        )
        .unwrap();
        assert_eq!(old, new);
        assert_eq!(notes.len(), 2, "{notes:?}");
    }

    /// A config that `extends` another is the base with its own keys laid over it, section by
    /// section, through two levels; `--set` still wins; a cycle and a missing base are errors
    /// naming the file.
    #[test]
    fn extends_lays_a_config_over_its_base() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: &str| std::fs::write(dir.path().join(name), text).unwrap();
        write(
            "base.toml",
            "name = \"base\"\nseed = 3\n[env]\nkind = \"switch\"\nhorizon = 77\n\
             [train.td]\nn_step = 4\nadvantage_alpha = 0.5\n",
        );
        write(
            "mid.toml",
            "extends = \"base.toml\"\n[train.td]\nn_step = 2\n",
        );
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        write(
            "sub/top.toml",
            "extends = \"../mid.toml\"\nname = \"top\"\n[agent]\ncomm = false\n",
        );
        let top = dir.path().join("sub/top.toml");
        let cfg = Config::load(&top, &["train.td.advantage_alpha=0.8".into()]).unwrap();
        assert_eq!(cfg.name, "top");
        assert_eq!(cfg.seed, 3);
        assert!(!cfg.agent.comm);
        assert_eq!(cfg.train.td.n_step, 2);
        assert_eq!(cfg.train.td.advantage_alpha, 0.8);
        let EnvConfig::Switch(sw) = &cfg.env else {
            panic!("{:?}", cfg.env)
        };
        assert_eq!(sw.horizon, 77);

        write("a.toml", "extends = \"b.toml\"\n");
        write("b.toml", "extends = \"a.toml\"\n");
        let err = Config::load(&dir.path().join("a.toml"), &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("extends") && err.contains(".toml"), "{err}");
        write("c.toml", "extends = \"nowhere.toml\"\n");
        let err = Config::load(&dir.path().join("c.toml"), &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("nowhere.toml"), "{err}");
        write("d.toml", "extends = 3\n");
        let err = Config::load(&dir.path().join("d.toml"), &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("extends: expected the path"), "{err}");
    }

    /// `agent.algo = "atoc"` reads `[atoc]`; its problems are reported together, each naming
    /// its key, and an unknown key there fails at load.
    #[test]
    fn the_atoc_section_is_validated_once_naming_each_key() {
        let cfg = Config::from_toml_str(
            "[agent]\nalgo = \"atoc\"\n[atoc]\nthought = 16\nforce_initiate = 0.1\n",
            Path::new("a.toml"),
            &[],
        )
        .unwrap();
        assert_eq!(cfg.agent.algo, Algo::Atoc);
        assert_eq!(cfg.agent.algo.name(), "atoc");
        assert_eq!((cfg.atoc.thought, cfg.atoc.force_initiate), (16, 0.1));
        let err = Config::from_toml_str(
            "[atoc]\nthought = 7\nthreshold = 1.0\ntau = 0.0\nforce_initiate = 2.0\n",
            Path::new("b.toml"),
            &[],
        )
        .unwrap_err()
        .to_string();
        for key in [
            "atoc.thought",
            "atoc.threshold",
            "atoc.tau",
            "atoc.force_initiate",
        ] {
            assert!(err.contains(key), "{key}: {err}");
        }
        let err = Config::from_toml_str("[atoc]\nthougth = 8\n", Path::new("c.toml"), &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("atoc.thougth"), "{err}");
    }

    #[test]
    fn own_heads_the_optimistic_weight_and_adams_beta2_are_checked_naming_their_keys() {
        let ok = Config::from_toml_str(
            "[agent]\nshare = \"all\"\nown_heads = true\n[train.td]\noptimistic_weight = 0.25\n",
            Path::new("a.toml"),
            &[],
        )
        .unwrap();
        assert!(ok.agent.own_heads);
        assert_eq!(ok.train.td.optimistic_weight, 0.25);
        assert_eq!(ok.train.td.individual, 0.0, "off by default (the thesis)");
        for (text, key) in [
            ("[agent]\nown_heads = true\n", "agent.own_heads"),
            (
                "[agent]\nshare = \"coord\"\nown_heads = true\n",
                "agent.own_heads",
            ),
            (
                "[train.td]\noptimistic_weight = 0.0\n",
                "train.td.optimistic_weight",
            ),
            (
                "[train.td]\noptimistic_weight = 1.5\n",
                "train.td.optimistic_weight",
            ),
            ("[train.td]\nindividual = -1.0\n", "train.td.individual"),
            (
                "[train.optim]\nadam_beta2 = 1.0\n",
                "train.optim.adam_beta2",
            ),
            (
                "[train.optim]\nadam_beta2 = 0.0\n",
                "train.optim.adam_beta2",
            ),
        ] {
            let err = Config::from_toml_str(text, Path::new("b.toml"), &[])
                .unwrap_err()
                .to_string();
            assert!(err.contains(key), "{text}: {err}");
        }
    }

    #[test]
    fn the_mixer_options_default_to_the_thesis_and_bad_values_name_their_keys() {
        let plain = Config::from_toml_str("", Path::new("a.toml"), &[]).unwrap();
        assert_eq!(plain.agent.mixer_act, MixerAct::Relu);
        let elu = Config::from_toml_str("[agent]\nmixer_act = \"elu\"\n", Path::new("a.toml"), &[])
            .unwrap();
        assert_eq!(elu.agent.mixer_act, MixerAct::Elu);
        let err =
            Config::from_toml_str("[agent]\nmixer_act = \"tanh\"\n", Path::new("b.toml"), &[])
                .unwrap_err()
                .to_string();
        assert!(err.contains("mixer_act") && err.contains("b.toml"), "{err}");
        let err = Config::from_toml_str("[agent]\nmixer_skip = -0.5\n", Path::new("c.toml"), &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("agent.mixer_skip"), "{err}");
    }

    #[test]
    fn switch_start_seed_defaults_to_the_run_seed() {
        let text = "seed = 42\n[env]\nkind = \"switch\"\n";
        let cfg = Config::from_toml_str(text, Path::new("t.toml"), &[]).unwrap();
        let EnvConfig::Switch(sw) = &cfg.env else {
            panic!("switch expected")
        };
        assert_eq!(sw.start_seed, Some(42));
        let over = ["seed=5".to_string(), "env.start_seed=9".to_string()];
        let cfg = Config::from_toml_str(text, Path::new("t.toml"), &over).unwrap();
        let EnvConfig::Switch(sw) = &cfg.env else {
            panic!("switch expected")
        };
        assert_eq!((cfg.seed, sw.start_seed), (5, Some(9)));
        // The resolved config keeps it, so a resumed run draws the same starts.
        let again = Config::from_toml_str(&cfg.to_toml(), Path::new("r.toml"), &[]).unwrap();
        assert_eq!(again, cfg);
    }
}
