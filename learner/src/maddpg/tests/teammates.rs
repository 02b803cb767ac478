//! What each critic reads of the teammates (`teammate_actions`, `teammate_velocities`,
//! `decoy_teammates`, `teammate_observations`), and the teammates' slopes a global critic
//! passes to every actor.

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

/// Which columns of agent j's observation an "own-derivable" critic i is meant not to read:
/// the teammate's velocity, and agent i's utterance as j heard it (j lists the others'
/// utterances in index order, skipping itself).
fn hidden_from(scenario: &Scenario, i: usize, j: usize) -> Vec<usize> {
    if i == j {
        return vec![];
    }
    let (a, dim_c) = (scenario.bodyguards, scenario.bodyguard.dim_c);
    let heard = (0..a).filter(|&m| m != j).position(|m| m == i).unwrap();
    let at = scenario.paper_obs_dim() - dim_c * (a - 1) + dim_c * heard;
    let velocity = actor::world::observe::OWN_VELOCITY;
    [velocity, velocity + 1].into_iter().chain(at..at + dim_c).collect()
}

/// The columns of a teammate's observation that a blend takes from it (the rest of its
/// place holds the critic's own agent's): the bystanders' positions relative to it, or its
/// own position from the VIP and its teammates' positions relative to it.
fn taken_by(scenario: &Scenario, which: TeammateObservations) -> Vec<usize> {
    let crowd_at = actor::world::observe::crowd_at(scenario.bodyguards);
    match which {
        TeammateObservations::CopiesWithBystanderOffsets => (0..scenario.observation.nearest_bystanders)
            .flat_map(|b| [crowd_at + 4 * b, crowd_at + 4 * b + 1])
            .collect(),
        TeammateObservations::CopiesWithTeamOffsets => (2..4).chain(8..crowd_at).collect(),
        TeammateObservations::CopiesWithOffsets => [
            taken_by(scenario, TeammateObservations::CopiesWithBystanderOffsets),
            taken_by(scenario, TeammateObservations::CopiesWithTeamOffsets),
        ]
        .concat(),
        _ => unreachable!("only the blends take columns"),
    }
}

/// Whether critic i is meant to read column c of agent j's observation under `which`.
fn reads(scenario: &Scenario, which: TeammateObservations, i: usize, j: usize, c: usize) -> bool {
    match which {
        _ if i == j => true,
        TeammateObservations::OwnDerivable => !hidden_from(scenario, i, j).contains(&c),
        TeammateObservations::CopiesWithoutVelocities => false,
        _ => taken_by(scenario, which).contains(&c),
    }
}

/// The columns of the place of agent j (in critic i's input) that `which` fills with zeros.
fn zeroed_in(scenario: &Scenario, which: TeammateObservations, i: usize, j: usize) -> Vec<usize> {
    let velocity = actor::world::observe::OWN_VELOCITY;
    match which {
        TeammateObservations::OwnDerivable => hidden_from(scenario, i, j),
        TeammateObservations::CopiesWithoutVelocities if i != j => vec![velocity, velocity + 1],
        _ => vec![],
    }
}

const READING_TEAMMATES: [TeammateObservations; 4] = [
    TeammateObservations::OwnDerivable,
    TeammateObservations::CopiesWithBystanderOffsets,
    TeammateObservations::CopiesWithTeamOffsets,
    TeammateObservations::CopiesWithOffsets,
];

/// Under each option that reads part of the teammates' observations (and the copies without
/// velocities, which read none), critic i's Q moves with every column of every agent's
/// observation that the option gives it, and with none of the others.
#[test]
fn a_global_critic_reads_of_its_teammates_observations_what_the_option_leaves() {
    let scenario = paper_scenario();
    let (a, f) = (scenario.bodyguards, scenario.obs_dim());
    let batch = random_batch(32, &scenario, 5);
    let other = random_batch(32, &scenario, 6);
    for which in READING_TEAMMATES.into_iter().chain([TeammateObservations::CopiesWithoutVelocities]) {
        let hp = MaddpgConfig { teammate_observations: which, ..MaddpgConfig::default() };
        let learner = Maddpg::new(&hp, &scenario, 11, Device::Cpu).unwrap();
        let q = learner.q_values(&batch.obs, &batch.act);
        for j in 0..a {
            for c in 0..f {
                let obs = batch.obs.copy();
                let column = |t: &Tensor| t.narrow(1, j as i64, 1).narrow(2, c as i64, 1);
                column(&obs).copy_(&column(&other.obs));
                let moved = learner.q_values(&obs, &batch.act) - &q;
                for i in 0..a {
                    let moved = f64::try_from(moved.narrow(1, i as i64, 1).abs().max()).unwrap();
                    if reads(&scenario, which, i, j, c) {
                        assert!(moved > 1e-6, "{which:?}: critic {i} ignores column {c} of agent {j}");
                    } else {
                        assert_eq!(moved, 0.0, "{which:?}: critic {i} read column {c} of agent {j}");
                    }
                }
            }
        }
    }
}

/// In training too, sliced: after rounds of "own-derivable" or of the copies without
/// velocities, each critic's first-layer weights on the columns the option zeroes are where
/// they started (their gradient is zero), and every other column's have moved.
#[test]
fn a_global_critic_trains_only_on_what_the_option_leaves() {
    for which in [TeammateObservations::OwnDerivable, TeammateObservations::CopiesWithoutVelocities] {
        assert_trains_only_on_what_is_left(which);
    }
}

fn assert_trains_only_on_what_is_left(which: TeammateObservations) {
    let scenario = paper_scenario();
    let (a, f) = (scenario.bodyguards, scenario.obs_dim());
    let hp = MaddpgConfig { teammate_observations: which, ..MaddpgConfig::default() };
    let mut learner = Maddpg::new(&hp, &scenario, 11, Device::Cpu).unwrap();
    learner.slices = Some(2);
    // `[A, hidden, A·f]`, critic i's columns in its rotated order: block k is agent (i + k) mod A.
    let before = learner.critics.views[0].copy();
    for seed in 0..3 {
        learner.update(&random_batch(64, &scenario, 20 + seed), None);
    }
    let change = (&learner.critics.views[0] - &before).abs().amax(&[1i64][..], false);
    for i in 0..a {
        for k in 0..a {
            let j = (i + k) % a;
            for c in 0..f {
                let moved = f64::try_from(change.get(i as i64).get((k * f + c) as i64)).unwrap();
                if zeroed_in(&scenario, which, i, j).contains(&c) {
                    assert_eq!(
                        moved, 0.0,
                        "{which:?}: critic {i} trained on column {c} of agent {j}'s place"
                    );
                } else {
                    assert!(
                        moved > 0.0,
                        "{which:?}: critic {i} did not train on column {c} of agent {j}'s place"
                    );
                }
            }
        }
    }
}

/// "own-copies": critic i's Q is a whole global critic's, with the same weights, of a team in
/// which every bodyguard observes what agent i does; it moves with agent i's observation and
/// with no teammate's. Both read their own agent's action alone, so the actions' order is not
/// in question.
#[test]
fn a_global_critic_of_own_copies_reads_its_own_observation_in_every_place() {
    let scenario = paper_scenario();
    let a = scenario.bodyguards as i64;
    let config = |which| MaddpgConfig {
        teammate_observations: which,
        teammate_actions: TeammateActions::Unread,
        ..MaddpgConfig::default()
    };
    let copies = Maddpg::new(&config(TeammateObservations::OwnCopies), &scenario, 11, Device::Cpu).unwrap();
    let whole = Maddpg::new(&config(TeammateObservations::Whole), &scenario, 11, Device::Cpu).unwrap();
    let batch = random_batch(32, &scenario, 5);
    let other = random_batch(32, &scenario, 6);
    let q = copies.q_values(&batch.obs, &batch.act);
    for i in 0..a {
        let own_everywhere = batch.obs.narrow(1, i, 1).expand_as(&batch.obs).copy();
        let want = whole.q_values(&own_everywhere, &batch.act).narrow(1, i, 1);
        let got = q.narrow(1, i, 1);
        assert!(f64::try_from((&got - &want).abs().max()).unwrap() < 1e-5, "critic {i}: {got} vs {want}");
        for j in 0..a {
            let obs = batch.obs.copy();
            obs.narrow(1, j, 1).copy_(&other.obs.narrow(1, j, 1));
            let moved =
                f64::try_from((copies.q_values(&obs, &batch.act) - &q).narrow(1, i, 1).abs().max()).unwrap();
            if j == i {
                assert!(moved > 1e-4, "critic {i} ignores its own agent's observation");
            } else {
                assert_eq!(moved, 0.0, "critic {i} read agent {j}'s observation");
            }
        }
    }
}

/// "own-derivable" (and each blend) is refused where a teammate's observation holds more than
/// its velocity and the agent's utterance beyond what the agent's own determines: its own
/// advice, bystanders nearest itself, or teammates the agent does not see.
#[test]
fn own_derivable_is_refused_where_a_teammate_observes_more() {
    let hp =
        MaddpgConfig { teammate_observations: TeammateObservations::OwnDerivable, ..MaddpgConfig::default() };
    assert!(hp.validate_for(&paper_scenario()).is_ok());
    for change in [
        (|s: &mut Scenario| s.observation.shield_advice = true) as fn(&mut Scenario),
        |s| s.observation.nearest_to = NearestTo::Bodyguard,
        |s| s.observation.teammates = false,
    ] {
        let mut scenario = paper_scenario();
        change(&mut scenario);
        let err = hp.validate_for(&scenario).unwrap_err().to_string();
        assert!(err.contains("own-derivable") && !err.contains('\n'), "{err}");
        for which in &READING_TEAMMATES[1..] {
            let hp = MaddpgConfig { teammate_observations: *which, ..hp.clone() };
            let err = hp.validate_for(&scenario).unwrap_err().to_string();
            assert!(err.contains(which.name()), "{err}");
        }
        let hp = MaddpgConfig { teammate_observations: TeammateObservations::OwnCopies, ..hp.clone() };
        assert!(hp.validate_for(&scenario).is_ok(), "own-copies refused: {err}");
    }
}

/// The premise of "own-derivable" and of the blends: on a real rollout, every column of a
/// teammate's observation that the option gives critic i is a function of agent i's own
/// observation (rebuilt here from it), so "own-derivable" hides exactly what only the
/// teammate's holds and the blends take nothing more. With the paper's team, and with
/// `configs/mall-six.toml`'s six bodyguards, where hypotheses 71 and 72 measured the options.
#[test]
fn what_own_derivable_leaves_of_a_teammates_observation_follows_from_the_agents_own() {
    for bodyguards in [3, 6] {
        assert_the_options_columns_follow_from_the_agents_own(bodyguards);
    }
}

fn assert_the_options_columns_follow_from_the_agents_own(bodyguards: usize) {
    use actor::rollout::Rollout;
    use actor::vec_env::VecEnv;
    let scenario = std::sync::Arc::new(Scenario { bodyguards, ..paper_scenario() });
    let config = Config { scenario: (*scenario).clone(), ..Config::default() };
    let (a, f, dim_c, k) = (
        scenario.bodyguards,
        scenario.obs_dim(),
        scenario.bodyguard.dim_c,
        scenario.observation.nearest_bystanders,
    );
    let masks: Vec<Vec<f32>> = READING_TEAMMATES
        .iter()
        .map(|&which| match TeammateBlocks::new(which, &scenario, Device::Cpu) {
            TeammateBlocks::Masked(mask) | TeammateBlocks::Blended { take: mask, .. } => {
                Vec::<f32>::try_from(mask.flatten(0, -1)).unwrap()
            }
            _ => panic!("{which:?} neither masks nor blends"),
        })
        .collect();
    let mut rollout = Rollout::new(VecEnv::new(std::sync::Arc::clone(&scenario), 4, 3, true));
    let mut random = PolicySpec::Random.build(&config, 9).unwrap();
    let others = |of: usize| (0..a).filter(move |&m| m != of);
    let at_among = |who: usize, of: usize| others(of).position(|m| m == who).unwrap();
    let (crowd_at, utterances_at) = (8 + 2 * (a - 1), scenario.paper_obs_dim() - dim_c * (a - 1));
    let mut checked = 0;
    for _ in 0..30 {
        rollout.step(random.as_mut());
        for team in rollout.envs().observations().chunks(a * f) {
            for (i, j) in (0..a).flat_map(|i| others(i).map(move |j| (i, j))) {
                let (own, theirs) = (&team[i * f..(i + 1) * f], &team[j * f..(j + 1) * f]);
                let pair = |at: usize| [own[at], own[at + 1]];
                let j_from_i = pair(8 + 2 * at_among(j, i));
                let minus_j = |v: [f32; 2]| [v[0] - j_from_i[0], v[1] - j_from_i[1]];
                let mut rebuilt = vec![0f32; f];
                rebuilt[2..4].copy_from_slice(&[own[2] + j_from_i[0], own[3] + j_from_i[1]]);
                rebuilt[4..8].copy_from_slice(&own[4..8]);
                for m in others(j) {
                    let from_i = if m == i { [0.0, 0.0] } else { pair(8 + 2 * at_among(m, i)) };
                    let at = 8 + 2 * at_among(m, j);
                    rebuilt[at..at + 2].copy_from_slice(&minus_j(from_i));
                    if m != i {
                        let (to, from) =
                            (utterances_at + dim_c * at_among(m, j), utterances_at + dim_c * at_among(m, i));
                        rebuilt[to..to + dim_c].copy_from_slice(&own[from..from + dim_c]);
                    }
                }
                for b in 0..k {
                    let at = crowd_at + 4 * b;
                    rebuilt[at..at + 2].copy_from_slice(&minus_j(pair(at)));
                    rebuilt[at + 2..at + 4].copy_from_slice(&own[at + 2..at + 4]);
                }
                for (mask, which) in masks.iter().zip(READING_TEAMMATES) {
                    let kept = &mask[(i * a + (j + a - i) % a) * f..][..f];
                    for c in 0..f {
                        let (got, want) = (kept[c] * theirs[c], kept[c] * rebuilt[c]);
                        assert!(
                            (got - want).abs() < 1e-5,
                            "{which:?}: critic {i}, teammate {j}, column {c}: {got} vs {want}"
                        );
                    }
                }
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 30 * 4 * a * (a - 1));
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
