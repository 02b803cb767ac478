//! The actor's terms beside the policy gradient: the cloning gradient against autograd (world
//! and goal frame, with and without the Q-filter), and `follow_slopes`.

use super::*;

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
