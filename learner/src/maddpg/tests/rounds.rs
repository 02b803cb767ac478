//! The stacked, hand-differentiated round against a naive one: a loop over agents with their
//! own unstacked tensors, one `nn.Linear`-style first layer over the concatenated critic input,
//! autograd for every gradient and Adam written per tensor, exactly as the reference reads;
//! one per agent (`naive_round`) and shared (`naive_shared_round`), under every option of what
//! a critic reads.

use super::*;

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
        polyak_step(agent, hp.tau);
    }
}

/// Every target network of `agent` one Polyak step toward its online one, `θ' ← (1 − τ)θ' + τθ`.
fn polyak_step(agent: &mut Agent, tau: f64) {
    tch::no_grad(|| {
        for (t, p) in agent
            .target_actor
            .iter_mut()
            .zip(&agent.actor)
            .chain(agent.target_critic.iter_mut().zip(&agent.critic))
        {
            *t = &*t * (1.0 - tau) + p * tau;
        }
        if let Some(own_term) = &mut agent.own_term {
            for (t, p) in own_term.target.iter_mut().zip(&own_term.critic) {
                *t = &*t * (1.0 - tau) + p * tau;
            }
        }
    });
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

#[test]
fn stacked_local_round_equals_naive_per_agent_round() {
    stacked_matches_naive(CriticKind::Local, 2);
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
    polyak_step(agent, hp.tau);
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
