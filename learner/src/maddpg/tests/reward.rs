//! The reward the critics learn: the terms split off the stored reward, the threat weight's
//! schedule, the threat redone from an observation and smoothed, and n-step targets.

use super::*;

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
