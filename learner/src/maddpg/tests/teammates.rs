//! What each critic reads of the teammates (`teammate_actions`, `teammate_velocities`,
//! `decoy_teammates`), and the teammates' slopes a global critic passes to every actor.

use super::*;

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
