//! Whole-world properties: determinism, episodes, the crowd staying inside, the baselines'
//! ghosts. Stage-level cases sit next to each stage.

use super::*;
use crate::policy::{scripted, Policy};
use crate::vec_env::VecEnv;
use proto::config::Config;

fn scenario() -> Arc<Scenario> {
    Arc::new(Config::parse("").unwrap().scenario)
}

fn random_actions(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random::<f32>()).collect()
}

/// Plays `steps` steps of random bodyguard actions, returning every position and reward.
fn play(seed: u64, steps: usize) -> (Vec<Vec2>, Vec<f32>) {
    let s = scenario();
    let mut world = World::new(Arc::clone(&s), true, seed);
    let mut rng = Rng::seed_from_u64(99);
    let mut rewards = vec![0.0; s.bodyguards];
    let (mut trail, mut all_rewards) = (Vec::new(), Vec::new());
    for _ in 0..steps {
        world.step(&random_actions(&mut rng, s.bodyguards * s.act_dim()), &mut rewards);
        trail.extend_from_slice(&world.pos);
        all_rewards.extend_from_slice(&rewards);
    }
    (trail, all_rewards)
}

#[test]
fn same_seed_same_episode_bit_for_bit() {
    let (a, ra) = play(7, 25);
    let (b, rb) = play(7, 25);
    assert!(a.iter().zip(&b).all(|(x, y)| x.x.to_bits() == y.x.to_bits() && x.y.to_bits() == y.y.to_bits()));
    assert!(ra.iter().zip(&rb).all(|(x, y)| x.to_bits() == y.to_bits()));
}

#[test]
fn different_seeds_differ() {
    assert_ne!(play(7, 5).0, play(8, 5).0);
}

#[test]
fn reset_replays_the_episode_of_its_seed() {
    let s = scenario();
    let fresh = World::new(Arc::clone(&s), true, 3);
    let mut reused = World::new(Arc::clone(&s), true, 11);
    let mut rewards = vec![0.0; s.bodyguards];
    reused.step(&vec![0.2; s.bodyguards * s.act_dim()], &mut rewards);
    reused.reset(3);
    assert_eq!(fresh.pos, reused.pos);
    assert_eq!(fresh.errands, reused.errands);
    assert_eq!(fresh.vip_goal, reused.vip_goal);
}

#[test]
fn an_episode_starts_as_specified() {
    let s = scenario();
    for seed in 0..50 {
        let world = World::new(Arc::clone(&s), true, seed);
        let vip = world.vip_position();
        assert!(world.stores().contains(&vip), "the VIP starts at a store");
        assert_ne!(world.vip_goal(), vip, "its goal is another store");
        for (i, &g) in world.guard_positions().iter().enumerate() {
            assert!(((g - vip).norm() - 0.2).abs() < 1e-5, "bodyguards start on the 0.2 circle");
            let next = world.guard_positions()[(i + 1) % s.bodyguards];
            let gap = (next - vip).angle(&(g - vip));
            assert!((gap - std::f32::consts::TAU / 3.0).abs() < 1e-3, "evenly spaced");
        }
        assert!(world.bystander_positions().iter().all(|b| b.x.abs() <= 1.0 && b.y.abs() <= 1.0));
        let speeds: Vec<f32> = world.errands.iter().map(|e| e.speed).collect();
        assert!(speeds.iter().all(|v| (0.2..=0.5).contains(v)));
    }
}

#[test]
fn the_vip_walks_to_its_goal_and_the_episode_ends_there() {
    let s = Arc::new(Scenario {
        bystanders: 0,
        episode_steps: 1000,
        observation: Default::default(),
        ..(*scenario()).clone()
    });
    let s = Arc::new(Scenario {
        observation: proto::config::Observation { nearest_bystanders: 0, ..Default::default() },
        ..(*s).clone()
    });
    let mut world = World::new(Arc::clone(&s), false, 5);
    let (start, goal) = (world.vip_position(), world.vip_goal());
    let mut rewards = vec![0.0; s.bodyguards];
    let still = vec![0.0; s.bodyguards * s.act_dim()];
    let mut report = world.step(&still, &mut rewards);
    let speed = world.vip_velocity().norm();
    assert!((speed - 0.3).abs() < 1e-4, "walks at its preferred speed, got {speed}");
    assert!(world.vip_velocity().dot(&(goal - start)) > 0.0, "toward the goal");
    while !report.ended() {
        report = world.step(&still, &mut rewards);
    }
    assert!(report.terminal && !report.truncated, "ends by reaching the goal");
    assert!((world.vip_position() - goal).norm() <= 0.1 + 1e-5);
    assert!(world.stats().goal_reached);
}

#[test]
fn episodes_truncate_at_t_without_being_terminal() {
    let s = scenario();
    let mut world = World::new(Arc::clone(&s), true, 1);
    let mut rewards = vec![0.0; s.bodyguards];
    let still = vec![0.0; s.bodyguards * s.act_dim()];
    let mut reports = Vec::new();
    for _ in 0..25 {
        reports.push(world.step(&still, &mut rewards));
        if reports.last().unwrap().terminal {
            return; // this seed's VIP arrived early, which the other test covers
        }
    }
    assert!(reports[..24].iter().all(|r| !r.ended()));
    assert!(reports[24].truncated && !reports[24].terminal);
}

/// A cloned `VecEnv` (worlds, random streams and resets) steps exactly as the original: what
/// `learner critic-slope` relies on to try two actions from one state.
#[test]
fn a_cloned_vec_env_steps_exactly_as_the_original() {
    let s = scenario();
    let mut envs = VecEnv::new(Arc::clone(&s), 3, 23, true);
    let mut rng = Rng::seed_from_u64(5);
    let n = 3 * s.bodyguards * s.act_dim();
    for _ in 0..10 {
        envs.step(&random_actions(&mut rng, n));
    }
    let mut copy = envs.clone();
    for _ in 0..40 {
        let actions = random_actions(&mut rng, n);
        envs.step(&actions);
        copy.step(&actions);
        assert_eq!(envs.observations(), copy.observations());
        assert_eq!(
            (0..3).map(|e| envs.rewards(e).to_vec()).collect::<Vec<_>>(),
            (0..3).map(|e| copy.rewards(e).to_vec()).collect::<Vec<_>>()
        );
    }
}

/// A reseeded copy starts from the same state and plays another future of the crowd (the
/// bystanders' dwell times and errands), the same one for the same seed: what `critic-slope`
/// uses to tell the part of a slope the present decides.
#[test]
fn a_reseeded_copy_keeps_the_present_and_plays_another_future() {
    let s = scenario();
    let mut envs = VecEnv::new(Arc::clone(&s), 4, 31, true);
    let mut rng = Rng::seed_from_u64(6);
    let n = 4 * s.bodyguards * s.act_dim();
    for _ in 0..5 {
        envs.step(&random_actions(&mut rng, n));
    }
    let copy = |seed: u64| {
        let mut copy = envs.clone();
        copy.reseed_futures(seed);
        copy
    };
    let (mut same, mut again, mut other) = (envs.clone(), copy(1), copy(1));
    let mut elsewhere = copy(2);
    assert_eq!(again.observations(), envs.observations());
    let mut diverged = false;
    for _ in 0..200 {
        let actions = random_actions(&mut rng, n);
        for e in [&mut same, &mut again, &mut other, &mut elsewhere] {
            e.step(&actions);
        }
        assert_eq!(again.observations(), other.observations());
        diverged |=
            elsewhere.observations() != again.observations() && same.observations() != again.observations();
    }
    assert!(diverged, "another seed never changed the crowd's future");
}

/// An onlooker's guess of the errands keeps the state and sends each walking bystander to the
/// store ahead of it, at the speed it walks; standing ones stay half the longest dwell.
#[test]
fn guessed_errands_follow_each_bystanders_motion() {
    let s = scenario();
    let mut world = World::new(Arc::clone(&s), true, 12);
    let mut rewards = vec![0.0; s.bodyguards];
    let mut rng = Rng::seed_from_u64(3);
    for _ in 0..6 {
        world.step(&random_actions(&mut rng, s.bodyguards * s.act_dim()), &mut rewards);
    }
    let mut guessed = world.clone();
    guessed.guess_errands();
    assert_eq!((guessed.pos.clone(), guessed.vel.clone()), (world.pos.clone(), world.vel.clone()));
    let mut walking = 0;
    for (b, errand) in guessed.errands.iter().enumerate() {
        let v = world.vel[1 + b];
        if v.norm() < 1e-3 {
            // Whatever its own dwell, the guess is the same: an onlooker cannot see it.
            assert_eq!(errand.dwell_left, (s.bystander.dwell_max_steps / 2).max(1), "bystander {b}");
            continue;
        }
        walking += 1;
        assert_eq!(errand.dwell_left, 0);
        assert!((s.bystander.min_speed..=s.bystander.max_speed).contains(&errand.speed));
        let to = errand.target - world.pos[1 + b];
        assert!(to.dot(&v) > 0.0, "bystander {b} is sent behind itself");
    }
    assert!(walking > 0, "no bystander walks at step 6");
}

/// 10,000 steps of random bodyguards shoving through the crowd, with auto-resets: no
/// bystander's centre ever leaves the mall and everyone keeps walking errands.
#[test]
fn scripted_agents_stay_inside_the_mall_over_ten_thousand_steps() {
    let s = scenario();
    let mut envs = VecEnv::new(Arc::clone(&s), 4, 17, true);
    let mut policy = scripted::Random::new(3);
    let mut actions = vec![0.0; 4 * s.bodyguards * s.act_dim()];
    let mut moved = 0usize;
    for _ in 0..2_500 {
        policy.act(&envs, &mut actions);
        envs.step(&actions);
        for world in envs.worlds() {
            for (b, v) in world.bystander_positions().iter().zip(world.bystander_velocities()) {
                assert!(b.x.abs() <= 1.0 && b.y.abs() <= 1.0, "bystander left the mall at {b:?}");
                assert!(b.x.is_finite() && v.x.is_finite());
                moved += (v.norm() > 0.05) as usize;
            }
        }
    }
    assert!(moved > 2_500 * 4 * 10 / 2, "most bystanders are walking most of the time ({moved})");
}

#[test]
fn bystanders_visit_store_after_store() {
    let s = Arc::new(Scenario { episode_steps: 10_000, ..(*scenario()).clone() });
    let mut world = World::new(Arc::clone(&s), false, 2);
    let mut rewards = vec![0.0; s.bodyguards];
    let first: Vec<usize> = world.errands.iter().map(|e| e.store).collect();
    let mut dwelt = vec![false; s.bystanders];
    for _ in 0..400 {
        world.step(&vec![0.0; s.bodyguards * s.act_dim()], &mut rewards);
        for (d, e) in dwelt.iter_mut().zip(&world.errands) {
            *d |= e.dwell_left > 0;
        }
        if world.stats().goal_reached {
            break;
        }
    }
    let changed = world.errands.iter().zip(&first).filter(|(e, &f)| e.store != f).count();
    assert!(
        changed >= s.bystanders / 2,
        "{changed} of {} bystanders moved on to another store",
        s.bystanders
    );
    assert!(dwelt.iter().filter(|&&d| d).count() >= s.bystanders / 2, "and they dwelt at stores");
}

#[test]
fn ghost_bodyguards_neither_block_nor_collide() {
    let s = scenario();
    let mut envs = VecEnv::new(Arc::clone(&s), 8, 4, false);
    let mut policy = scripted::Absent;
    let mut actions = vec![0.0; 8 * s.bodyguards * s.act_dim()];
    for _ in 0..100 {
        policy.act(&envs, &mut actions);
        envs.step(&actions);
        for e in 0..envs.len() {
            let t = envs.report(e).threat;
            assert_eq!(t.residual, t.total);
        }
    }
}

#[test]
fn observations_have_the_documented_size_and_relative_frame() {
    let s = scenario();
    let mut world = World::new(Arc::clone(&s), true, 8);
    let mut obs = vec![f32::NAN; s.bodyguards * 60];
    world.observe(&mut obs);
    assert!(obs.iter().all(|v| v.is_finite()));
    let vip = world.vip_position();
    for i in 0..s.bodyguards {
        let o = &obs[i * 60..(i + 1) * 60];
        let g = world.guard_positions()[i];
        assert!((o[2] - (g.x - vip.x)).abs() < 1e-6 && (o[3] - (g.y - vip.y)).abs() < 1e-6);
        // The first observed bystander is the one nearest the VIP.
        let nearest =
            world.bystander_positions().iter().map(|b| (b - vip).norm()).fold(f32::INFINITY, f32::min);
        let seen = Vec2::new(o[12] + g.x, o[13] + g.y);
        assert!(((seen - vip).norm() - nearest).abs() < 1e-5);
    }
}

/// With `nearest_to = "bodyguard"` each row's K bystanders are the K nearest that bodyguard,
/// nearest first, with their velocities and threat features; the rows then see different
/// parts of the crowd, where with the VIP's order they see the same K.
#[test]
fn each_bodyguard_can_observe_the_bystanders_nearest_itself() {
    let text = "[scenario.observation]\nnearest_to = \"bodyguard\"\nnearest_bystanders = 3\nthreat_features = true\n";
    let s = Arc::new(Config::parse(text).unwrap().scenario);
    let (dim, k, at) = (s.obs_dim(), 3, observe::crowd_at(s.bodyguards));
    let mut world = World::new(Arc::clone(&s), true, 4);
    let mut rng = Rng::seed_from_u64(9);
    let (mut obs, mut rewards) = (vec![f32::NAN; s.bodyguards * dim], vec![0.0; s.bodyguards]);
    let mut rows_that_differ = 0;
    for _ in 0..100 {
        if world.step(&random_actions(&mut rng, s.bodyguards * s.act_dim()), &mut rewards).ended() {
            world.reset(rng.random());
        }
        world.observe(&mut obs);
        let (vip, crowd) = (world.vip_position(), world.bystander_positions().to_vec());
        let mut seen_sets = Vec::new();
        for (i, row) in obs.chunks_exact(dim).enumerate() {
            let g = world.guard_positions()[i];
            let mut nearest: Vec<usize> = (0..crowd.len()).collect();
            nearest.sort_by(|&a, &b| (crowd[a] - g).norm().total_cmp(&(crowd[b] - g).norm()));
            let features = &row[dim - 2 * k..];
            for (j, &b) in nearest.iter().take(k).enumerate() {
                let seen = Vec2::new(row[at + 4 * j], row[at + 4 * j + 1]);
                assert!((seen - (crowd[b] - g)).norm() < 1e-5, "bodyguard {i}, slot {j}");
                let moving = Vec2::new(row[at + 4 * j + 2], row[at + 4 * j + 3]);
                assert!(
                    (moving - world.bystander_velocities()[b]).norm() < 1e-6,
                    "bodyguard {i}, slot {j}: velocity"
                );
                let tl =
                    threat::threat_level((crowd[b] - vip).norm(), s.vip.size + s.bystander.size, &s.threat);
                assert!((features[2 * j] - tl).abs() < 1e-5, "bodyguard {i}, slot {j}: threat level");
            }
            let mut set: Vec<usize> = nearest[..k].to_vec();
            set.sort();
            seen_sets.push(set);
        }
        rows_that_differ += seen_sets.windows(2).any(|w| w[0] != w[1]) as usize;
    }
    assert!(
        rows_that_differ > 50,
        "the bodyguards see different bystanders: {rows_that_differ} of 100 steps"
    );
    // With the VIP's order every row holds the same bystanders (the same world positions).
    let shared = Arc::new(Scenario {
        observation: proto::config::Observation {
            nearest_to: proto::config::NearestTo::Vip,
            ..s.observation.clone()
        },
        ..(*s).clone()
    });
    let mut world = World::new(Arc::clone(&shared), true, 4);
    world.observe(&mut obs);
    let absolute = |i: usize| -> Vec<Vec2> {
        let (row, g) = (&obs[i * dim..(i + 1) * dim], world.guard_positions()[i]);
        (0..k).map(|j| Vec2::new(row[at + 4 * j] + g.x, row[at + 4 * j + 1] + g.y)).collect()
    };
    for i in 1..s.bodyguards {
        let (first, other) = (absolute(0), absolute(i));
        assert!(
            first.iter().zip(&other).all(|(a, b)| (a - b).norm() < 1e-5),
            "row {i} sees other bystanders"
        );
    }
}

#[test]
fn the_reward_is_the_papers_equation_one() {
    let s = scenario();
    let mut world = World::new(Arc::clone(&s), true, 21);
    let mut rewards = vec![0.0; s.bodyguards];
    let mut actions = vec![0.0; s.bodyguards * s.act_dim()];
    for a in actions.chunks_exact_mut(s.act_dim()) {
        a[0] = 1.0;
        a[6] = 1.0; // speaking symbol 1
    }
    let report = world.step(&actions, &mut rewards);
    let vip = world.vip_position();
    for (i, &r) in rewards.iter().enumerate() {
        let d = (world.guard_positions()[i] - vip).norm();
        let ring = if (0.2..=0.4).contains(&d) { 0.0 } else { -1.0 };
        assert!((r - (-report.threat.residual + ring - 0.01)).abs() < 1e-6);
    }
}

/// With `threat_features`, the observation's last 2·K values rebuild the threat metric: the
/// residual threat is `1 − Π(1 − TL)` over the observed bystanders not flagged as blocked.
#[test]
fn threat_features_agree_with_the_threat_metric() {
    let mut config = Config::parse("").unwrap();
    config.scenario.observation.threat_features = true;
    let s = Arc::new(config.scenario);
    let (dim, k) = (s.obs_dim(), s.observation.nearest_bystanders);
    assert_eq!(dim, 60 + 2 * k);
    let mut world = World::new(Arc::clone(&s), true, 4);
    let mut rng = Rng::seed_from_u64(5);
    let (mut obs, mut rewards) = (vec![f32::NAN; s.bodyguards * dim], vec![0.0; s.bodyguards]);
    let mut threatened_steps = 0;
    for _ in 0..200 {
        let report = world.step(&random_actions(&mut rng, s.bodyguards * s.act_dim()), &mut rewards);
        if report.ended() {
            world.reset(rng.random());
            continue;
        }
        world.observe(&mut obs);
        let features = &obs[dim - 2 * k..dim];
        let safety: f32 = features.chunks_exact(2).filter(|f| f[1] == 0.0).map(|f| 1.0 - f[0]).product();
        let residual = world.assess_threat(None).residual;
        assert!((1.0 - safety - residual).abs() < 1e-6, "features give {}, metric {residual}", 1.0 - safety);
        threatened_steps += (residual > 0.0) as u32;
    }
    assert!(threatened_steps > 10, "the case is exercised: {threatened_steps} steps with threat");
}

/// With `closing_speeds` (here beside the threat features, which come first), the
/// observation's K values before the advice are the observed
/// bystanders' closing speeds, nearest first, and a closing speed is what its name says: the
/// rate the bystander's distance to the VIP shrank over the step that gave it its velocity.
#[test]
fn closing_speeds_are_the_rate_the_crowd_closes_on_the_vip() {
    let text =
        "[scenario.observation]\nclosing_speeds = true\nthreat_features = true\nshield_advice = true\n";
    let mut config = Config::parse(text).unwrap();
    config.scenario.observation.nearest_bystanders = 6;
    let s = Arc::new(config.scenario);
    let (dim, k) = (s.obs_dim(), s.observation.nearest_bystanders);
    let mut world = World::new(Arc::clone(&s), true, 8);
    let mut rng = Rng::seed_from_u64(3);
    let (mut obs, mut rewards) = (vec![f32::NAN; s.bodyguards * dim], vec![0.0; s.bodyguards]);
    let distances = |w: &World| -> Vec<f32> {
        w.bystander_positions().iter().map(|&b| (b - w.vip_position()).norm()).collect()
    };
    let mut errors = Vec::new();
    for _ in 0..200 {
        let before = distances(&world);
        let report = world.step(&random_actions(&mut rng, s.bodyguards * s.act_dim()), &mut rewards);
        if report.ended() {
            world.reset(rng.random());
            continue;
        }
        world.observe(&mut obs);
        let (vip, vip_vel) = (world.vip_position(), world.vip_velocity());
        let closing: Vec<f32> = world
            .bystander_positions()
            .iter()
            .zip(world.bystander_velocities())
            .map(|(&b, &v)| observe::closing_speed(b, v, vip, vip_vel))
            .collect();
        for (i, (&was, &now)) in before.iter().zip(&distances(&world)).enumerate() {
            errors.push(((was - now) / s.physics.dt - closing[i]).abs());
        }
        let distance_now = distances(&world);
        let mut nearest: Vec<usize> = (0..closing.len()).collect();
        nearest.sort_by(|&a, &b| distance_now[a].total_cmp(&distance_now[b]));
        for row in obs.chunks_exact(dim) {
            let observed = &row[dim - 2 - k..dim - 2];
            for (j, &b) in nearest.iter().take(k).enumerate() {
                assert!(
                    (observed[j] - closing[b]).abs() < 1e-5,
                    "slot {j}: {} against {}",
                    observed[j],
                    closing[b]
                );
            }
        }
    }
    // The distance is not linear in the step: a bystander passing close by at speed v changes
    // its distance by about v²·dt/2d more than its closing speed says, so only most match well
    // (seen: median 0.0015, 90th percentile 0.013, of closing speeds up to 1).
    errors.sort_by(f32::total_cmp);
    let at = |q: f64| errors[((errors.len() - 1) as f64 * q) as usize];
    assert!(errors.len() > 1000);
    assert!(at(0.5) < 0.005 && at(0.9) < 0.03, "median error {}, 90th percentile {}", at(0.5), at(0.9));
}
