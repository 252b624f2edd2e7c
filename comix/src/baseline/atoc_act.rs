//! ATOC's acting step, one for training's E envs and for evaluation (docs/design.md
//! "Baselines"; docs/notebook/2026-12-24-atoc-reconstruction.md §2, §5). For each row (env
//! slot) at step t:
//!
//! 1. the thought h_t = GRU([o_t ; onehot(i)], h_{t−1}) ([`Acting::think`]);
//! 2. the groups in force ([`Acting::regroup`]): when t mod T = 0 the attention unit's p_i on
//!    h_t makes initiators and [`form_groups`] picks their collaborators by proximity; between
//!    decisions the window's groups stay, less the agents that are done (a group whose
//!    initiator is done ends);
//! 3. the channel over the groups and Q_i([h_i ; h̃_i]) ([`Acting::values`]); at a decision
//!    step also Q_i([h_i ; h_i]), the value without communication that ΔQ compares with.
//!
//! Proximity is measured on the env's true cells ([`Proximity`]): on Switch the agents never
//! see each other, so any distance counts and Manhattan distance only ranks the partners; on
//! Predator-Prey an initiator picks within its view window (notebook §5).

use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

use super::atoc::{AtocDims, AtocNet};
use super::atoc_channel::group_slots;
use super::atoc_groups::{Group, Grouping, chebyshev, form_groups, manhattan};
use super::atoc_train::AtocSettings;
use crate::env::{AnyEnv, EnvConfig};
use crate::explore::{ActionSelection, select_actions};
use crate::play::{Chooser, Listening};

/// How far apart two agents are when an initiator picks its collaborators.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Proximity {
    /// Switch: any distance, ranked by Manhattan distance on the true cells (the agents never
    /// observe each other, docs/design.md "Baselines").
    Anywhere,
    /// Predator-Prey: within the view window of radius v (Chebyshev distance ≤ v), ranked by
    /// Chebyshev distance, then Manhattan, then index (notebook §5).
    Window(u32),
}

/// One Chebyshev unit in the composite Predator-Prey distance `chebyshev · TIE + manhattan`
/// (a Manhattan distance on a grid is far below it).
const TIE: u32 = 1 << 16;

impl Proximity {
    /// The notebook's choice for an env kind (§5).
    pub fn of(env: &EnvConfig) -> Self {
        match env {
            EnvConfig::Switch(_) => Self::Anywhere,
            EnvConfig::PredatorPrey(c) => Self::Window(c.view as u32),
        }
    }

    /// The distances `[n·n]` between `cells` and the range [`form_groups`] takes.
    pub fn distances(self, cells: &[(usize, usize)]) -> (Vec<u32>, Option<u32>) {
        match self {
            Self::Anywhere => (manhattan(cells), None),
            Self::Window(v) => {
                let key = chebyshev(cells)
                    .into_iter()
                    .zip(manhattan(cells))
                    .map(|(c, m)| c.saturating_mul(TIE).saturating_add(m.min(TIE - 1)))
                    .collect();
                (key, Some(v.saturating_mul(TIE).saturating_add(TIE - 1)))
            }
        }
    }
}

/// When and how groups form.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroupRule {
    /// m and the threshold (the range comes from [`Self::proximity`]).
    pub grouping: Grouping,
    /// How distance is measured.
    pub proximity: Proximity,
    /// T: the attention unit decides every T steps and the groups hold in between.
    pub every: usize,
}

impl GroupRule {
    /// The rule of `[atoc]` on `env`.
    pub fn new(settings: &AtocSettings, env: &EnvConfig) -> Self {
        Self {
            grouping: Grouping {
                max_collaborators: settings.max_collaborators,
                threshold: settings.threshold,
                range: None,
            },
            proximity: Proximity::of(env),
            every: settings.group_every.max(1),
        }
    }

    /// The longest group among `n` agents (the channel's sequence length).
    pub fn max_len(&self, n: usize) -> usize {
        (self.grouping.max_collaborators + 1).min(n)
    }

    /// The groups of one row at a decision step: attention `p [n]`, `alive [n]`, `cells [n]`.
    pub fn form(&self, p: &[f32], alive: &[bool], cells: &[(usize, usize)]) -> Vec<Group> {
        let (dist, range) = self.proximity.distances(cells);
        let how = Grouping {
            range,
            ..self.grouping
        };
        form_groups(how, p, alive, &dist)
    }
}

/// The window's groups less the agents that are no longer alive; a group whose initiator is
/// done ends (so every stored group still starts at a distinct initiator).
pub fn keep_alive(groups: &[Group], alive: &[bool]) -> Vec<Group> {
    groups
        .iter()
        .filter(|g| alive[g.initiator()])
        .map(|g| Group {
            members: g.members.iter().copied().filter(|&j| alive[j]).collect(),
        })
        .collect()
}

/// The agents' cells of an env (its true positions; see [`Proximity`]).
pub fn agent_cells(env: &AnyEnv) -> Vec<(usize, usize)> {
    match env {
        AnyEnv::Switch(e) => e.positions(),
        AnyEnv::PredatorPrey(e) => e.agent_positions(),
    }
}

/// The groups of one step: per row, and which rows decided anew.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Regrouped {
    /// The groups in force, per row, in the order the channel runs them.
    pub groups: Vec<Vec<Group>>,
    /// Rows where the attention unit decided at this step (t mod T = 0).
    pub decided: Vec<bool>,
}

/// One step's values of R rows, host-side.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Values {
    /// Q_i([h_i ; h̃_i]) `[R, n, A]`.
    pub q: Vec<f32>,
    /// Q_i([h_i ; h_i]) `[R, n, A]`, when asked for (decision steps).
    pub q_alone: Option<Vec<f32>>,
    /// h̃ `[R, n, H]`.
    pub h_tilde: Vec<f32>,
}

/// The acting network with its sizes and group rule: the three phases of a step on host rows.
pub struct Acting<'a> {
    /// The network acting (inference weights).
    pub net: &'a AtocNet,
    /// Its sizes.
    pub dims: AtocDims,
    /// How groups form.
    pub rule: GroupRule,
    /// Where it computes.
    pub device: &'a Device,
}

impl Acting<'_> {
    /// h_t `[R, n, H]` from `obs [R, n, d]` and the state before it `before [R, n, H]`.
    pub fn think(&self, obs: &[f32], before: &[f32]) -> Vec<f32> {
        let AtocDims {
            n_agents: n,
            obs_dim: d,
            thought: h,
            ..
        } = self.dims;
        let rows = obs.len() / (n * d);
        let out = self.net.thought(
            self.tensor(obs.to_vec(), [rows, n, d]),
            self.tensor(before.to_vec(), [rows, n, h]),
        );
        host(out)
    }

    /// The groups in force at steps `t [R]` (per row): new ones where t mod T = 0 from the
    /// attention on `h [R, n, H]`, with `alive [R·n]` and `cells [R][n]`; elsewhere `kept`
    /// less the agents that are done. `forced [R·n]`: agents that initiate at a decision
    /// whatever their p (training's forced initiation); they pick after the others.
    pub fn regroup(
        &self,
        h: &[f32],
        alive: &[bool],
        cells: &[Vec<(usize, usize)>],
        t: &[usize],
        kept: &[Vec<Group>],
        forced: Option<&[bool]>,
    ) -> Regrouped {
        let n = self.dims.n_agents;
        let rows = t.len();
        let decided: Vec<bool> = t.iter().map(|&s| s % self.rule.every == 0).collect();
        let p = decided.iter().any(|&d| d).then(|| {
            let h = self.tensor(h.to_vec(), [rows, n, self.dims.thought]);
            let mut p = host(self.net.attention(h)); // [R, n]
            // Just above the threshold: a forced initiator picks after every chosen one.
            let above = self.rule.grouping.threshold.next_up();
            for (p, _) in p.iter_mut().zip(forced.unwrap_or(&[])).filter(|(_, f)| **f) {
                *p = p.max(above);
            }
            p
        });
        let groups = (0..rows)
            .map(|r| {
                let alive = &alive[r * n..(r + 1) * n];
                match &p {
                    Some(p) if decided[r] => {
                        self.rule.form(&p[r * n..(r + 1) * n], alive, &cells[r])
                    }
                    _ => keep_alive(&kept[r], alive),
                }
            })
            .collect();
        Regrouped { groups, decided }
    }

    /// Q with the channel over `groups` (and without it when `alone`), from `h [R, n, H]`.
    pub fn values(&self, h: &[f32], groups: &[Vec<Group>], alone: bool) -> Values {
        let n = self.dims.n_agents;
        let rows = groups.len();
        let h = self.tensor(h.to_vec(), [rows, n, self.dims.thought]);
        let slots = group_slots(groups, n, self.rule.max_len(n), self.device);
        let h_tilde = self.net.integrate(h.clone(), &slots);
        let q = self.net.q(h.clone(), h_tilde.clone());
        Values {
            q: host(q),
            q_alone: alone.then(|| host(self.net.q(h.clone(), h))),
            h_tilde: host(h_tilde),
        }
    }

    fn tensor<const D: usize>(&self, v: Vec<f32>, shape: [usize; D]) -> Tensor<D> {
        Tensor::from_data(TensorData::new(v, shape), self.device)
    }
}

/// Floats of one agent's announcement for one row: `[h (H) ; p ; cell row ; cell column]`
/// (docs/design.md "ATOC through the cluster"). p is the attention unit's where the row
/// decides at that state (t mod T = 0; a forced initiator's just above the threshold), 0
/// elsewhere.
pub fn announcement_len(thought: usize) -> usize {
    thought + 3
}

impl Acting<'_> {
    /// The announcements `[R, n, H + 3]` of R rows: thoughts `h [R, n, H]` at steps `t [R]`,
    /// cells `[R][n]`, `forced [R·n]` as in [`Self::regroup`].
    pub fn announce(
        &self,
        h: &[f32],
        t: &[usize],
        cells: &[Vec<(usize, usize)>],
        forced: Option<&[bool]>,
    ) -> Vec<f32> {
        let (n, hw) = (self.dims.n_agents, self.dims.thought);
        let rows = t.len();
        let decided: Vec<bool> = t.iter().map(|&s| s % self.rule.every == 0).collect();
        let p = decided.iter().any(|&d| d).then(|| {
            let mut p = host(self.net.attention(self.tensor(h.to_vec(), [rows, n, hw])));
            let above = self.rule.grouping.threshold.next_up();
            for (p, _) in p.iter_mut().zip(forced.unwrap_or(&[])).filter(|(_, f)| **f) {
                *p = p.max(above);
            }
            p
        });
        let len = announcement_len(hw);
        let mut out = vec![0.0f32; rows * n * len];
        for r in 0..rows {
            for (j, &(row, col)) in cells[r].iter().enumerate().take(n) {
                let (k, o) = (r * n + j, (r * n + j) * len);
                out[o..o + hw].copy_from_slice(&h[k * hw..(k + 1) * hw]);
                if let Some(p) = p.as_ref().filter(|_| decided[r]) {
                    out[o + hw] = p[k];
                }
                (out[o + hw + 1], out[o + hw + 2]) = (row as f32, col as f32);
            }
        }
        out
    }
}

/// One row's groups from the announcements heard (`heard [n, H + 3]`, [`Acting::announce`]'s
/// layout): `present [n]` alive and heard, `alive [n]`. Where the row `decides`, the groups
/// form among the present agents from their announced p and cells; elsewhere the attention
/// window's groups `kept` stay, less the agents done. Returns the window's groups and those
/// in force at this step: the window's less the agents not heard now (in no group, so their
/// h̃ is their own h). With every announcement heard both equal [`Acting::regroup`]'s.
pub fn heard_groups(
    rule: &GroupRule,
    heard: &[f32],
    thought: usize,
    alive: &[bool],
    present: &[bool],
    decides: bool,
    kept: &[Group],
) -> (Vec<Group>, Vec<Group>) {
    let len = announcement_len(thought);
    let n = alive.len();
    if decides {
        let at = |j: usize, k: usize| heard[j * len + thought + k];
        // An absent agent is not alive to the rule: it neither initiates nor is picked.
        let p: Vec<f32> = (0..n)
            .map(|j| if present[j] { at(j, 0) } else { 0.0 })
            .collect();
        let cells: Vec<(usize, usize)> = (0..n).map(|j| (cell(at(j, 1)), cell(at(j, 2)))).collect();
        let window = rule.form(&p, present, &cells);
        (window.clone(), window)
    } else {
        let window = keep_alive(kept, alive);
        let now = keep_alive(&window, present);
        (window, now)
    }
}

/// A cell coordinate as announced (a float; anything not a small whole number is 0 or
/// saturates, so a peer's garbage only moves distances).
fn cell(x: f32) -> usize {
    if x.is_finite() && x >= 0.0 {
        x.min(65_535.0) as usize
    } else {
        0
    }
}

/// ΔQ of each group of one row at a decision step: (a), the label, mean_j max_a Q([h_j ; h̃_j])
/// − mean_j max_a Q([h_j ; h_j]) (docs/design.md "Baselines"); (b), a diagnostic closer to the
/// paper's one critic with two actions, mean_j Q([h_j ; h̃_j])(a_j) − Q([h_j ; h̃_j])(ā_j) with
/// a_j, ā_j the argmax with and without communication (≥ 0; notebook §5 item 4). `q`,
/// `q_alone` `[n, A]`.
pub fn delta_q(groups: &[Group], q: &[f32], q_alone: &[f32], a: usize) -> (Vec<f32>, Vec<f32>) {
    let n = q.len() / a;
    let row = |v: &[f32], j: usize| v[j * a..(j + 1) * a].to_vec();
    let best = |v: &[f32]| v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let comm_max: Vec<f32> = (0..n).map(|j| best(&row(q, j))).collect();
    let alone_max: Vec<f32> = (0..n).map(|j| best(&row(q_alone, j))).collect();
    let comm_at_alone: Vec<f32> = (0..n)
        .map(|j| q[j * a + crate::model::argmax_first(&row(q_alone, j))])
        .collect();
    (
        super::atoc_channel::group_delta_q(groups, &comm_max, &alone_max),
        super::atoc_channel::group_delta_q(groups, &comm_max, &comm_at_alone),
    )
}

/// Who heard whom in one row `[n·n]`: i ≠ k, both in a common group.
pub fn shared_group(groups: &[Group], n: usize) -> Vec<bool> {
    let mut heard = vec![false; n * n];
    for g in groups {
        for &i in &g.members {
            for &k in &g.members {
                if i != k {
                    heard[i * n + k] = true;
                }
            }
        }
    }
    heard
}

/// The listening figures of one row: pairs i ≠ k, both alive, in a common group ([`shared_group`]
/// `heard [n·n]`), of all ordered pairs of distinct alive agents.
pub fn listening(heard: &[bool], alive: &[bool]) -> Listening {
    let n = alive.len();
    let (mut listened, mut alive_pairs) = (0u64, 0u64);
    for i in 0..n {
        for k in 0..n {
            if i != k && alive[i] && alive[k] {
                alive_pairs += 1;
                listened += u64::from(heard[i * n + k]);
            }
        }
    }
    Listening {
        listened,
        alive_pairs,
    }
}

/// ATOC playing one env for evaluation (`comix eval`, the run's evaluations): greedy moves on
/// Q (ε-greedy with `eval.epsilon > 0`) and the attention unit's thresholded decisions, the
/// same step as training's ([`Acting`]).
pub struct AtocChooser {
    net: AtocNet,
    dims: AtocDims,
    rule: GroupRule,
    device: Device,
    how: ActionSelection,
    rng: Xoshiro256PlusPlus,
    /// The thought state before this step's thought `[1, n, H]`.
    before: Vec<f32>,
    groups: Vec<Group>,
    t: usize,
    cells: Vec<(usize, usize)>,
    heard: Vec<bool>,
}

impl AtocChooser {
    /// The chooser of `net`; ε's draws seeded from `seed`.
    pub fn new(
        net: AtocNet,
        dims: AtocDims,
        rule: GroupRule,
        epsilon: f32,
        seed: u64,
        device: &Device,
    ) -> Self {
        let n = dims.n_agents;
        Self {
            net,
            dims,
            rule,
            device: device.clone(),
            how: if epsilon > 0.0 {
                ActionSelection::EpsilonGreedy(epsilon)
            } else {
                ActionSelection::Greedy
            },
            rng: Xoshiro256PlusPlus::seed_from_u64(seed ^ 0xA70C),
            before: vec![0.0; n * dims.thought],
            groups: Vec::new(),
            t: 0,
            cells: vec![(0, 0); n],
            heard: vec![false; n * n],
        }
    }
}

impl Chooser for AtocChooser {
    fn start_episode(&mut self) {
        self.before.iter_mut().for_each(|x| *x = 0.0);
        self.groups.clear();
        self.t = 0;
    }

    fn needs_cells(&self) -> bool {
        true
    }

    fn see_cells(&mut self, cells: &[(usize, usize)]) {
        self.cells = cells.to_vec();
    }

    fn choose(&mut self, obs: &[f32], done: &[bool], actions: &mut [usize]) -> Listening {
        let n = self.dims.n_agents;
        let alive: Vec<bool> = done.iter().map(|&d| !d).collect();
        let act = Acting {
            net: &self.net,
            dims: self.dims,
            rule: self.rule,
            device: &self.device,
        };
        let h = act.think(obs, &self.before);
        let cells = std::slice::from_ref(&self.cells);
        let kept = std::slice::from_ref(&self.groups);
        let mut g = act.regroup(&h, &alive, cells, &[self.t], kept, None);
        let v = act.values(&h, &g.groups, false);
        select_actions(
            &v.q,
            self.dims.n_actions,
            n,
            &alive,
            self.how,
            &mut self.rng,
            actions,
        );
        self.groups = g.groups.swap_remove(0);
        self.before = h;
        self.t += 1;
        self.heard = shared_group(&self.groups, n);
        listening(&self.heard, &alive)
    }

    fn listen_matrix(&self) -> Option<&[bool]> {
        Some(&self.heard)
    }
}

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    crate::model::to_vec(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn switch_ranks_anywhere_and_predator_prey_within_the_window() {
        let cells = [(0, 0), (3, 0), (2, 2), (9, 9)];
        let (d, range) = Proximity::Anywhere.distances(&cells);
        assert_eq!(range, None);
        assert_eq!(&d[..4], &[0, 3, 4, 18]);
        let (d, range) = Proximity::Window(3).distances(&cells);
        let r = range.unwrap();
        // Agent 1 (Chebyshev 3) and 2 (Chebyshev 2) are in agent 0's window, agent 3 is not.
        assert!(d[1] <= r && d[2] <= r && d[3] > r);
        // Agent 2 is nearer by Chebyshev though farther by Manhattan.
        assert!(d[2] < d[1]);
        // Equal Chebyshev: Manhattan breaks the tie ((1,1) is 2 away, (1,0) 1).
        let (d, _) = Proximity::Window(3).distances(&[(0, 0), (1, 1), (1, 0)]);
        assert!(d[2] < d[1]);
        // The rule forms the groups with that range: agent 0 takes 2 then 1, never 3.
        let rule = GroupRule {
            grouping: Grouping {
                max_collaborators: 3,
                threshold: 0.5,
                range: None,
            },
            proximity: Proximity::Window(3),
            every: 15,
        };
        let groups = rule.form(&[0.9, 0.1, 0.1, 0.1], &[true; 4], &cells);
        assert_eq!(
            groups,
            vec![Group {
                members: vec![0, 2, 1]
            }]
        );
        assert_eq!(rule.max_len(4), 4);
        assert_eq!(rule.max_len(2), 2);
    }

    #[test]
    fn regrouping_decides_every_t_steps_and_forced_agents_initiate() {
        let dims = AtocDims {
            n_agents: 3,
            obs_dim: 5,
            n_actions: 5,
            thought: 4,
        };
        let device = crate::model::default_device();
        let net = AtocNet::new(dims, 2, &device);
        let rule = |threshold| GroupRule {
            grouping: Grouping {
                max_collaborators: 1,
                threshold,
                range: None,
            },
            proximity: Proximity::Anywhere,
            every: 3,
        };
        let act = |threshold| Acting {
            net: &net,
            dims,
            rule: rule(threshold),
            device: &device,
        };
        let h = vec![0.1f32; 2 * 3 * 4];
        let cells = vec![vec![(0, 0), (1, 0), (5, 0)]; 2];
        let kept = vec![
            vec![Group {
                members: vec![2, 0]
            }];
            2
        ];
        // Nobody's p is above 0.999: row 0 (t = 3) decides and forms nothing, row 1 (t = 4)
        // keeps its group less the done agent 0.
        let alive = [true, true, true, false, true, true];
        let g = act(0.999).regroup(&h, &alive, &cells, &[3, 4], &kept, None);
        assert_eq!(g.decided, vec![true, false]);
        assert_eq!(g.groups, vec![vec![], vec![Group { members: vec![2] }]]);
        // Forcing agent 1 of row 0 (and agent 2 of row 1, which does not decide).
        let forced = [false, true, false, false, false, true];
        let g = act(0.999).regroup(&h, &alive, &cells, &[3, 4], &kept, Some(&forced));
        assert_eq!(
            g.groups[0],
            vec![Group {
                members: vec![1, 0]
            }]
        );
        assert_eq!(g.groups[1], vec![Group { members: vec![2] }]);
        // All of row 0 forced: three initiators, tied just above the threshold, by index.
        let all = [true, true, true, false, false, false];
        let g = act(0.999).regroup(&h, &alive, &cells, &[0, 4], &kept, Some(&all));
        let initiators: Vec<usize> = g.groups[0].iter().map(Group::initiator).collect();
        assert_eq!(initiators, vec![0, 1, 2]);
    }

    #[test]
    fn kept_groups_lose_done_members_and_end_with_their_initiator() {
        let groups = vec![
            Group {
                members: vec![0, 1, 2],
            },
            Group {
                members: vec![3, 1],
            },
        ];
        let kept = keep_alive(&groups, &[true, false, true, false]);
        assert_eq!(
            kept,
            vec![Group {
                members: vec![0, 2]
            }]
        );
        let heard = shared_group(&kept, 4);
        assert!(heard[2] && heard[2 * 4] && !heard[1] && !heard[0]);
        // Of the alive agents 0, 2 (and 3, in no group): 2 of 6 ordered pairs listen.
        let l = listening(&heard, &[true, false, true, true]);
        assert_eq!((l.listened, l.alive_pairs), (2, 6));
    }

    #[test]
    fn delta_q_compares_the_best_value_with_and_without_the_channel() {
        // Two agents, three moves; one group of both.
        let q = [1.0, 3.0, 0.0, 2.0, 0.0, 0.5];
        let alone = [2.0, 0.0, 0.0, 0.0, 0.0, 4.0];
        let group = [Group {
            members: vec![0, 1],
        }];
        let (a, b) = delta_q(&group, &q, &alone, 3);
        // (a): mean(3, 2) − mean(2, 4) = −0.5; (b): mean(3 − 1, 2 − 0.5) = 1.75.
        assert_eq!(a, vec![-0.5]);
        assert_eq!(b, vec![1.75]);
    }
}
