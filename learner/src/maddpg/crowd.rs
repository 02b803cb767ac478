//! A critic that reads the crowd as a set (`critic_architecture = "deep-sets"`; deep sets,
//! Zaheer et al. 2017): `Q_i = ρ(Σ_j φ(b_j, c_i), c_i)`, `b_j` one observed bystander's row
//! and `c_i` the rest of what critic i reads (its bodyguard's and the VIP's state, the
//! teammates' positions, the actions). The residual threat is a sum over bystanders of what
//! each one's distance and cover make of it, which a sum over bystanders can hold at any
//! count and order; a flat layer has to learn it once per slot of the nearest-first list.
//! Fitted by regression to the Monte-Carlo returns of the same steps, this form explained
//! 53–58% of the held-out return's variance against 40–47% for the flat critic's inputs and
//! widths; trained as the critic, it fitted a little better and trained no better team
//! (docs/results/notes.md, hypothesis 14).
//!
//! Through autograd, not the hand-written backward pass of `stack.rs`: it is on trial, and
//! would be written out only once it earns its place. Its parameters still live in a `Nets`
//! stack (`[A, out, in]`, tied copies when shared), so Adam, the targets and checkpoints are
//! the flat critic's.

use super::stack::Layout;
use proto::config::Scenario;
use tch::{Kind, Tensor};

/// Features of one bystander row: its position − own and velocity as observed, its
/// position − VIP's, and that distance.
const BYSTANDER_FEATURES: usize = 7;

/// Where a bodyguard's observation holds what the crowd critic reads, and what it builds.
#[derive(Debug, Clone)]
pub(crate) struct CrowdView {
    agents: i64,
    obs_dim: i64,
    act_dim: i64,
    /// The first bystander column and the bystanders observed.
    bystanders_at: i64,
    bystanders: i64,
    /// Context with the teammates' velocities and actions (MADDPG) or the own action only.
    global: bool,
}

impl CrowdView {
    pub(crate) fn new(scenario: &Scenario, global: bool) -> anyhow::Result<CrowdView> {
        let agents = scenario.bodyguards as i64;
        Ok(CrowdView {
            agents,
            obs_dim: scenario.obs_dim() as i64,
            act_dim: scenario.act_dim() as i64,
            bystanders_at: 8 + 2 * (agents - 1),
            bystanders: scenario.observation.nearest_bystanders as i64,
            global,
        })
    }

    /// Width of the context row.
    fn context_width(&self) -> i64 {
        let own = self.obs_dim - 4 * self.bystanders;
        if self.global {
            own + 2 * (self.agents - 1) + self.agents * self.act_dim
        } else {
            own + self.act_dim
        }
    }

    /// The parameter stack: `φ` (two layers of `hidden` over a bystander row and the context),
    /// the sum, then `ρ` (one layer of `hidden` over the sum and the context, then `heads`).
    pub(crate) fn layout(&self, hidden: usize, heads: usize) -> Layout {
        let (a, h, c) = (self.agents, hidden as i64, self.context_width());
        let f = BYSTANDER_FEATURES as i64;
        let fan = |n: i64| n as usize;
        let tensors = vec![
            ("phi.0.weight.bystander".to_string(), [a, h, f], fan(f + c)),
            ("phi.0.weight.context".into(), [a, h, c], fan(f + c)),
            ("phi.0.bias".into(), [a, h, 1], fan(f + c)),
            ("phi.1.weight".into(), [a, h, h], fan(h)),
            ("phi.1.bias".into(), [a, h, 1], fan(h)),
            ("rho.0.weight.sum".into(), [a, h, h], fan(h + c)),
            ("rho.0.weight.context".into(), [a, h, c], fan(h + c)),
            ("rho.0.bias".into(), [a, h, 1], fan(h + c)),
            ("rho.1.weight".into(), [a, heads as i64, h], fan(h)),
            ("rho.1.bias".into(), [a, heads as i64, 1], fan(h)),
        ];
        // The reference clips each variable; the split first layers are one variable each.
        let clip_groups = vec![0..2, 2..3, 3..4, 4..5, 5..7, 7..8, 8..9, 9..10];
        Layout { agents: self.agents as usize, tensors, clip_groups }
    }

    /// Every critic's input from the team's sample-major `obs` `[B, A, obs_dim]` and `act`
    /// `[B, A, act_dim]`, with agent i's own action replaced by `own`'s where given: bystander
    /// rows `[A, B, K, 7]` and context rows `[A, B, c]`. A global critic reads the team from
    /// its own agent on, cyclically, as the shared flat critic does.
    pub(crate) fn inputs(&self, obs: &Tensor, act: &Tensor, own: Option<&Tensor>) -> (Tensor, Tensor) {
        let (a, k) = (self.agents, self.bystanders);
        let (mut rows, mut contexts) = (Vec::new(), Vec::new());
        for i in 0..a {
            let o = obs.select(1, i);
            let b = o.size()[0];
            let own_minus_vip = o.narrow(1, 2, 2);
            let crowd = o.narrow(1, self.bystanders_at, 4 * k).view([b, k, 4]);
            let from_vip = crowd.narrow(2, 0, 2) + own_minus_vip.unsqueeze(1);
            let distance = from_vip.square().sum_dim_intlist(&[2i64][..], true, None::<Kind>).sqrt();
            rows.push(Tensor::cat(&[crowd, from_vip, distance], 2));
            let after = self.bystanders_at + 4 * k;
            let mut context =
                vec![o.narrow(1, 0, self.bystanders_at), o.narrow(1, after, self.obs_dim - after)];
            let action = |j: i64| match own {
                Some(own) if j == i => own.select(1, j),
                _ => act.select(1, j),
            };
            if self.global {
                let team: Vec<i64> = (0..a).map(|r| (i + r) % a).collect();
                context.extend(team[1..].iter().map(|&j| obs.select(1, j).narrow(1, 0, 2)));
                context.extend(team.iter().map(|&j| action(j)));
            } else {
                context.push(action(i));
            }
            contexts.push(Tensor::cat(&context, 1));
        }
        (Tensor::stack(&rows, 0), Tensor::stack(&contexts, 0))
    }

    /// Q `[A, heads, B]` (the unsliced stack layout) of the sample-major team `obs` and the
    /// actions `act` in the stack layout `[A, act_dim, B]`.
    pub(crate) fn q(&self, params: &[Tensor], obs: &Tensor, act: &Tensor) -> Tensor {
        let (rows, context) = self.inputs(obs, &act.permute([2, 0, 1]), None);
        forward(params, (&rows, &context)).permute([0, 2, 1])
    }

    /// Q `[A, heads, B]` of the batch's sample-major `team` (observations, actions), and the
    /// gradient of `Σ_i mean_b ‖Q_i − y_i‖²` for each of `params`.
    pub(crate) fn fit(
        &self,
        params: &[Tensor],
        team: (&Tensor, &Tensor),
        y: &Tensor,
    ) -> (Tensor, Vec<Tensor>) {
        tch::with_grad(|| {
            let leaves: Vec<Tensor> = params.iter().map(|p| p.detach().set_requires_grad(true)).collect();
            let (rows, context) = self.inputs(team.0, team.1, None);
            let q = forward(&leaves, (&rows, &context)).permute([0, 2, 1]);
            let loss = (&q - y).square().sum(q.kind()) / q.size()[2] as f64;
            let grads = Tensor::run_backward(&[loss], &leaves, false, false);
            (q.detach(), grads)
        })
    }

    /// `Q_i(o, a_1..own_i..a_N)` `[A, heads, B]`, the given `team` with each agent's own
    /// action from `own` (stack layout `[A, act_dim, B]`), and the policy gradient's
    /// `∂(−mean_b Σ_heads Q_i)/∂own_i` in the same layout as `own`.
    pub(crate) fn own_action_gradient(
        &self,
        params: &[Tensor],
        team: (&Tensor, &Tensor),
        own: &Tensor,
    ) -> (Tensor, Tensor) {
        tch::with_grad(|| {
            let own = own.permute([2, 0, 1]).detach().set_requires_grad(true);
            let (rows, context) = self.inputs(team.0, team.1, Some(&own));
            let q = forward(params, (&rows, &context)).permute([0, 2, 1]);
            let objective = q.sum(q.kind()) * (-1.0 / q.size()[2] as f64);
            let d_own = Tensor::run_backward(&[objective], &[&own], false, false);
            (q.detach(), d_own[0].permute([1, 2, 0]).contiguous())
        })
    }
}

/// `Q`, `[A, B, heads]`, of the critic with `params` (in `CrowdView::layout`'s order) on
/// `inputs`' bystander rows and context.
pub(crate) fn forward(params: &[Tensor], (rows, context): (&Tensor, &Tensor)) -> Tensor {
    let size = rows.size();
    let (a, b, k) = (size[0], size[1], size[2]);
    // `x·Wᵀ + b` for a stack `x` `[A, n, in]`, `W` `[A, out, in]`, `b` `[A, out, 1]`.
    let linear = |x: &Tensor, w: &Tensor| x.bmm(&w.transpose(1, 2));
    let bias = |p: &Tensor| p.transpose(1, 2);
    let per_sample = linear(context, &params[1]) + bias(&params[2]);
    let first = linear(&rows.view([a, b * k, -1]), &params[0]).view([a, b, k, -1]) + per_sample.unsqueeze(2);
    let second = (linear(&first.relu().view([a, b * k, -1]), &params[3]) + bias(&params[4])).relu();
    let crowd = second.view([a, b, k, -1]).sum_dim_intlist(&[2i64][..], false, None::<Kind>);
    let hidden = (linear(&crowd, &params[5]) + linear(context, &params[6]) + bias(&params[7])).relu();
    linear(&hidden, &params[8]) + bias(&params[9])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::maddpg::stack::Nets;
    use crate::maddpg::MaddpgConfig;
    use rand::SeedableRng as _;
    use tch::Device;

    fn random(shape: &[i64], seed: i64) -> Tensor {
        tch::manual_seed(seed);
        Tensor::rand(shape, (Kind::Float, Device::Cpu)) * 2.0 - 1.0
    }

    /// The critic's value of a team does not depend on the order its bystanders are listed in,
    /// and does depend on where they are.
    #[test]
    fn the_crowd_is_a_set() {
        let scenario = Scenario::default();
        let view = CrowdView::new(&scenario, true).unwrap();
        let layout = view.layout(16, 1);
        let hp = MaddpgConfig::default();
        let nets =
            Nets::new(layout, &mut rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(3), &hp, Device::Cpu);
        let (a, o, u, k) = (view.agents, view.obs_dim, view.act_dim, view.bystanders);
        let (obs, act) = (random(&[5, a, o], 1), random(&[5, a, u], 2));
        let (rows, context) = view.inputs(&obs, &act, None);
        let q = forward(&nets.views, (&rows, &context));
        assert_eq!(q.size(), [a, 5, 1]);
        // Reverse every bodyguard's list of bystanders.
        let order: Vec<i64> = (0..view.bystanders_at)
            .chain((0..k).rev().flat_map(|j| (0..4).map(move |c| view.bystanders_at + 4 * j + c)))
            .chain(view.bystanders_at + 4 * k..o)
            .collect();
        let reordered = obs.index_select(2, &Tensor::from_slice(&order));
        let (rows, context) = view.inputs(&reordered, &act, None);
        let q_reordered = forward(&nets.views, (&rows, &context));
        assert!(f64::try_from((&q - &q_reordered).abs().max()).unwrap() < 1e-5);
        let moved =
            &obs + Tensor::zeros_like(&obs).index_fill(2, &Tensor::from_slice(&[view.bystanders_at]), 0.3);
        let (rows, context) = view.inputs(&moved, &act, None);
        assert!(f64::try_from((&q - forward(&nets.views, (&rows, &context))).abs().max()).unwrap() > 1e-4);
    }

    /// The policy gradient's own-action gradient, in the stack layout, against a central
    /// difference of the critics' objective, with the teammates' actions the replay's or the
    /// actors' own (`teammate_actions = "current"`), held fixed either way.
    #[test]
    fn the_own_action_gradient_is_the_objectives() {
        let scenario = Scenario::default();
        let view = CrowdView::new(&scenario, true).unwrap();
        let nets = Nets::new(
            view.layout(16, 2),
            &mut rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(4),
            &MaddpgConfig::default(),
            Device::Cpu,
        );
        let (a, o, u, b) = (view.agents, view.obs_dim, view.act_dim, 6);
        let obs = random(&[b, a, o], 7).to_kind(Kind::Double);
        let own = random(&[a, u, b], 9).to_kind(Kind::Double); // stack layout
        let params: Vec<Tensor> = nets.views.iter().map(|p| p.to_kind(Kind::Double)).collect();
        let replayed = random(&[b, a, u], 8).to_kind(Kind::Double);
        for act in [replayed, own.permute([2, 0, 1]).contiguous()] {
            let (_, d_own) = view.own_action_gradient(&params, (&obs, &act), &own);
            let objective = |own: &Tensor| {
                let (rows, context) = view.inputs(&obs, &act, Some(&own.permute([2, 0, 1])));
                f64::try_from(forward(&params, (&rows, &context)).sum(Kind::Double)).unwrap()
                    * (-1.0 / b as f64)
            };
            for (agent, action, sample) in [(0, 1, 0), (1, 3, 2), (2, 6, 5)] {
                let step = Tensor::zeros_like(&own);
                let _ = step.get(agent).get(action).get(sample).fill_(1e-6);
                let numeric = (objective(&(&own + &step)) - objective(&(&own - &step))) / 2e-6;
                let analytic = f64::try_from(d_own.get(agent).get(action).get(sample)).unwrap();
                assert!(
                    (numeric - analytic).abs() < 1e-6,
                    "{agent} {action} {sample}: {numeric} against {analytic}"
                );
            }
        }
    }

    /// Critic i reads its own action from `own` and the teammates' from the batch; a local
    /// critic reads no teammate's action at all.
    #[test]
    fn own_actions_replace_the_batchs_for_their_agent_only() {
        let scenario = Scenario::default();
        let (a, o, u) = (scenario.bodyguards as i64, scenario.obs_dim() as i64, scenario.act_dim() as i64);
        let (obs, act, own) = (random(&[4, a, o], 4), random(&[4, a, u], 5), random(&[4, a, u], 6));
        for global in [true, false] {
            let view = CrowdView::new(&scenario, global).unwrap();
            let (_, context) = view.inputs(&obs, &act, Some(&own));
            let width = context.size()[2];
            for i in 0..a {
                // The own action ends a local context and starts a global one's actions.
                let at = if global { width - a * u } else { width - u };
                let got = context.get(i).narrow(1, at, u);
                assert!(f64::try_from((got - own.select(1, i)).abs().max()).unwrap() == 0.0);
                if global {
                    let next = context.get(i).narrow(1, at + u, u);
                    let teammate = act.select(1, (i + 1) % a);
                    assert!(f64::try_from((next - teammate).abs().max()).unwrap() == 0.0);
                }
            }
            assert_eq!(width, view.context_width());
        }
    }
}
