//! The stacked, hand-differentiated round against a naive one: a loop over agents with their
//! own unstacked tensors, one `nn.Linear`-style first layer over the concatenated critic input,
//! autograd for every gradient and Adam written per tensor, exactly as the reference reads.

use super::*;
use crate::replay::{Ahead, Batch};
use actor::policy::PolicySpec;
use rand::Rng as _;

fn paper_scenario() -> Scenario {
    Scenario::default()
}

/// A random minibatch: actions are soft one-hots, some steps terminal.
fn random_batch(b: usize, scenario: &Scenario, seed: u64) -> Batch {
    let (a, o, u) = (scenario.bodyguards as i64, scenario.obs_dim() as i64, scenario.act_dim() as i64);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut uniform =
        |n: i64, lo: f32, hi: f32| -> Vec<f32> { (0..n).map(|_| rng.random_range(lo..hi)).collect() };
    let b = b as i64;
    let obs = Tensor::from_slice(&uniform(b * a * o, -1.0, 1.0)).view([b, a, o]);
    let next_obs = Tensor::from_slice(&uniform(b * a * o, -1.0, 1.0)).view([b, a, o]);
    let logits = Tensor::from_slice(&uniform(b * a * u, -2.0, 2.0)).view([b, a, u]);
    let act = Tensor::cat(
        &[logits.narrow(2, 0, 5).softmax(2, Kind::Float), logits.narrow(2, 5, u - 5).softmax(2, Kind::Float)],
        2,
    );
    let rew = Tensor::from_slice(&uniform(b * a, -2.0, 0.0)).view([b, a]);
    let done = Tensor::from_slice(&uniform(b, 0.0, 1.0)).gt(0.8).to_kind(Kind::Float);
    Batch { obs, act, rew, next_obs, done, ahead: None }
}

fn uniforms(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(0.001..0.999)).collect()
}

/// One agent's networks, unstacked: `[weight [out, in], bias [out]]` per layer.
struct Agent {
    actor: Vec<Tensor>,
    critic: Vec<Tensor>,
    target_actor: Vec<Tensor>,
    target_critic: Vec<Tensor>,
    adam: Vec<(Tensor, Tensor)>,
    step: i32,
    /// With `own_term_critic = "local"`.
    own_term: Option<NaiveCritic>,
}

/// A critic and its target, unstacked, with its Adam state.
struct NaiveCritic {
    critic: Vec<Tensor>,
    target: Vec<Tensor>,
    adam: Vec<(Tensor, Tensor)>,
}

/// A local critic's input for agent `i`: its own observation (of `obs`, `[B, A, obs_dim]`) and
/// action (`act[i]`), concatenated.
fn local_input(i: i64, obs: &Tensor, act: &[Tensor]) -> Tensor {
    Tensor::cat(&[obs.select(1, i), act[i as usize].shallow_clone()], 1)
}

/// A local critic's input for agent `i` with `teammate_velocities`: its own observation, every
/// teammate's velocity (the first two features of its observation) from agent i + 1 on,
/// cyclically, then its own action.
fn local_input_with_velocities(i: i64, obs: &Tensor, act: &[Tensor]) -> Tensor {
    let n = obs.size()[1];
    let velocities: Vec<Tensor> = (1..n).map(|k| obs.select(1, (i + k) % n).narrow(1, 0, 2)).collect();
    Tensor::cat(&[obs.select(1, i), Tensor::cat(&velocities, 1), act[i as usize].shallow_clone()], 1)
}

/// A global critic's input for agent `i` with `decoy_teammates`, in one slice: its own
/// observation, then every teammate's from agent i + 1 on, cyclically, each from the sample
/// before (the first sample reads the last's); then the actions in the same order.
fn decoy_input(i: i64, obs: &Tensor, act: &[Tensor]) -> Tensor {
    let n = obs.size()[1];
    let decoys = |own: Tensor, teammate: &dyn Fn(i64) -> Tensor| {
        let teammates: Vec<Tensor> = (1..n).map(|k| teammate((i + k) % n).roll([1], [0])).collect();
        Tensor::cat(&[own, Tensor::cat(&teammates, 1)], 1)
    };
    let obs_part = decoys(obs.select(1, i), &|j| obs.select(1, j));
    let act_part = decoys(act[i as usize].shallow_clone(), &|j| act[j as usize].shallow_clone());
    Tensor::cat(&[obs_part, act_part], 1)
}

/// Zeroed Adam moments for `params`.
fn adam_state<'a>(params: impl IntoIterator<Item = &'a Tensor>) -> Vec<(Tensor, Tensor)> {
    params.into_iter().map(|p| (p.zeros_like(), p.zeros_like())).collect()
}

/// Agent `i`'s networks out of the stacked learner, the critic's first layer re-joined.
fn unstack(learner: &Maddpg, i: i64) -> Agent {
    // A critic's first layer is one weight per input (observation, action), joined back
    // into one matrix over their concatenation, as the naive rounds read it.
    let take = |nets: &Nets, views: &[Tensor], joined: bool| -> Vec<Tensor> {
        let inputs = nets.layout.tensors.iter().filter(|t| t.0.starts_with("0.weight")).count();
        let mut out: Vec<Tensor> = views.iter().map(|v| v.get(i).copy()).collect();
        if joined {
            let w0 = Tensor::cat(&out[..inputs], 1);
            out.splice(0..inputs, [w0]);
        }
        out.into_iter().enumerate().map(|(k, t)| if k % 2 == 1 { t.view(-1) } else { t }).collect()
    };
    let (actors, critics) = (&learner.actors, &learner.critics);
    let actor = take(actors, &actors.views, false);
    let critic = take(critics, &critics.views, true);
    let adam = adam_state(actor.iter().chain(&critic));
    let own_term = learner.own_term.as_ref().map(|nets| {
        let critic = take(nets, &nets.views, true);
        NaiveCritic { target: take(nets, &nets.target_views, true), adam: adam_state(&critic), critic }
    });
    Agent {
        target_actor: take(actors, &actors.target_views, false),
        target_critic: take(critics, &critics.target_views, true),
        actor,
        critic,
        adam,
        step: 0,
        own_term,
    }
}

fn mlp(params: &[Tensor], x: &Tensor) -> Tensor {
    let mut h = x.shallow_clone();
    for (l, wb) in params.chunks(2).enumerate() {
        h = h.matmul(&wb[0].transpose(0, 1)) + &wb[1];
        if l + 1 < params.len() / 2 {
            h = h.relu();
        }
    }
    h
}

fn gumbel_softmax(logits: &Tensor, g: &Tensor, t: f64) -> Tensor {
    let z = (logits + g) / t;
    Tensor::cat(
        &[z.narrow(1, 0, 5).softmax(1, Kind::Float), z.narrow(1, 5, z.size()[1] - 5).softmax(1, Kind::Float)],
        1,
    )
}

/// Per tensor: TF `clip_by_norm`, then PyTorch's Adam.
fn adam_step(
    params: &mut [Tensor],
    grads: &[Tensor],
    state: &mut [(Tensor, Tensor)],
    step: i32,
    hp: &MaddpgConfig,
) {
    tch::no_grad(|| {
        for ((p, g), (m, v)) in params.iter_mut().zip(grads).zip(state.iter_mut()) {
            let norm = f64::try_from(g.norm()).unwrap();
            let g = g * (hp.grad_clip / norm.max(hp.grad_clip));
            *m = &*m * hp.adam_betas[0] + &g * (1.0 - hp.adam_betas[0]);
            *v = &*v * hp.adam_betas[1] + g.square() * (1.0 - hp.adam_betas[1]);
            let m_hat = &*m / (1.0 - hp.adam_betas[0].powi(step));
            let v_hat = &*v / (1.0 - hp.adam_betas[1].powi(step));
            *p -= m_hat / (v_hat.sqrt() + hp.adam_eps) * hp.lr;
        }
    });
}

/// The reference round, agent by agent.
/// The advice at observation column `at` of `obs` (`[B, obs_dim]`) as an action, written out
/// as a residual actor adds it: `(1 − |x| − |y|, x⁺, x⁻, y⁺, y⁻)`, then no utterance.
fn naive_advice(obs: &Tensor, at: i64, u: i64) -> Tensor {
    let (x, y) = (obs.select(1, at), obs.select(1, at + 1));
    let zero = x.zeros_like();
    let mut columns = vec![1.0 - x.abs() - y.abs(), x.relu(), (-&x).relu(), y.relu(), (-&y).relu()];
    columns.extend((5..u).map(|_| zero.shallow_clone()));
    Tensor::stack(&columns, 1)
}

fn naive_round(
    agents: &mut [Agent],
    batch: &Batch,
    noise: &[f32],
    hp: &MaddpgConfig,
    advice_at: Option<i64>,
    reward: &Reward,
) {
    let n = agents.len() as i64;
    let (b, u) = (batch.obs.size()[0], batch.act.size()[2]);
    let plus_advice = |soft: Tensor, obs: &Tensor| match advice_at {
        Some(at) => soft + naive_advice(obs, at, u),
        None => soft,
    };
    // The target actor's noise-free action (the deviation's center), as the round starts.
    let centers: Vec<(Tensor, Tensor)> = (0..n)
        .map(|j| {
            let center = |obs: &Tensor| {
                let logits = mlp(&agents[j as usize].target_actor, obs);
                plus_advice(gumbel_softmax(&logits, &logits.zeros_like(), 1.0), obs)
            };
            tch::no_grad(|| (center(&batch.obs.select(1, j)), center(&batch.next_obs.select(1, j))))
        })
        .collect();
    // What the critic reads of agent j's action `whole` in `obs`.
    let critic_reads = |whole: Tensor, obs: &Tensor, center: &Tensor| match hp.critic_action {
        CriticAction::Whole => whole,
        CriticAction::Correction => whole - naive_advice(obs, advice_at.expect("residual"), u),
        CriticAction::Deviation => whole - center,
    };
    let g = -(-Tensor::from_slice(noise).view([2, n, u, b]).log()).log();
    let critic_input = |i: i64, obs: &Tensor, act: &[Tensor]| match (hp.critic, hp.teammate_actions) {
        (CriticKind::Global, _) if hp.decoy_teammates => decoy_input(i, obs, act),
        (CriticKind::Global, TeammateActions::Unread) => {
            Tensor::cat(&[obs.reshape([b, -1]), act[i as usize].shallow_clone()], 1)
        }
        (CriticKind::Global, _) => Tensor::cat(&[obs.reshape([b, -1]), Tensor::cat(act, 1)], 1),
        (CriticKind::Local, _) if hp.teammate_velocities => local_input_with_velocities(i, obs, act),
        (CriticKind::Local, _) => local_input(i, obs, act),
    };
    // With a local critic of the own term, the first critic values the team's term alone.
    let (threat, ring, speak) = reward_terms(batch, reward);
    let own_rewards = ring * hp.train_ring_weight + speak;
    let team_rewards = match hp.own_term_critic {
        OwnTermCritic::Local => threat * hp.train_threat_weight,
        OwnTermCritic::Same => batch.rew.shallow_clone(),
    };
    let batch_act: Vec<Tensor> = (0..n)
        .map(|j| critic_reads(batch.act.select(1, j), &batch.obs.select(1, j), &centers[j as usize].0))
        .collect();
    // Target actions first, from the targets as they stand at the start of the round.
    let next_act: Vec<Tensor> = (0..n)
        .map(|j| {
            tch::no_grad(|| {
                let next_obs = batch.next_obs.select(1, j);
                let soft = gumbel_softmax(
                    &mlp(&agents[j as usize].target_actor, &next_obs),
                    &g.get(0).get(j).transpose(0, 1),
                    hp.gumbel_temperature,
                );
                critic_reads(plus_advice(soft, &next_obs), &next_obs, &centers[j as usize].1)
            })
        })
        .collect();
    // Each actor's own sample as the round's actor steps begin: the teammates' actions in the
    // policy gradient with `teammate_actions = "current"`.
    let current: Vec<Tensor> = (0..n)
        .map(|j| {
            tch::no_grad(|| {
                let obs = batch.obs.select(1, j);
                let logits = mlp(&agents[j as usize].actor, &obs);
                let soft = gumbel_softmax(&logits, &g.get(1).get(j).transpose(0, 1), hp.gumbel_temperature);
                critic_reads(plus_advice(soft, &obs), &obs, &centers[j as usize].0)
            })
        })
        .collect();
    let teammates = match hp.teammate_actions {
        TeammateActions::Replayed | TeammateActions::Unread => &batch_act,
        TeammateActions::Current | TeammateActions::Differentiated => &current,
    };
    // Every critic steps before any actor does, as in the stacked round: with
    // "differentiated", actor i climbs every critic.
    for (i, agent) in agents.iter_mut().enumerate() {
        let i64_ = i as i64;
        agent.step += 1;
        let y = tch::no_grad(|| {
            let next_q =
                mlp(&agent.target_critic, &critic_input(i64_, &batch.next_obs, &next_act)).squeeze_dim(1);
            team_rewards.select(1, i64_) + hp.gamma * (1.0f64 - &batch.done) * next_q
        });
        // Critic.
        let critic: Vec<Tensor> = agent.critic.iter().map(|p| p.detach().set_requires_grad(true)).collect();
        let q = mlp(&critic, &critic_input(i64_, &batch.obs, &batch_act)).squeeze_dim(1);
        let loss = (q - y).square().mean(Kind::Float);
        let grads = Tensor::run_backward(&[loss], &critic, false, false);
        let critic_state = &mut agent.adam[agent.actor.len()..];
        adam_step(&mut agent.critic, &grads, critic_state, agent.step, hp);
        if let Some(own_term) = &mut agent.own_term {
            let y = tch::no_grad(|| {
                let next_q =
                    mlp(&own_term.target, &local_input(i64_, &batch.next_obs, &next_act)).squeeze_dim(1);
                own_rewards.select(1, i64_) + hp.gamma * (1.0f64 - &batch.done) * next_q
            });
            let critic: Vec<Tensor> =
                own_term.critic.iter().map(|p| p.detach().set_requires_grad(true)).collect();
            let q = mlp(&critic, &local_input(i64_, &batch.obs, &batch_act)).squeeze_dim(1);
            let grads = Tensor::run_backward(&[(q - y).square().mean(Kind::Float)], &critic, false, false);
            adam_step(&mut own_term.critic, &grads, &mut own_term.adam, agent.step, hp);
        }
    }
    let critics: Vec<Vec<Tensor>> =
        agents.iter().map(|agent| agent.critic.iter().map(Tensor::shallow_clone).collect()).collect();
    for (i, agent) in agents.iter_mut().enumerate() {
        let i64_ = i as i64;
        // Actor, on the updated critics.
        let actor: Vec<Tensor> = agent.actor.iter().map(|p| p.detach().set_requires_grad(true)).collect();
        let logits = mlp(&actor, &batch.obs.select(1, i64_));
        let own = gumbel_softmax(&logits, &g.get(1).get(i64_).transpose(0, 1), hp.gumbel_temperature);
        let obs_i = batch.obs.select(1, i64_);
        let own = critic_reads(plus_advice(own, &obs_i), &obs_i, &centers[i].0);
        let mut act: Vec<Tensor> = teammates.iter().map(Tensor::shallow_clone).collect();
        act[i] = own;
        let q = match hp.teammate_actions {
            // Σ_k Q_k, of which only the critics that read a_i carry a gradient.
            TeammateActions::Differentiated => (0..n)
                .map(|k| mlp(&critics[k as usize], &critic_input(k, &batch.obs, &act)))
                .reduce(|x, y| x + y)
                .expect("agents"),
            _ => mlp(&agent.critic, &critic_input(i64_, &batch.obs, &act)),
        };
        let q = match &agent.own_term {
            Some(own_term) => q + mlp(&own_term.critic, &local_input(i64_, &batch.obs, &act)),
            None => q,
        };
        let loss = -q.mean(Kind::Float) + hp.logits_l2 * logits.square().mean(Kind::Float);
        let grads = Tensor::run_backward(&[loss], &actor, false, false);
        let actor_state = &mut agent.adam[..agent.actor.len()];
        adam_step(&mut agent.actor, &grads, actor_state, agent.step, hp);
        tch::no_grad(|| {
            for (t, p) in agent
                .target_actor
                .iter_mut()
                .zip(&agent.actor)
                .chain(agent.target_critic.iter_mut().zip(&agent.critic))
            {
                *t = &*t * (1.0 - hp.tau) + p * hp.tau;
            }
            if let Some(own_term) = &mut agent.own_term {
                for (t, p) in own_term.target.iter_mut().zip(&own_term.critic) {
                    *t = &*t * (1.0 - hp.tau) + p * hp.tau;
                }
            }
        });
    }
}

/// Every network of two agents side by side, by name: what a round must leave equal.
fn networks<'a>(got: &'a Agent, want: &'a Agent) -> Vec<(&'static str, &'a [Tensor], &'a [Tensor])> {
    let mut pairs: Vec<(&str, &[Tensor], &[Tensor])> = vec![
        ("actor", &got.actor, &want.actor),
        ("critic", &got.critic, &want.critic),
        ("target actor", &got.target_actor, &want.target_actor),
        ("target critic", &got.target_critic, &want.target_critic),
    ];
    assert_eq!(got.own_term.is_some(), want.own_term.is_some(), "one of the two has an own-term critic");
    if let Some((got, want)) = got.own_term.as_ref().zip(want.own_term.as_ref()) {
        pairs.push(("own-term critic", &got.critic, &want.critic));
        pairs.push(("own-term target critic", &got.target, &want.target));
    }
    pairs
}

fn max_difference(a: &[Tensor], b: &[Tensor]) -> f64 {
    a.iter().zip(b).map(|(x, y)| f64::try_from((x - y).abs().max()).unwrap()).fold(0.0, f64::max)
}

fn stacked_matches_naive(critic: CriticKind, slices: i64) {
    stacked_matches_naive_with(critic, slices, false, CriticAction::Whole);
}

fn stacked_matches_naive_with(critic: CriticKind, slices: i64, residual: bool, critic_action: CriticAction) {
    stacked_matches_naive_for(
        round_config(critic, residual, critic_action, TeammateActions::Replayed),
        slices,
    );
}

/// The reference's hyperparameters with the round's options that the naive rounds follow.
fn round_config(
    critic: CriticKind,
    residual: bool,
    critic_action: CriticAction,
    teammate_actions: TeammateActions,
) -> MaddpgConfig {
    MaddpgConfig { critic, residual, critic_action, teammate_actions, ..MaddpgConfig::default() }
}

fn stacked_matches_naive_for(hp: MaddpgConfig, slices: i64) {
    let (critic, critic_action, teammates) = (hp.critic, hp.critic_action, hp.teammate_actions);
    let mut scenario = paper_scenario();
    scenario.observation.shield_advice = hp.residual;
    let advice_at = scenario.shield_advice_offset().map(|at| at as i64);
    let mut learner = Maddpg::new(&hp, &scenario, 11, Device::Cpu).unwrap();
    learner.slices = Some(slices);
    let mut agents: Vec<Agent> = (0..scenario.bodyguards as i64).map(|i| unstack(&learner, i)).collect();
    let b = 64;
    for round in 0..4 {
        let batch = random_batch(b, &scenario, 100 + round);
        let noise = uniforms(2 * scenario.bodyguards * scenario.act_dim() * b, 200 + round);
        let _ = tch::no_grad(|| learner.update_with_noise(&batch, None, None, &noise));
        naive_round(&mut agents, &batch, &noise, &hp, advice_at, &scenario.reward);
    }
    let initial = Maddpg::new(&hp, &scenario, 11, Device::Cpu).unwrap();
    for (i, agent) in agents.iter().enumerate() {
        let stacked = unstack(&learner, i as i64);
        for (what, got, want) in networks(&stacked, agent) {
            let diff = max_difference(got, want);
            // Adam's step is m/√v: where an element's gradient is near zero it turns the f32
            // rounding of two summation orders (bmm here, mm there) into up to ~1e-4 (seen with
            // corrections and deviations on some batch seeds); a wrong gradient is off by
            // the step itself, ~1e-2.
            assert!(
                diff < 1e-4,
                "{critic:?} critic, {critic_action:?}, {teammates:?} teammates, {slices} slices: agent {i}'s {what} differs by {diff}"
            );
        }
        let initial = unstack(&initial, i as i64);
        let moved = max_difference(&stacked.actor, &initial.actor);
        assert!(moved > 1e-3, "the rounds left agent {i}'s actor where it started");
        if let Some((now, before)) = stacked.own_term.as_ref().zip(initial.own_term.as_ref()) {
            let moved = max_difference(&now.critic, &before.critic);
            assert!(moved > 1e-3, "the rounds left agent {i}'s own-term critic where it started");
        }
    }
}

/// Without shared parameters, a local critic of the own term per agent beside the first.
#[test]
fn rounds_with_a_local_own_term_critic_equal_naive_per_agent_rounds() {
    for critic in [CriticKind::Global, CriticKind::Local] {
        let hp = MaddpgConfig {
            own_term_critic: OwnTermCritic::Local,
            ..round_config(critic, true, CriticAction::Whole, TeammateActions::Replayed)
        };
        stacked_matches_naive_for(hp, 2);
    }
    let differentiated =
        round_config(CriticKind::Global, false, CriticAction::Whole, TeammateActions::Differentiated);
    stacked_matches_naive_for(MaddpgConfig { own_term_critic: OwnTermCritic::Local, ..differentiated }, 1);
}

#[test]
fn stacked_global_round_equals_naive_per_agent_round() {
    stacked_matches_naive(CriticKind::Global, 1);
}

#[test]
fn sliced_global_round_equals_naive_per_agent_round() {
    stacked_matches_naive(CriticKind::Global, 2);
}

/// A residual actor's action is the advice plus its soft one-hot, in the target and in the
/// policy gradient alike.
#[test]
fn residual_global_round_equals_naive_per_agent_round() {
    stacked_matches_naive_with(CriticKind::Global, 1, true, CriticAction::Whole);
}

#[test]
fn residual_local_round_equals_naive_per_agent_round() {
    stacked_matches_naive_with(CriticKind::Local, 2, true, CriticAction::Whole);
}

/// With `critic_action = "correction"` the critics read actions less the advice, and with
/// "deviation" less the target actor's noise-free action, in the critic's fit, its target and
/// the policy gradient alike.
#[test]
fn rounds_reading_corrections_or_deviations_equal_naive_per_agent_rounds() {
    for action in [CriticAction::Correction, CriticAction::Deviation] {
        stacked_matches_naive_with(CriticKind::Global, 1, true, action);
        stacked_matches_naive_with(CriticKind::Local, 2, true, action);
    }
    stacked_matches_naive_with(CriticKind::Global, 2, false, CriticAction::Deviation);
}

/// With `teammate_actions = "current"` a global critic's policy gradient reads the teammates'
/// actions as their actors sample them in this round, not as the replay recorded them, with
/// independent networks (read jointly, whole or sliced, and on a residual's corrections) and
/// shared ones (read from the bodyguard valued on); a local critic reads none.
#[test]
fn rounds_with_the_teammates_current_actions_equal_naive_rounds() {
    let current = |critic, residual, critic_action| {
        round_config(critic, residual, critic_action, TeammateActions::Current)
    };
    stacked_matches_naive_for(current(CriticKind::Global, false, CriticAction::Whole), 1);
    stacked_matches_naive_for(current(CriticKind::Global, false, CriticAction::Whole), 2);
    stacked_matches_naive_for(current(CriticKind::Global, true, CriticAction::Correction), 1);
    // Where the action the critic reads is not the actor's sample alone: plus the advice, and
    // less the target actor's noise-free action.
    stacked_matches_naive_for(current(CriticKind::Global, true, CriticAction::Whole), 2);
    stacked_matches_naive_for(current(CriticKind::Global, true, CriticAction::Deviation), 2);
    stacked_matches_naive_for(current(CriticKind::Local, false, CriticAction::Whole), 2);
    shared_matches_naive_with(CriticKind::Global, 1, TeammateActions::Current);
    shared_matches_naive_with(CriticKind::Global, 2, TeammateActions::Current);
}

/// With `teammate_actions = "unread"` a global critic reads every observation and its own
/// agent's action alone, in its fit, its target and the policy gradient: with independent
/// networks (whole or sliced, and on a residual's deviations), shared ones (rotated), and with
/// a local critic of the own term beside it.
#[test]
fn rounds_of_a_global_critic_that_reads_only_its_own_action_equal_naive_rounds() {
    // A local critic reads no teammate's action under any option, so only the global one.
    let unread = |residual, critic_action| {
        round_config(CriticKind::Global, residual, critic_action, TeammateActions::Unread)
    };
    stacked_matches_naive_for(unread(false, CriticAction::Whole), 1);
    stacked_matches_naive_for(unread(false, CriticAction::Whole), 2);
    stacked_matches_naive_for(unread(true, CriticAction::Deviation), 2);
    let split = MaddpgConfig { own_term_critic: OwnTermCritic::Local, ..unread(true, CriticAction::Whole) };
    stacked_matches_naive_for(split, 2);
    shared_matches_naive_with(CriticKind::Global, 2, TeammateActions::Unread);
    shared_matches_naive_split(CriticKind::Global, 1, TeammateActions::Unread, OwnTermCritic::Local);
}

/// A local critic with `teammate_velocities` trains as the naive rounds do, one per agent and
/// shared, and with the own term split off.
#[test]
fn rounds_of_a_local_critic_that_reads_teammate_velocities_equal_naive_rounds() {
    let local = |residual, critic_action| MaddpgConfig {
        teammate_velocities: true,
        ..round_config(CriticKind::Local, residual, critic_action, TeammateActions::Replayed)
    };
    stacked_matches_naive_for(local(false, CriticAction::Whole), 1);
    stacked_matches_naive_for(local(false, CriticAction::Whole), 2);
    stacked_matches_naive_for(local(true, CriticAction::Deviation), 2);
    let split = MaddpgConfig { own_term_critic: OwnTermCritic::Local, ..local(true, CriticAction::Whole) };
    stacked_matches_naive_for(split, 2);
    let shared = |own_term_critic| MaddpgConfig {
        teammate_velocities: true,
        ..shared_round_config(CriticKind::Local, TeammateActions::Replayed, own_term_critic)
    };
    shared_matches_naive_for(shared(OwnTermCritic::Same), 2);
    shared_matches_naive_for(shared(OwnTermCritic::Local), 1);
}

/// Such a critic's Q moves with a teammate's velocity and with nothing else of the teammate's:
/// not its other observation features, not its action.
#[test]
fn a_local_critic_that_reads_teammate_velocities_reads_nothing_else_of_theirs() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig { critic: CriticKind::Local, teammate_velocities: true, ..MaddpgConfig::default() };
    let learner = Maddpg::new(&hp, &scenario, 11, Device::Cpu).unwrap();
    let (a, obs_dim) = (scenario.bodyguards as i64, scenario.obs_dim() as i64);
    assert_eq!(learner.critics.views[0].size()[2], obs_dim + 2 * (a - 1), "the observation weights' columns");
    let batch = random_batch(32, &scenario, 5);
    let q = learner.q_values(&batch.obs, &batch.act);
    let other = random_batch(32, &scenario, 6);
    for i in 0..a {
        let moved_by = |feature: Option<(i64, i64)>, act: bool| {
            let (obs, team_act) = (batch.obs.copy(), batch.act.copy());
            for j in (0..a).filter(|&j| j != i) {
                if let Some((from, len)) = feature {
                    obs.narrow(1, j, 1)
                        .narrow(2, from, len)
                        .copy_(&other.obs.narrow(1, j, 1).narrow(2, from, len));
                }
                if act {
                    team_act.narrow(1, j, 1).copy_(&other.act.narrow(1, j, 1));
                }
            }
            let d = learner.q_values(&obs, &team_act) - &q;
            f64::try_from(d.narrow(1, i, 1).abs().max()).unwrap()
        };
        assert!(moved_by(Some((0, 2)), false) > 1e-4, "critic {i} ignores its teammates' velocities");
        assert_eq!(
            moved_by(Some((2, obs_dim - 2)), false),
            0.0,
            "critic {i} read a teammate's other features"
        );
        assert_eq!(moved_by(None, true), 0.0, "critic {i} read a teammate's action");
    }
}

/// A global critic with `decoy_teammates` trains as the naive round does, alone and with the
/// own term split off (one slice: the decoys come from within a slice).
#[test]
fn rounds_of_a_global_critic_with_decoy_teammates_equal_naive_rounds() {
    let decoys = |residual, critic_action| MaddpgConfig {
        decoy_teammates: true,
        ..round_config(CriticKind::Global, residual, critic_action, TeammateActions::Replayed)
    };
    stacked_matches_naive_for(decoys(false, CriticAction::Whole), 1);
    stacked_matches_naive_for(decoys(true, CriticAction::Deviation), 1);
    let split = MaddpgConfig { own_term_critic: OwnTermCritic::Local, ..decoys(true, CriticAction::Whole) };
    stacked_matches_naive_for(split, 1);
}

/// Such a critic's Q of a sample does not move with that sample's teammates, observations or
/// actions, and does with its own agent's observation and with the sample before's teammates.
#[test]
fn a_global_critic_with_decoy_teammates_reads_another_samples_teammates() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig { decoy_teammates: true, ..MaddpgConfig::default() };
    let learner = Maddpg::new(&hp, &scenario, 11, Device::Cpu).unwrap();
    let a = scenario.bodyguards as i64;
    let batch = random_batch(32, &scenario, 5);
    let q = learner.q_values(&batch.obs, &batch.act);
    let other = random_batch(32, &scenario, 6);
    let (this, before) = (7, 6);
    for i in 0..a {
        let moved_by = |sample: i64, own: bool| {
            let (obs, act) = (batch.obs.copy(), batch.act.copy());
            for j in (0..a).filter(|&j| (j == i) == own) {
                let swap = |t: &Tensor, from: &Tensor| t.get(sample).get(j).copy_(&from.get(sample).get(j));
                swap(&obs, &other.obs);
                swap(&act, &other.act);
            }
            let d = learner.q_values(&obs, &act) - &q;
            f64::try_from(d.get(this).get(i).abs().max()).unwrap()
        };
        assert_eq!(moved_by(this, false), 0.0, "critic {i} read its own sample's teammates");
        assert!(moved_by(before, false) > 1e-4, "critic {i} ignores the sample before's teammates");
        assert!(moved_by(this, true) > 1e-4, "critic {i} ignores its own agent");
    }
}

/// Such a critic's first layer has one action's columns, and its Q does not move with a
/// teammate's action: `q_values` with every teammate's action replaced equal the originals,
/// and with its own agent's replaced too they do not.
#[test]
fn a_critic_that_reads_only_its_own_action_ignores_the_teammates() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig { teammate_actions: TeammateActions::Unread, ..MaddpgConfig::default() };
    let learner = Maddpg::new(&hp, &scenario, 11, Device::Cpu).unwrap();
    let (a, u) = (scenario.bodyguards as i64, scenario.act_dim() as i64);
    assert_eq!(learner.critics.views[1].size()[2], u, "the action weights read more than one action");
    let batch = random_batch(32, &scenario, 5);
    let q = learner.q_values(&batch.obs, &batch.act);
    let other = random_batch(32, &scenario, 6).act;
    let swapped = learner.q_values(&batch.obs, &other) - &q;
    for i in 0..a {
        let keep_own = other.copy();
        keep_own.narrow(1, i, 1).copy_(&batch.act.narrow(1, i, 1));
        let moved = learner.q_values(&batch.obs, &keep_own) - &q;
        let largest = |d: &Tensor| f64::try_from(d.narrow(1, i, 1).abs().max()).unwrap();
        assert_eq!(largest(&moved), 0.0, "critic {i} read a teammate's action");
        assert!(largest(&swapped) > 1e-4, "critic {i} ignores its own action");
    }
}

/// One round from the same learner, batch and noise under two `teammate_actions` options:
/// with a global critic the actors differ (`moved` says how) and the critics, fitted before
/// the actor step, are the same bit for bit; with a local critic nothing differs.
fn assert_only_a_global_critic_tells(one: TeammateActions, other: TeammateActions, moved: &str) {
    let (actors, critics) = teammate_options_apart(CriticKind::Global, one, other);
    assert!(actors > 1e-4, "{moved}");
    assert_eq!(critics, 0.0, "the global critic itself changed");
    let local = teammate_options_apart(CriticKind::Local, one, other);
    assert_eq!(local, (0.0, 0.0), "a local critic's networks changed");
}

/// The largest difference between the two options' actors, and between their critics
/// (online or target), after one round.
fn teammate_options_apart(critic: CriticKind, one: TeammateActions, other: TeammateActions) -> (f64, f64) {
    let scenario = paper_scenario();
    let trained = |teammate_actions| {
        let hp = MaddpgConfig { critic, teammate_actions, ..MaddpgConfig::default() };
        let mut learner = Maddpg::new(&hp, &scenario, 11, Device::Cpu).unwrap();
        let batch = random_batch(64, &scenario, 100);
        let noise = uniforms(2 * scenario.bodyguards * scenario.act_dim() * 64, 200);
        let _ = tch::no_grad(|| learner.update_with_noise(&batch, None, None, &noise));
        (0..scenario.bodyguards as i64).map(|i| unstack(&learner, i)).collect::<Vec<_>>()
    };
    let (one, other) = (trained(one), trained(other));
    let most = |of: fn(&Agent) -> &Vec<Tensor>| {
        one.iter().zip(&other).map(|(x, y)| max_difference(of(x), of(y))).fold(0.0, f64::max)
    };
    (most(|a| &a.actor), most(|a| &a.critic).max(most(|a| &a.target_critic)))
}

/// The teammates' current actions move a global critic's actors differently from the
/// replayed ones (the batch's actions are not what the actors sample), and a local critic's
/// not at all; the critics, fitted before the actor step, are the same either way.
#[test]
fn only_a_global_critic_reads_the_teammates_current_actions() {
    assert_only_a_global_critic_tells(
        TeammateActions::Replayed,
        TeammateActions::Current,
        "the global critic's actors did not move differently",
    );
}

/// With `teammate_actions = "differentiated"` each actor climbs every critic's Q at the
/// team's current joint action, with independent networks (read jointly, whole or sliced,
/// and where the critic reads more than the sample) and shared ones (rotated); a local
/// critic's round is the plain one, since no other critic reads an agent's action.
#[test]
fn rounds_differentiated_through_every_critic_equal_naive_rounds() {
    let differentiated = |critic, residual, critic_action| {
        round_config(critic, residual, critic_action, TeammateActions::Differentiated)
    };
    stacked_matches_naive_for(differentiated(CriticKind::Global, false, CriticAction::Whole), 1);
    stacked_matches_naive_for(differentiated(CriticKind::Global, false, CriticAction::Whole), 2);
    stacked_matches_naive_for(differentiated(CriticKind::Global, true, CriticAction::Whole), 2);
    stacked_matches_naive_for(differentiated(CriticKind::Global, true, CriticAction::Deviation), 2);
    stacked_matches_naive_for(differentiated(CriticKind::Local, true, CriticAction::Correction), 2);
    shared_matches_naive_with(CriticKind::Global, 1, TeammateActions::Differentiated);
    shared_matches_naive_with(CriticKind::Global, 2, TeammateActions::Differentiated);
    shared_matches_naive_with(CriticKind::Local, 2, TeammateActions::Differentiated);
}

/// `team_action_gradient` is the slope of `−(1/b)·Σ_samples Σ_i Σ_heads Q_i` in every
/// agent's own action, every critic's share summed: central differences of the critics in
/// double precision, for every entry of the action, jointly read and rotated, one slice and two.
#[test]
fn the_team_action_gradient_is_the_slope_of_every_critics_q() {
    let scenario = paper_scenario();
    let (a, b) = (scenario.bodyguards as i64, 8i64);
    let batch = random_batch(b as usize, &scenario, 21);
    for share_parameters in [false, true] {
        let hp = MaddpgConfig {
            teammate_actions: TeammateActions::Differentiated,
            share_parameters,
            reward_heads: true,
            ..MaddpgConfig::default()
        };
        let learner = Maddpg::new(&hp, &scenario, 5, Device::Cpu).unwrap();
        let view = learner.hp.team_view();
        let critic: Vec<Tensor> = learner.critics.views.iter().map(|p| p.to_kind(Kind::Double)).collect();
        for slices in [1, 2] {
            let st = Stacking::sliced(a, b, slices);
            let (obs, own) = (st.per_agent(&batch.obs), st.per_agent(&batch.act));
            let (_, d_own) = learner.team_action_gradient(&st, &obs, &own, b);
            let obs64 = obs.to_kind(Kind::Double);
            let objective = |own: &Tensor| {
                let inputs = vec![view.input(&st, None, &obs64), view.input(&st, None, own)];
                forward(&critic, inputs, &st).out.sum(Kind::Double).double_value(&[]) * (-1.0 / b as f64)
            };
            let (own64, eps) = (own.to_kind(Kind::Double), 1e-5);
            let size = own.size();
            let mut largest = 0.0f64;
            for e in 0..size[0] {
                for c in 0..size[1] {
                    for n in 0..size[2] {
                        let bump = |d: f64| {
                            let delta = own64.zeros_like();
                            let _ = delta.narrow(0, e, 1).narrow(1, c, 1).narrow(2, n, 1).fill_(d);
                            objective(&(&own64 + delta))
                        };
                        let slope = (bump(eps) - bump(-eps)) / (2.0 * eps);
                        let got = d_own.double_value(&[e, c, n]);
                        largest = largest.max(got.abs());
                        assert!(
                            (got - slope).abs() <= 1e-5 + 1e-3 * slope.abs(),
                            "shared {share_parameters}, {slices} slices, entry {e}, column {c}, sample {n}: \
                             {got} against the central difference's {slope}"
                        );
                    }
                }
            }
            assert!(largest > 1e-3, "no slope to compare (largest {largest})");
        }
    }
}

/// The teammates' slopes move a global critic's actors away from the held-fixed round's;
/// its critics and a local critic's networks are the held-fixed round's bit for bit.
#[test]
fn only_a_global_critic_moves_every_actor() {
    assert_only_a_global_critic_tells(
        TeammateActions::Current,
        TeammateActions::Differentiated,
        "the teammates' slopes did not move the global critic's actors",
    );
}

/// The blocking credit and the smoothed threat redo the team's threat from each bodyguard's
/// observed crowd, so a crowd observed in parts around each bodyguard is refused for them;
/// all of it, in any order, is not.
#[test]
fn threat_read_off_the_observation_needs_the_whole_crowd() {
    let mut scenario = paper_scenario();
    scenario.observation.nearest_to = NearestTo::Bodyguard;
    scenario.observation.nearest_bystanders = 3;
    for hp in [
        MaddpgConfig { train_blocking_weight: 1.0, ..MaddpgConfig::default() },
        MaddpgConfig { train_smoothing: 0.05, ..MaddpgConfig::default() },
    ] {
        let err = hp.validate_for(&scenario).expect_err("a crowd seen in parts").to_string();
        assert!(err.contains("nearest_to") && !err.contains('\n'), "{err}");
        assert!(hp.validate_for(&paper_scenario()).is_ok());
        let whole = Scenario {
            observation: proto::config::Observation {
                nearest_bystanders: scenario.bystanders,
                ..scenario.observation.clone()
            },
            ..scenario.clone()
        };
        assert!(hp.validate_for(&whole).is_ok());
    }
    assert!(MaddpgConfig::default().validate_for(&scenario).is_ok());
}

#[test]
fn reading_corrections_needs_the_residual_and_no_q_filter() {
    let mut scenario = paper_scenario();
    scenario.observation.shield_advice = true;
    let hp = MaddpgConfig { critic_action: CriticAction::Correction, ..MaddpgConfig::default() };
    let err = Maddpg::new(&hp, &scenario, 1, Device::Cpu).err().expect("no residual");
    assert!(err.to_string().contains("residual"), "{err}");
    let hp = MaddpgConfig { residual: true, ..hp };
    assert!(Maddpg::new(&hp, &scenario, 1, Device::Cpu).is_ok());
    let filtered = MaddpgConfig { cloning_q_filter: true, cloning_weight: 1.0, ..hp };
    let err = filtered.validate().expect_err("with the Q-filter");
    assert!(err.to_string().contains("Q-filter"), "{err}");
}

#[test]
fn stacked_local_round_equals_naive_per_agent_round() {
    stacked_matches_naive(CriticKind::Local, 2);
}

/// A replay buffer holding `random_batch(n, …)`'s transitions.
fn random_replay(n: usize, scenario: &Scenario, seed: u64) -> ReplayBuffer {
    let mut replay =
        ReplayBuffer::new(n, scenario.bodyguards, scenario.obs_dim(), scenario.act_dim()).unwrap();
    let batch = random_batch(n, scenario, seed);
    for t in 0..n as i64 {
        let row = |x: &Tensor| Vec::<f32>::try_from(x.get(t).flatten(0, -1)).unwrap();
        replay
            .insert(&row(&batch.obs), &row(&batch.act), &row(&batch.rew), &row(&batch.next_obs), false)
            .unwrap();
    }
    replay
}

#[test]
fn a_residual_learner_needs_the_advice_and_refuses_cloning_symmetries() {
    let mut scenario = paper_scenario();
    let residual = MaddpgConfig { residual: true, ..MaddpgConfig::default() };
    let err = Maddpg::new(&residual, &scenario, 1, Device::Cpu).err().expect("no advice to add to");
    assert!(err.to_string().contains("shield_advice"), "{err}");
    scenario.observation.shield_advice = true;
    assert!(Maddpg::new(&residual, &scenario, 1, Device::Cpu).is_ok());
    let turned = MaddpgConfig { cloning_symmetries: true, ..residual.clone() };
    let err = Maddpg::new(&turned, &scenario, 1, Device::Cpu).err().expect("symmetries with advice");
    assert!(err.to_string().contains("cloning_symmetries"), "{err}");
    scenario.observation.shield_advice = false;
    let framed = MaddpgConfig { cloning_symmetries: true, goal_frame: true, ..MaddpgConfig::default() };
    let err = Maddpg::new(&framed, &scenario, 1, Device::Cpu).err().expect("symmetries in the frame");
    assert!(err.to_string().contains("goal_frame"), "{err}");
}

/// With `cloning_movement_weight` 0 the cloning term compares utterances only: a
/// demonstration that differs from the actor in its movement alone costs nothing.
#[test]
fn cloning_without_movement_weight_compares_the_utterance_only() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig { cloning_movement_weight: 0.0, ..MaddpgConfig::default() };
    let learner = Maddpg::new(&hp, &scenario, 5, Device::Cpu).unwrap();
    let b = 16;
    let mut demo = random_batch(b, &scenario, 3);
    let st = Stacking::unsliced(scenario.bodyguards as i64, b as i64);
    let u = scenario.act_dim() as i64;
    let logits = learner.actor_logits(&demo.obs);
    let soft = learner.softmax_groups(&logits.reshape([-1, u]), 1.0).view([b as i64, 3, u]);
    // The actor's own utterance, and a movement it would never choose.
    let movement =
        Tensor::from_slice(&[0.0f32, 1.0, 0.0, 0.0, 0.0]).view([1, 1, 5]).expand([b as i64, 3, 5], false);
    demo.act = Tensor::cat(&[movement, soft.narrow(2, 5, u - 5)], 2).contiguous();
    let (_, loss) = tch::no_grad(|| learner.cloning_gradient(&demo, &st, 1.0, false));
    let loss = f64::try_from(loss.sum(Kind::Float)).unwrap();
    assert!(loss.abs() < 1e-8, "movement counted: loss {loss}");
}

#[test]
fn same_seed_same_learner_and_rounds() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig { batch_size: 32, ..MaddpgConfig::default() };
    let replay = random_replay(100, &scenario, 5);
    let run = |seed| {
        let mut learner = Maddpg::new(&hp, &scenario, seed, Device::Cpu).unwrap();
        (0..2).for_each(|_| drop(learner.round(&replay).unwrap()));
        learner.critics.online.copy()
    };
    assert!(run(3).equal(&run(3)));
    assert!(!run(3).equal(&run(4)));
}

#[test]
fn unknown_and_bad_maddpg_keys_are_one_line_errors() {
    let parse = |text: &str| MaddpgConfig::from_config(&Config::parse(text).unwrap());
    let hp = parse("[maddpg]\ncritic = \"local\"\nlr = 0.001\n").unwrap();
    assert_eq!((hp.critic, hp.lr, hp.batch_size), (CriticKind::Local, 0.001, 1024));
    let hp = parse("[maddpg]\nown_term_critic = \"local\"\ncritic = \"local\"\n").unwrap();
    assert_eq!((hp.own_term_critic, hp.critic), (OwnTermCritic::Local, CriticKind::Local));
    let hp = parse("[maddpg]\nteammate_actions = \"current\"\n").unwrap();
    assert_eq!((hp.teammate_actions, hp.critic), (TeammateActions::Current, CriticKind::Global));
    assert_eq!(parse("").unwrap(), MaddpgConfig::default());
    // What the actors share comes from `[policy]`, so the learner trains the policy they run.
    let shared = parse("[policy]\nhidden = [32]\ngoal_frame = true\n").unwrap();
    assert_eq!((shared.actor_hidden, shared.goal_frame), (vec![32], true));
    for (text, needle) in [
        ("[maddpg]\nlearning_rate = 0.1\n", "learning_rate"),
        ("[maddpg]\ncritic = \"central\"\n", "central"),
        ("[maddpg]\nteammate_actions = \"sampled\"\n", "sampled"),
        (
            "[maddpg]\nteammate_actions = \"differentiated\"\ncritic_architecture = \"deep-sets\"\n",
            "differentiated",
        ),
        ("[maddpg]\nteammate_actions = \"unread\"\ncritic_architecture = \"deep-sets\"\n", "unread"),
        ("[maddpg]\nteammate_velocities = true\n", "teammate_velocities is for a local"),
        ("[maddpg]\ncritic = \"local\"\ndecoy_teammates = true\n", "decoy_teammates is for a global"),
        ("[maddpg]\nteammate_actions = \"unread\"\ndecoy_teammates = true\n", "decoy_teammates"),
        (
            "[maddpg]\ncritic = \"local\"\nteammate_velocities = true\ncritic_architecture = \"deep-sets\"\n",
            "teammate_velocities is for a local MLP critic",
        ),
        ("[maddpg]\ntrain_threat_weight_initial = 6.0\n", "train_threat_schedule_rounds"),
        ("[maddpg]\ntrain_threat_schedule_rounds = 100\n", "train_threat_weight_initial"),
        (
            "[maddpg]\ntrain_threat_weight_initial = -1.0\ntrain_threat_schedule_rounds = 100\n",
            "train_threat_weight_initial",
        ),
        ("[maddpg]\nown_term_critic = \"global\"\n", "global"),
        ("[maddpg]\nown_term_critic = \"local\"\nreward_heads = true\n", "own_term_critic"),
        ("[maddpg]\nown_term_critic = \"local\"\ntwin_critics = true\n", "own_term_critic"),
        ("[maddpg]\ngamma = 1.5\n", "gamma"),
        ("[maddpg]\nbatch_size = 0\n", "batch_size"),
        ("[maddpg]\nwarmup_transitions = 2000\nreplay_capacity = 1000\n", "warmup_transitions"),
        ("[maddpg]\nactor_hidden = [32]\n", "actor_hidden"),
        ("[maddpg]\ncritic_hidden = []\n", "critic_hidden"),
    ] {
        let err = parse(text).unwrap_err().to_string();
        assert!(err.contains(needle) && !err.contains('\n'), "{text:?} gave {err:?}");
    }
}

/// `export_target_actor` delivers the target actors, not the online ones the actors explore
/// with; without it the run delivers the online actors.
#[test]
fn the_delivered_policy_is_the_target_actor_when_asked() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig { batch_size: 32, export_target_actor: true, ..MaddpgConfig::default() };
    let replay = random_replay(100, &scenario, 5);
    let mut learner = Maddpg::new(&hp, &scenario, 3, Device::Cpu).unwrap();
    learner.round(&replay).unwrap();
    let first_weights = |w: &PolicyWeights| w.agents[0].layers[0].weight.to_vec();
    let target: Vec<f32> = Vec::try_from(learner.actors.target_views[0].get(0).flatten(0, -1)).unwrap();
    let delivered = learner.export_trained(1);
    assert_eq!(first_weights(&delivered), target);
    assert_ne!(
        first_weights(&delivered),
        first_weights(&learner.export(1)),
        "a round moved the online actor"
    );
    learner.hp.export_target_actor = false;
    assert_eq!(first_weights(&learner.export_trained(1)), first_weights(&learner.export(1)));
}

/// The learner's tch actor and the actors' pure-Rust inference agree on exported weights, in
/// the world's frame and in the goal frame.
#[test]
fn exported_weights_run_the_same_in_the_actor_crate() {
    exported_weights_run_the_same(false);
    exported_weights_run_the_same(true);
}

fn exported_weights_run_the_same(goal_frame: bool) {
    use actor::policy::mlp::{Exploration, MlpPolicy};
    let scenario = paper_scenario();
    let hp = MaddpgConfig { goal_frame, ..MaddpgConfig::default() };
    let mut learner = Maddpg::new(&hp, &scenario, 21, Device::Cpu).unwrap();
    // Move the weights off their initialisation so that every layer is exercised.
    let _ = learner.actors.online.normal_(0.0, 0.3);
    let weights = learner.export(7);
    assert_eq!(weights.version, 7);
    let shape = proto::config::PolicyShape { goal_frame, ..Default::default() };
    let mut policy = MlpPolicy::new(&weights, &scenario, &shape, Exploration::Greedy).unwrap();
    let envs = 33;
    let obs: Vec<f32> = uniforms(envs * 3 * 60, 8).iter().map(|u| 4.0 * u - 2.0).collect();
    let rust = policy.forward(&obs).to_vec();
    let tch_logits = learner.actor_logits(&Tensor::from_slice(&obs).view([envs as i64, 3, 60]));
    let tch_logits = Vec::<f32>::try_from(tch_logits.contiguous().flatten(0, -1)).unwrap();
    assert_eq!(rust.len(), tch_logits.len());
    for (k, (r, t)) in rust.iter().zip(&tch_logits).enumerate() {
        assert!((r - t).abs() <= 1e-5 * r.abs().max(1.0), "logit {k}: actor crate {r}, learner {t}");
    }
}

/// The round with `share_parameters` and `reward_heads`, by autograd: one actor and one critic
/// for the team, trained on the mean of the bodyguards' losses; a global critic reads the team
/// starting from the bodyguard it values, and has one output per reward term. With
/// `own_term_critic = "local"` the second term is a second, local critic's instead.
fn naive_shared_round(agent: &mut Agent, batch: &Batch, noise: &[f32], hp: &MaddpgConfig, reward: &Reward) {
    let (b, n, u) = (batch.obs.size()[0], batch.obs.size()[1], batch.act.size()[2]);
    let g = -(-Tensor::from_slice(noise).view([2, n, u, b]).log()).log();
    let critic_input = |i: i64, obs: &Tensor, act: &[Tensor]| match hp.critic {
        CriticKind::Global => {
            let from_i: Vec<i64> = (0..n).map(|k| (i + k) % n).collect();
            let obs = obs.index_select(1, &Tensor::from_slice(&from_i)).reshape([b, -1]);
            let act: Vec<&Tensor> = match hp.teammate_actions {
                TeammateActions::Unread => vec![&act[i as usize]],
                _ => from_i.iter().map(|&k| &act[k as usize]).collect(),
            };
            Tensor::cat(&[obs, Tensor::cat(&act, 1)], 1)
        }
        CriticKind::Local if hp.teammate_velocities => local_input_with_velocities(i, obs, act),
        CriticKind::Local => local_input(i, obs, act),
    };
    let (threat, ring, speak) = reward_terms(batch, reward);
    let rewards = Tensor::stack(&[threat * hp.train_threat_weight, ring * hp.train_ring_weight + speak], 2);
    let (rewards, own_rewards) = match &agent.own_term {
        Some(_) => (rewards.narrow(2, 0, 1), Some(rewards.narrow(2, 1, 1))),
        None => (rewards, None),
    };
    let batch_act: Vec<Tensor> = (0..n).map(|j| batch.act.select(1, j)).collect();
    let next_act: Vec<Tensor> = (0..n)
        .map(|j| {
            tch::no_grad(|| {
                gumbel_softmax(
                    &mlp(&agent.target_actor, &batch.next_obs.select(1, j)),
                    &g.get(0).get(j).transpose(0, 1),
                    hp.gumbel_temperature,
                )
            })
        })
        .collect();
    agent.step += 1;
    // One critic's gradients of its TD loss, summed over its outputs, mean over the bodyguards.
    let td_gradients = |params: &[Tensor],
                        target: &[Tensor],
                        input: &dyn Fn(i64, &Tensor, &[Tensor]) -> Tensor,
                        rewards: &Tensor| {
        let critic: Vec<Tensor> = params.iter().map(|p| p.detach().set_requires_grad(true)).collect();
        let mut loss = Tensor::zeros([], (Kind::Float, Device::Cpu));
        for i in 0..n {
            let y = tch::no_grad(|| {
                let next_q = mlp(target, &input(i, &batch.next_obs, &next_act));
                rewards.select(1, i) + hp.gamma * (1.0f64 - &batch.done).unsqueeze(1) * next_q
            });
            let q = mlp(&critic, &input(i, &batch.obs, &batch_act));
            loss += (q - y).square().sum_dim_intlist(&[1i64][..], false, Kind::Float).mean(Kind::Float)
                / n as f64;
        }
        Tensor::run_backward(&[loss], &critic, false, false)
    };
    let grads = td_gradients(&agent.critic, &agent.target_critic, &critic_input, &rewards);
    let (actor_state, critic_state) = agent.adam.split_at_mut(agent.actor.len());
    adam_step(&mut agent.critic, &grads, critic_state, agent.step, hp);
    if let (Some(own_term), Some(own_rewards)) = (&mut agent.own_term, &own_rewards) {
        let grads = td_gradients(&own_term.critic, &own_term.target, &local_input, own_rewards);
        adam_step(&mut own_term.critic, &grads, &mut own_term.adam, agent.step, hp);
    }
    let actor: Vec<Tensor> = agent.actor.iter().map(|p| p.detach().set_requires_grad(true)).collect();
    let sample = |i: i64| {
        let logits = mlp(&actor, &batch.obs.select(1, i));
        let own = gumbel_softmax(&logits, &g.get(1).get(i).transpose(0, 1), hp.gumbel_temperature);
        (logits, own)
    };
    let teammates: Vec<Tensor> = match hp.teammate_actions {
        TeammateActions::Replayed | TeammateActions::Unread => batch_act,
        TeammateActions::Current => (0..n).map(|j| sample(j).1.detach()).collect(),
        // Not held: each critic's loss below reaches every sample's actor.
        TeammateActions::Differentiated => (0..n).map(|j| sample(j).1).collect(),
    };
    let mut loss = Tensor::zeros([], (Kind::Float, Device::Cpu));
    for i in 0..n {
        let (logits, own) = sample(i);
        let mut act: Vec<Tensor> = teammates.iter().map(Tensor::shallow_clone).collect();
        act[i as usize] = own;
        let mut q = mlp(&agent.critic, &critic_input(i, &batch.obs, &act)).sum_dim_intlist(
            &[1i64][..],
            false,
            Kind::Float,
        );
        if let Some(own_term) = &agent.own_term {
            q += mlp(&own_term.critic, &local_input(i, &batch.obs, &act)).squeeze_dim(1);
        }
        loss += (-q.mean(Kind::Float) + hp.logits_l2 * logits.square().mean(Kind::Float)) / n as f64;
    }
    let grads = Tensor::run_backward(&[loss], &actor, false, false);
    adam_step(&mut agent.actor, &grads, actor_state, agent.step, hp);
    tch::no_grad(|| {
        for (t, p) in agent
            .target_actor
            .iter_mut()
            .zip(&agent.actor)
            .chain(agent.target_critic.iter_mut().zip(&agent.critic))
        {
            *t = &*t * (1.0 - hp.tau) + p * hp.tau;
        }
        if let Some(own_term) = &mut agent.own_term {
            for (t, p) in own_term.target.iter_mut().zip(&own_term.critic) {
                *t = &*t * (1.0 - hp.tau) + p * hp.tau;
            }
        }
    });
}

fn shared_matches_naive(critic: CriticKind, slices: i64) {
    shared_matches_naive_with(critic, slices, TeammateActions::Replayed);
}

fn shared_matches_naive_with(critic: CriticKind, slices: i64, teammate_actions: TeammateActions) {
    shared_matches_naive_split(critic, slices, teammate_actions, OwnTermCritic::Same);
}

fn shared_matches_naive_split(
    critic: CriticKind,
    slices: i64,
    teammate_actions: TeammateActions,
    own_term_critic: OwnTermCritic,
) {
    shared_matches_naive_for(shared_round_config(critic, teammate_actions, own_term_critic), slices);
}

/// Shared parameters, with reward heads or the split, and the options the naive shared round
/// follows.
fn shared_round_config(
    critic: CriticKind,
    teammate_actions: TeammateActions,
    own_term_critic: OwnTermCritic,
) -> MaddpgConfig {
    MaddpgConfig {
        critic,
        teammate_actions,
        share_parameters: true,
        reward_heads: own_term_critic == OwnTermCritic::Same,
        own_term_critic,
        train_threat_weight: 2.0,
        train_ring_weight: 0.5,
        // Adam's first step is lr·g/(|g| + ε): for a unit that is dead on the whole batch, g is
        // rounding noise of order 1e-9 and ε = 1e-8 would turn that noise into steps of ±lr,
        // different in the two computations. A larger ε keeps the comparison about the maths.
        adam_eps: 1e-3,
        ..MaddpgConfig::default()
    }
}

/// `hp`'s shared rounds (`share_parameters`, with reward heads or the split) against the naive
/// shared round.
fn shared_matches_naive_for(hp: MaddpgConfig, slices: i64) {
    let (critic, teammate_actions, own_term_critic) = (hp.critic, hp.teammate_actions, hp.own_term_critic);
    let scenario = paper_scenario();
    let mut learner = Maddpg::new(&hp, &scenario, 12, Device::Cpu).unwrap();
    learner.slices = Some(slices);
    let mut naive = unstack(&learner, 0);
    let b = 64;
    for round in 0..4 {
        let batch = random_batch(b, &scenario, 300 + round);
        let noise = uniforms(2 * scenario.bodyguards * scenario.act_dim() * b, 400 + round);
        let _ = tch::no_grad(|| learner.update_with_noise(&batch, None, None, &noise));
        naive_shared_round(&mut naive, &batch, &noise, &hp, &scenario.reward);
    }
    let initial = Maddpg::new(&hp, &scenario, 12, Device::Cpu).unwrap();
    for i in 0..scenario.bodyguards as i64 {
        let stacked = unstack(&learner, i);
        assert_eq!(stacked.own_term.is_some(), own_term_critic == OwnTermCritic::Local);
        if let Some(got) = &stacked.own_term {
            let moved = max_difference(&got.critic, &unstack(&initial, i).own_term.expect("split").critic);
            assert!(moved > 1e-3, "the rounds left agent {i}'s own-term critic where it started");
        }
        for (what, got, want) in networks(&stacked, &naive) {
            let diff = max_difference(got, want);
            assert!(
                diff < 1e-5,
                "{critic:?} shared critic, {teammate_actions:?} teammates, {own_term_critic:?} own term, {slices} slices: agent {i}'s {what} differs by {diff}"
            );
        }
    }
}

/// A local critic of the own term: the first critic learns the team's term alone, the second
/// the own term from the bodyguard's own inputs, and the actor climbs their sum.
#[test]
fn shared_rounds_with_a_local_own_term_critic_equal_naive_shared_rounds() {
    for critic in [CriticKind::Global, CriticKind::Local] {
        shared_matches_naive_split(critic, 2, TeammateActions::Replayed, OwnTermCritic::Local);
    }
    shared_matches_naive_split(CriticKind::Global, 1, TeammateActions::Current, OwnTermCritic::Local);
}

#[test]
fn shared_global_round_with_reward_heads_equals_naive_shared_round() {
    shared_matches_naive(CriticKind::Global, 2);
}

#[test]
fn shared_local_round_with_reward_heads_equals_naive_shared_round() {
    shared_matches_naive(CriticKind::Local, 2);
}

/// `steps` steps of `envs` worlds under `policy`, through the actor's batching and the replay
/// buffer as training sees them, as one batch of every transition; and the ring violations
/// the worlds counted.
fn rollout_batch(policy: PolicySpec, envs: usize, steps: usize, seed: u64) -> (Batch, u64) {
    use actor::experience::BatchBuilder;
    use actor::rollout::Rollout;
    use actor::vec_env::VecEnv;
    let scenario = std::sync::Arc::new(paper_scenario());
    let config = Config { scenario: (*scenario).clone(), ..Config::default() };
    let mut rollout = Rollout::new(VecEnv::new(std::sync::Arc::clone(&scenario), envs, seed, true));
    let mut acting = policy.build(&config, 9).unwrap();
    let mut builder = BatchBuilder::new("test", &rollout);
    let mut violations = 0u64;
    for _ in 0..steps {
        rollout.step(acting.as_mut());
        violations += (0..envs).map(|e| rollout.envs().report(e).ring_violations as u64).sum::<u64>();
        builder.record(&rollout, 0, None);
    }
    let sent = builder.len() as u64;
    let wire = builder.take(0, sent);
    let (n, a) = (wire.len() as i64, scenario.bodyguards as i64);
    let mut replay =
        ReplayBuffer::new(wire.len(), scenario.bodyguards, scenario.obs_dim(), scenario.act_dim()).unwrap();
    replay.insert_batch(&wire).unwrap();
    let batch = Batch {
        obs: Tensor::from_slice(&replay.obs).view([n, a, -1]),
        act: Tensor::from_slice(&replay.act).view([n, a, -1]),
        rew: Tensor::from_slice(&replay.rew).view([n, a]),
        next_obs: Tensor::from_slice(&replay.next_obs).view([n, a, -1]),
        done: Tensor::from_slice(&replay.done),
        ahead: None,
    };
    (batch, violations)
}

/// The reward split recovers the world's terms: on real rollouts every bodyguard's threat
/// term is the team's one residual threat, and the ring term counts the violations.
#[test]
fn reward_terms_recover_the_worlds_threat_and_ring_terms() {
    let (batch, violations) = rollout_batch(PolicySpec::Random, 8, 60, 5);
    let (threat, ring, speak) = reward_terms(&batch, &paper_scenario().reward);
    let spread = f64::try_from((&threat - threat.select(1, 0).unsqueeze(1)).abs().max()).unwrap();
    assert!(spread < 1e-6, "bodyguards' threat terms differ by {spread}");
    let max_threat = f64::try_from(threat.max()).unwrap();
    let min_threat = f64::try_from(threat.min()).unwrap();
    assert!(max_threat <= 1e-6 && min_threat >= -1.0 - 1e-6, "threat term outside [-1, 0]");
    assert!(min_threat < -1e-3, "no step of the rollout was threatened: the test proves nothing");
    let counted = f64::try_from(-ring.sum(Kind::Float)).unwrap();
    assert_eq!(counted as u64, violations);
    assert!(f64::try_from(speak.min()).unwrap() < 0.0, "the random team never spoke");
}

/// The scheduled threat weight starts at its initial value, reaches `train_threat_weight`
/// after the schedule's rounds and stays there, and is the weight the training terms carry.
#[test]
fn the_threat_weight_moves_from_its_initial_value_over_the_schedule() {
    let (batch, _) = rollout_batch(PolicySpec::Random, 8, 60, 5);
    let scenario = paper_scenario();
    let hp = MaddpgConfig {
        train_threat_weight: 1.0,
        train_threat_weight_initial: Some(6.0),
        train_threat_schedule_rounds: 100,
        ..MaddpgConfig::default()
    };
    let mut learner = Maddpg::new(&hp, &scenario, 1, Device::Cpu).unwrap();
    let (world_threat, ring, speak) = reward_terms(&batch, &scenario.reward);
    for (round, weight) in [(0, 6.0), (50, 3.5), (100, 1.0), (250, 1.0)] {
        learner.rounds = round;
        assert_eq!(learner.train_threat_weight(), weight, "round {round}");
        // The critics' reward, not only its terms: at the schedule's end the weights are all
        // 1, and the reward must still be the one the schedule reached.
        let expected = (&world_threat * weight + &ring + &speak).unsqueeze(-1);
        let error = f64::try_from((learner.training_reward(&batch) - expected).abs().max()).unwrap();
        assert!(error < 1e-5, "round {round}: the trained reward is off by {error}");
    }
    let unscheduled = MaddpgConfig { train_threat_weight: 2.0, ..MaddpgConfig::default() };
    assert_eq!(Maddpg::new(&unscheduled, &scenario, 1, Device::Cpu).unwrap().train_threat_weight(), 2.0);
}

/// The threat redone from each bodyguard's observation is the world's own: the threat term of
/// the reward, on real rollouts, for every bodyguard's view.
#[test]
fn the_threat_from_an_observation_is_the_worlds() {
    let scenario = paper_scenario();
    let (batch, _) = rollout_batch(PolicySpec::ThreatVector, 16, 100, 3);
    let (threat, _, _) = reward_terms(&batch, &scenario.reward);
    let (with, without) = blocking::ThreatGeometry::new(&scenario).threat_with_and_without(&batch.next_obs);
    let error = (&with + &threat).abs();
    let close = f64::try_from(error.le(1e-4).to_kind(Kind::Float).mean(Kind::Float)).unwrap();
    assert!(close > 0.999, "only {close} of the bodyguard-steps agree with the world's threat");
    let shares = &without - &with;
    assert!(f64::try_from(shares.min()).unwrap() >= -1e-6, "a bodyguard's share of the blocking is negative");
    let helped = f64::try_from(shares.gt(1e-3).to_kind(Kind::Float).mean(Kind::Float)).unwrap();
    assert!(helped > 0.05, "threat-vector's bodyguards blocked on only {helped} of their steps");
}

/// Smoothed over a vanishing width the threat is the world's again (`train_smoothing`); over
/// a real width it lies between the threat with no bodyguards and the world's blocked one
/// where the discs are far from every line of sight, and moves where they are near one.
#[test]
fn the_smoothed_threat_narrows_to_the_worlds_and_has_a_slope_near_a_line_of_sight() {
    let scenario = paper_scenario();
    let (batch, _) = rollout_batch(PolicySpec::ThreatVector, 16, 100, 3);
    let geometry = blocking::ThreatGeometry::new(&scenario);
    let (with, _) = geometry.threat_with_and_without(&batch.next_obs);
    let narrow = geometry.smooth_threat(&batch.next_obs, 1e-5);
    let close =
        f64::try_from((&narrow - &with).abs().le(1e-3).to_kind(Kind::Float).mean(Kind::Float)).unwrap();
    assert!(close > 0.995, "only {close} of the bodyguard-steps agree with the unsmoothed threat");

    // One bystander 0.2 from the VIP along x, and a bodyguard at `y` across the line of sight.
    let (o, a) = (scenario.obs_dim() as i64, scenario.bodyguards as i64);
    let threat_with_guard_at = |y: f32| -> f64 {
        let mut obs = vec![0f32; (a * o) as usize];
        let own_minus_vip = actor::world::observe::OWN_MINUS_VIP;
        // Bodyguard 0 at (0.1, y), the VIP at the origin; teammates and other bystanders far off.
        obs[own_minus_vip] = 0.1;
        obs[own_minus_vip + 1] = y;
        let others = 8;
        for k in 0..(a as usize - 1) * 2 {
            obs[others + k] = 5.0;
        }
        let crowd = others + 2 * (a as usize - 1);
        for k in 0..scenario.observation.nearest_bystanders {
            // Relative to the bodyguard: bystander 0 at (0.2, 0), the rest 5 away.
            let (x, yy) = if k == 0 { (0.1, -y) } else { (5.0, 5.0) };
            obs[crowd + 4 * k] = x;
            obs[crowd + 4 * k + 1] = yy;
        }
        let obs = Tensor::from_slice(&obs).view([1, a, o]).narrow(1, 0, 1);
        f64::try_from(geometry.smooth_threat(&obs, 0.03).squeeze()).unwrap()
    };
    let unblocked = threat_with_guard_at(1.0);
    assert!(unblocked > 0.05, "the bystander is a threat: {unblocked}");
    let on_the_line = threat_with_guard_at(0.0);
    assert!(on_the_line < 0.1 * unblocked, "a disc on the line blocks: {on_the_line} of {unblocked}");
    let edge = threat_with_guard_at(scenario.bodyguard.size);
    assert!(
        (edge / unblocked - 0.5).abs() < 0.05,
        "at the disc's edge half gets through: {edge} of {unblocked}"
    );
    let (nearer, farther) = (threat_with_guard_at(0.07), threat_with_guard_at(0.09));
    assert!(farther - nearer > 0.05 * unblocked, "no slope across the edge: {nearer} → {farther}");
}

/// With a vanishing width, `train_smoothing` trains on the reward it smooths: both terms equal
/// the unsmoothed ones almost everywhere on real rollouts, and with a real width they differ.
#[test]
fn training_terms_smoothed_over_a_vanishing_width_are_the_rewards() {
    let scenario = paper_scenario();
    let (batch, _) = rollout_batch(PolicySpec::ThreatVector, 16, 100, 3);
    let terms = |width: f64| {
        let hp = MaddpgConfig { train_smoothing: width, ..MaddpgConfig::default() };
        Maddpg::new(&hp, &scenario, 1, Device::Cpu).unwrap().training_terms(&batch)
    };
    let share_close = |a: &Tensor, b: &Tensor| {
        f64::try_from((a - b).abs().le(1e-3).to_kind(Kind::Float).mean(Kind::Float)).unwrap()
    };
    let (threat, own) = terms(0.0);
    let (narrow_threat, narrow_own) = terms(1e-6);
    assert!(share_close(&threat, &narrow_threat) > 0.995, "the narrow threat is not the world's");
    assert!(share_close(&own, &narrow_own) > 0.995, "the narrow ring term is not the world's");
    let (wide_threat, wide_own) = terms(0.03);
    assert!(share_close(&threat, &wide_threat) < 0.999 && share_close(&own, &wide_own) < 0.999);
}

/// `follow_slopes` climbs the slope it is given: with every bodyguard's slope toward +x, a few
/// steps raise the actors' x movement; with the hold alone, they pull it back toward none.
#[test]
fn following_a_slope_moves_the_actor_along_it_and_the_hold_pulls_it_back() {
    let scenario = paper_scenario();
    let batch = random_batch(64, &scenario, 5);
    let mut learner = Maddpg::new(&MaddpgConfig::default(), &scenario, 2, Device::Cpu).unwrap();
    let (a, u) = (scenario.bodyguards as i64, scenario.act_dim());
    let mut toward_x = vec![0f32; u];
    toward_x[1] = 1.0;
    toward_x[2] = -1.0;
    let slope =
        Tensor::from_slice(&toward_x).view([1, 1, u as i64]).expand([64, a, u as i64], false).contiguous();
    let x_movement = |learner: &Maddpg| {
        let soft = learner.actor_logits(&batch.obs).narrow(2, 0, MOVE_CHOICES as i64).softmax(2, Kind::Float);
        f64::try_from((soft.select(2, 1) - soft.select(2, 2)).mean(Kind::Float)).unwrap()
    };
    let before = x_movement(&learner);
    for _ in 0..10 {
        learner.follow_slopes(&batch.obs, &slope, 64 * a, 0.0, 3e-3);
    }
    let pushed = x_movement(&learner);
    assert!(pushed > before + 0.1, "x movement {before} → {pushed}");
    for _ in 0..100 {
        learner.follow_slopes(&batch.obs, &slope.zeros_like(), 1, 1.0, 3e-3);
    }
    let held = x_movement(&learner);
    assert!(held.abs() < 0.5 * pushed.abs(), "the hold left x movement at {held} (from {pushed})");
}

#[test]
fn cloning_gradient_equals_autograd_of_the_force_space_loss() {
    assert_cloning_gradient_is_autograds(CriticKind::Global, false, false, false, false);
}

/// The same with actors in the goal frame, against a reference that turns each observation
/// with the actor crate's tables (`GoalFrame`) and turns the logits back by a gather that
/// autograd differentiates: the learner's tensor frame chooses, turns and back-propagates as
/// the actors' own does. As the goal-frame arm trains: shared, residual.
#[test]
fn goal_frame_cloning_gradient_equals_autograd_through_the_actor_crates_frame() {
    assert_cloning_gradient_is_autograds(CriticKind::Global, false, false, false, true);
    assert_cloning_gradient_is_autograds(CriticKind::Global, false, true, true, true);
}

/// Agent logits for `obs` (`[B, obs_dim]`) as `actor::policy::mlp` makes them in the goal
/// frame, differentiable in `actor`.
fn naive_goal_frame_logits(actor: &[Tensor], obs: &Tensor, scenario: &Scenario) -> Tensor {
    use actor::policy::frame::GoalFrame;
    let frame = GoalFrame::new(scenario);
    let (b, d, u) = (obs.size()[0], obs.size()[1] as usize, scenario.act_dim());
    let rows = Vec::<f32>::try_from(obs.contiguous().view(-1)).unwrap();
    let (mut turned, mut back) = (vec![0f32; rows.len()], Vec::new());
    for (row, out) in rows.chunks_exact(d).zip(turned.chunks_exact_mut(d)) {
        let k = frame.symmetry_of(row);
        frame.turn(k, row, out);
        back.extend((0..u).map(|c| if c < MOVE_CHOICES { frame.moves[k][c] as i64 } else { c as i64 }));
    }
    let logits = mlp(actor, &Tensor::from_slice(&turned).view([b, d as i64]));
    logits.gather(1, &Tensor::from_slice(&back).view([b, u as i64]), false)
}

/// With the Q-filter, the same loss counted only where the critic, written out naively,
/// values the demonstrated action above the actor's own: for a global and a local critic,
/// and as `configs/mall.toml` has it, a shared (rotated) critic of a residual actor.
#[test]
fn q_filtered_cloning_gradient_equals_autograd_under_the_critics_mask() {
    assert_cloning_gradient_is_autograds(CriticKind::Global, true, false, false, false);
    assert_cloning_gradient_is_autograds(CriticKind::Local, true, false, false, false);
    assert_cloning_gradient_is_autograds(CriticKind::Global, true, true, true, false);
}

/// The Q-filter of a global critic that reads only its own agent's action
/// (`teammate_actions = "unread"`), independent and shared.
#[test]
fn q_filtered_cloning_under_a_critic_that_reads_only_its_own_action_equals_autograd() {
    for shared in [false, true] {
        assert_cloning_gradient_is_autograds_with(
            CriticKind::Global,
            true,
            shared,
            true,
            false,
            TeammateActions::Unread,
        );
    }
}

fn assert_cloning_gradient_is_autograds(
    critic: CriticKind,
    q_filter: bool,
    shared: bool,
    residual: bool,
    goal_frame: bool,
) {
    assert_cloning_gradient_is_autograds_with(
        critic,
        q_filter,
        shared,
        residual,
        goal_frame,
        TeammateActions::Replayed,
    );
}

fn assert_cloning_gradient_is_autograds_with(
    critic: CriticKind,
    q_filter: bool,
    shared: bool,
    residual: bool,
    goal_frame: bool,
    teammate_actions: TeammateActions,
) {
    let mut scenario = paper_scenario();
    scenario.observation.shield_advice = residual;
    let advice_at = scenario.shield_advice_offset().map(|at| at as i64);
    let hp = MaddpgConfig {
        critic,
        cloning_q_filter: q_filter,
        cloning_weight: 1.0,
        share_parameters: shared,
        residual,
        goal_frame,
        teammate_actions,
        ..MaddpgConfig::default()
    };
    let learner = Maddpg::new(&hp, &scenario, 5, Device::Cpu).unwrap();
    let (b, weight) = (48, 2.5);
    let demo = random_batch(b, &scenario, 77);
    let st = Stacking::unsliced(scenario.bodyguards as i64, b as i64);
    let (grads, loss) = tch::no_grad(|| learner.cloning_gradient(&demo, &st, weight, q_filter));
    let demonstrated: Vec<Tensor> = (0..3).map(|j| demo.act.select(1, j)).collect();
    let u = scenario.act_dim() as i64;
    let advice = |i: i64| advice_at.map(|at| naive_advice(&demo.obs.select(1, i), at, u));
    // A shared global critic reads the team from the agent it values on (`TeamView::Rotated`).
    let critic_input = |i: i64, act: &[Tensor]| match critic {
        CriticKind::Global => {
            let from_i: Vec<i64> = (0..3).map(|k| if shared { (i + k) % 3 } else { k }).collect();
            let obs = demo.obs.index_select(1, &Tensor::from_slice(&from_i)).reshape([b as i64, -1]);
            let act: Vec<&Tensor> = match teammate_actions {
                TeammateActions::Unread => vec![&act[i as usize]],
                _ => from_i.iter().map(|&k| &act[k as usize]).collect(),
            };
            Tensor::cat(&[obs, Tensor::cat(&act, 1)], 1)
        }
        CriticKind::Local => Tensor::cat(&[demo.obs.select(1, i), act[i as usize].shallow_clone()], 1),
    };
    let mut kept_somewhere = (false, false);
    for i in 0..scenario.bodyguards as i64 {
        let agent = unstack(&learner, i);
        let actor: Vec<Tensor> = agent.actor.iter().map(|p| p.detach().set_requires_grad(true)).collect();
        let logits = if goal_frame {
            naive_goal_frame_logits(&actor, &demo.obs.select(1, i), &scenario)
        } else {
            mlp(&actor, &demo.obs.select(1, i))
        };
        let soft = gumbel_softmax(&logits, &Tensor::zeros([1], (Kind::Float, Device::Cpu)), 1.0);
        let mask = if q_filter {
            tch::no_grad(|| {
                let mut own = demonstrated.iter().map(Tensor::shallow_clone).collect::<Vec<_>>();
                own[i as usize] = advice(i).map_or_else(|| soft.detach(), |a| soft.detach() + a);
                let q_demo = mlp(&agent.critic, &critic_input(i, &demonstrated)).squeeze_dim(1);
                let q_own = mlp(&agent.critic, &critic_input(i, &own)).squeeze_dim(1);
                q_demo.gt_tensor(&q_own).to_kind(Kind::Float)
            })
        } else {
            Tensor::ones([b as i64], (Kind::Float, Device::Cpu))
        };
        let kept = f64::try_from(mask.sum(Kind::Float)).unwrap();
        kept_somewhere = (kept_somewhere.0 || kept > 0.0, kept_somewhere.1 || kept < b as f64);
        // A residual actor clones what the demonstration adds to the advice.
        let target = advice(i).map_or_else(|| demo.act.select(1, i), |a| demo.act.select(1, i) - a);
        let error = (&soft - target) * mask.unsqueeze(1);
        // The force a movement makes, (a1 − a2, a3 − a4), and the utterance as it is.
        let force = Tensor::stack(
            &[error.select(1, 1) - error.select(1, 2), error.select(1, 3) - error.select(1, 4)],
            1,
        );
        let naive = (force.square().sum(Kind::Float)
            + error.narrow(1, 5, error.size()[1] - 5).square().sum(Kind::Float))
            * (weight / b as f64);
        let want = Tensor::run_backward(&[&naive], &actor, false, false);
        let got: Vec<Tensor> =
            grads.iter().map(|g| g.get(i)).map(|g| if g.size()[0] == 1 { g.view(-1) } else { g }).collect();
        let got: Vec<Tensor> = got.iter().zip(&want).map(|(g, w)| g.reshape(w.size().as_slice())).collect();
        assert!(
            max_difference(&got, &want) < 1e-5,
            "agent {i}: gradient differs by {}",
            max_difference(&got, &want)
        );
        let loss_i = f64::try_from(loss.get(i)).unwrap();
        let naive = f64::try_from(naive.detach()).unwrap();
        assert!(
            (loss_i - naive).abs() < 1e-4 * naive.abs().max(1.0),
            "agent {i}: loss {loss_i} against {naive}"
        );
    }
    if q_filter {
        // A random critic must split the demonstrations, or the mask was not tested.
        assert_eq!(kept_somewhere, (true, true), "the Q-filter kept all or none of them");
    }
}

/// The n-step target by hand: each step a sample's episode reached counts at γ^k, reweighted
/// as the one step's reward is, and the bootstrap's discount is γ^k (1 − done) of the last
/// step (where the replay repeats a sample's last reached step).
#[test]
fn n_step_target_discounts_each_step_its_episode_reached() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig { n_step: 3, train_threat_weight: 2.0, ..MaddpgConfig::default() };
    let learner = Maddpg::new(&hp, &scenario, 5, Device::Cpu).unwrap();
    let b = 4;
    let mut batch = random_batch(b, &scenario, 1);
    let steps = vec![random_batch(b, &scenario, 2), random_batch(b, &scenario, 3)];
    let reached = [[1f32, 1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 1.0]];
    let rewards: Vec<Vec<f32>> = std::iter::once(&batch)
        .chain(&steps)
        .map(|s| Vec::<f32>::try_from(learner.training_reward(s).flatten(0, -1)).unwrap())
        .collect();
    let last_done = Vec::<f32>::try_from(&steps[1].done).unwrap();
    batch.ahead = Some(Ahead { steps, reached: reached.iter().map(|r| Tensor::from_slice(r)).collect() });
    let (reward, last, discount) = learner.n_step_target(&batch);
    assert!(std::ptr::eq(last, &batch.ahead.as_ref().unwrap().steps[1]));
    let reward = Vec::<f32>::try_from(reward.flatten(0, -1)).unwrap();
    let discount = Vec::<f32>::try_from(discount).unwrap();
    let (a, gamma) = (scenario.bodyguards, hp.gamma as f32);
    for s in 0..b {
        let taken = 1 + reached.iter().filter(|r| r[s] == 1.0).count() as i32;
        let want = gamma.powi(taken) * (1.0 - last_done[s]);
        assert!((discount[s] - want).abs() < 1e-6, "sample {s}: discount {} against {want}", discount[s]);
        for i in 0..a {
            let k = s * a + i;
            let want = rewards[0][k]
                + gamma * reached[0][s] * rewards[1][k]
                + gamma * gamma * reached[1][s] * rewards[2][k];
            assert!(
                (reward[k] - want).abs() < 1e-5,
                "sample {s} agent {i}: reward {} against {want}",
                reward[k]
            );
        }
    }
}

/// A shared deep-sets critic of `critic`'s view, at a learning rate that fits one minibatch in
/// a few dozen rounds.
fn crowd_critic_config(critic: CriticKind) -> MaddpgConfig {
    MaddpgConfig {
        critic,
        critic_architecture: CriticArchitecture::DeepSets,
        share_parameters: true,
        lr: 0.003,
        ..MaddpgConfig::default()
    }
}

/// The crowd critic trains: rounds on one minibatch bring its TD error down, for the global
/// and the local critic, and it is refused where it has no twin or Q-filter.
#[test]
fn the_crowd_critic_fits_its_targets() {
    let scenario = paper_scenario();
    for critic in [CriticKind::Global, CriticKind::Local] {
        let hp = crowd_critic_config(critic);
        let mut learner = Maddpg::new(&hp, &scenario, 8, Device::Cpu).unwrap();
        let batch = random_batch(64, &scenario, 9);
        let losses: Vec<f32> = (0..60).map(|_| learner.update(&batch, None).critic_loss[0]).collect();
        assert!(losses.iter().all(|l| l.is_finite()));
        assert!(losses[59] < 0.5 * losses[0], "{critic:?}: critic loss {} → {}", losses[0], losses[59]);
        let q = learner.q_values(&batch.obs, &batch.act);
        assert_eq!(q.size(), [64, scenario.bodyguards as i64, 1]);
    }
    let twin = MaddpgConfig {
        critic_architecture: CriticArchitecture::DeepSets,
        twin_critics: true,
        ..MaddpgConfig::default()
    };
    let err = Maddpg::new(&twin, &scenario, 1, Device::Cpu).err().expect("no twin crowd critics");
    assert!(err.to_string().contains("deep-sets"), "{err}");
}

/// With a local critic of the own term, the crowd critic values the team's term alone: its
/// first round is the one a crowd critic makes on a reward without the own term (no ring
/// weight, no speaking penalty), for the global and the local crowd critic. The local critic
/// learns the own term, `q_values` returns it as the second head, and its slope reaches the
/// actor.
#[test]
fn a_crowd_critic_beside_a_local_own_term_critic_values_the_teams_term() {
    let mut scenario = paper_scenario();
    scenario.reward.speak_penalty = 0.0;
    let b = 64;
    let batch = random_batch(b, &scenario, 21);
    let noise = uniforms(2 * scenario.bodyguards * scenario.act_dim() * b, 22);
    for critic in [CriticKind::Global, CriticKind::Local] {
        let crowd = crowd_critic_config(critic);
        let split = MaddpgConfig { own_term_critic: OwnTermCritic::Local, ..crowd.clone() };
        let team_term_only = MaddpgConfig { train_ring_weight: 0.0, ..crowd };
        let mut with_split = Maddpg::new(&split, &scenario, 8, Device::Cpu).unwrap();
        let mut without = Maddpg::new(&team_term_only, &scenario, 8, Device::Cpu).unwrap();
        let _ = tch::no_grad(|| with_split.update_with_noise(&batch, None, None, &noise));
        let _ = tch::no_grad(|| without.update_with_noise(&batch, None, None, &noise));
        let critic_diff = max_difference(&with_split.critics.views, &without.critics.views);
        assert!(critic_diff < 1e-6, "{critic:?}: the crowd critics differ by {critic_diff}");
        let actor_diff = max_difference(&with_split.actors.views, &without.actors.views);
        assert!(actor_diff > 1e-6, "{critic:?}: the own term's slope did not reach the actor");

        let own_loss = |learner: &Maddpg| {
            let q = learner.q_values(&batch.obs, &batch.act);
            assert_eq!(q.size(), [b as i64, scenario.bodyguards as i64, 2]);
            let own = learner.training_terms(&batch).1;
            f64::try_from((q.select(2, 1) - own).square().mean(Kind::Float)).unwrap()
        };
        let before = own_loss(&with_split);
        for _ in 0..60 {
            with_split.update(&batch, None);
        }
        let after = own_loss(&with_split);
        assert!(after < 0.5 * before, "{critic:?}: the own-term critic's error {before} → {after}");
    }
}

/// `Stacking::sample_major` undoes `per_agent`, sliced or not (the deviation's centre goes
/// through both).
#[test]
fn sample_major_is_the_inverse_of_per_agent() {
    let team = Tensor::arange(6 * 3 * 4, (Kind::Float, Device::Cpu)).view([6, 3, 4]);
    for slices in [1, 2, 3] {
        let st = Stacking::sliced(3, 6, slices);
        let back = st.sample_major(&st.per_agent(&team));
        assert_eq!(
            Vec::<f32>::try_from(back.flatten(0, -1)).unwrap(),
            Vec::<f32>::try_from(team.flatten(0, -1)).unwrap()
        );
    }
}

/// Prioritised replay's importance weights scale each sample's critic loss: all 1 is the
/// uniform update to the bit, all 0 leaves the critic where it was (Adam steps by m/√v = 0).
#[test]
fn importance_weights_scale_each_samples_critic_loss() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig::default();
    let b = 32;
    let batch = random_batch(b, &scenario, 3);
    let noise = uniforms(2 * scenario.bodyguards * scenario.act_dim() * b, 4);
    let critic_after = |weights: Option<Tensor>| {
        let mut learner = Maddpg::new(&hp, &scenario, 5, Device::Cpu).unwrap();
        let _ = tch::no_grad(|| learner.update_with_noise(&batch, None, weights.as_ref(), &noise));
        unstack(&learner, 0).critic
    };
    let before = unstack(&Maddpg::new(&hp, &scenario, 5, Device::Cpu).unwrap(), 0).critic;
    let ones = Tensor::ones([b as i64], (Kind::Float, Device::Cpu));
    assert_eq!(max_difference(&critic_after(Some(ones.shallow_clone())), &critic_after(None)), 0.0);
    assert_eq!(max_difference(&critic_after(Some(ones.zeros_like())), &before), 0.0);
    assert!(max_difference(&critic_after(None), &before) > 0.0);
}

/// With `prioritised_replay_alpha`, rounds come to draw the one transition whose reward the
/// critic cannot yet explain far more often than the uniform 1 in 256.
#[test]
fn prioritised_rounds_draw_the_transition_the_critic_is_most_wrong_about() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig { batch_size: 64, prioritised_replay_alpha: 1.0, ..MaddpgConfig::default() };
    let mut learner = Maddpg::new(&hp, &scenario, 2, Device::Cpu).unwrap();
    let (a, o, u) = (scenario.bodyguards, scenario.obs_dim(), scenario.act_dim());
    let mut replay = ReplayBuffer::new(256, a, o, u).unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
    let mut act = vec![0.0; a * u];
    for i in 0..a {
        act[i * u] = 1.0;
        act[i * u + MOVE_CHOICES] = 1.0;
    }
    let outlier = 100;
    for slot in 0..256 {
        let obs: Vec<f32> = (0..a * o).map(|_| rng.random_range(-0.1..0.1)).collect();
        let reward = if slot == outlier { -50.0 } else { 0.0 };
        replay.insert(&obs, &act, &vec![reward; a], &obs, false).unwrap();
    }
    for _ in 0..20 {
        learner.round(&replay).unwrap();
    }
    let priorities = learner.priorities.as_ref().expect("made by the first round");
    let draw = priorities.draw(10_000, replay.len(), &mut rng).unwrap();
    let share = draw.rows.iter().filter(|&&r| r == outlier).count() as f64 / 10_000.0;
    assert!(share > 0.05, "the outlier is drawn {share} of the time");
    let outlier_weight = draw.weights[draw.rows.iter().position(|&r| r == outlier).unwrap()];
    assert!(outlier_weight < 1.0, "the most drawn sample must weigh least, got {outlier_weight}");
}
