//! The scripted bodyguard baselines every table compares against (SPEC §3.6). They act through
//! the same soft one-hot action as the learned policy, so they obey the same physics.

use super::Policy;
use crate::rng::Rng;
use crate::vec_env::VecEnv;
use crate::world::{lanes, spawn_direction, threat, Vec2, World};
use proto::config::{Scenario, MOVE_CHOICES};
use rand::SeedableRng;
use wide::f32x4;

/// The movement action `(stay, +x, −x, +y, −y)` that applies `force` as closely as a soft
/// one-hot can: `|a1 − a2| + |a3 − a4| ≤ 1`, so a force beyond `sensitivity` in L1 is scaled down.
pub fn movement_for_force(force: Vec2, sensitivity: f32, out: &mut [f32]) {
    let (fx, fy) = (force.x / sensitivity, force.y / sensitivity);
    let scale = (fx.abs() + fy.abs()).max(1.0);
    write_movement(fx / scale, fy / scale, out);
}

/// The movement action for a force already divided by the sensitivity, `|fx| + |fy| ≤ 1`.
pub fn write_movement(fx: f32, fy: f32, out: &mut [f32]) {
    out[..MOVE_CHOICES].copy_from_slice(&[
        1.0 - fx.abs() - fy.abs(),
        fx.max(0.0),
        (-fx).max(0.0),
        fy.max(0.0),
        (-fy).max(0.0),
    ]);
}

/// Silence: utterance symbol 0.
pub(super) fn silent(out: &mut [f32]) {
    out.fill(0.0);
    out[0] = 1.0;
}

/// Writes the action that drives a bodyguard toward `target`, arriving in about two steps and
/// moving along with the VIP once there. `drive_to` does every bodyguard of a world at once;
/// this is its one-bodyguard reference and its odd last bodyguard.
fn go_to(world: &World, guard: usize, target: Vec2, out: &mut [f32]) {
    let s = world.scenario();
    let (p, v) = (world.guard_positions()[guard], world.guard_velocities()[guard]);
    let desired = world.vip_velocity() + (target - p) * (0.5 / s.physics.dt);
    let desired = desired * (s.bodyguard.max_speed / desired.norm().max(s.bodyguard.max_speed));
    let force = (desired - v * (1.0 - s.physics.damping)) * (s.physics.mass / s.physics.dt);
    let (movement, utterance) = out.split_at_mut(MOVE_CHOICES);
    movement_for_force(force, s.physics.sensitivity, movement);
    silent(utterance);
}

/// `go_to(world, i, targets[i], …)` for every bodyguard `i`, writing `guards × act_dim`
/// actions, two bodyguards per instruction (see `world::lanes`): the same IEEE operations in
/// the same order, so the same bits.
fn drive_to(world: &World, targets: &[Vec2], out: &mut [f32]) {
    let s = world.scenario();
    let (guards, velocities, vip) = (world.guard_positions(), world.guard_velocities(), world.vip_velocity());
    let n = targets.len();
    let splat = f32x4::splat;
    let (gain, keep) = (splat(0.5 / s.physics.dt), splat(1.0 - s.physics.damping));
    let (per_velocity, max_speed) = (splat(s.physics.mass / s.physics.dt), splat(s.bodyguard.max_speed));
    let sensitivity = splat(s.physics.sensitivity);
    let vip_velocity = lanes::load(&[vip, vip]);
    let act_dim = s.act_dim();
    let pairs = targets.as_chunks::<2>().0.iter().zip(guards[..n].as_chunks::<2>().0);
    for (k, ((target, guard), velocity)) in pairs.zip(velocities[..n].as_chunks::<2>().0).enumerate() {
        let desired = vip_velocity + (lanes::load(target) - lanes::load(guard)) * gain;
        let desired = desired * (max_speed / lanes::norm_squared(desired).sqrt().max(max_speed));
        let force = (desired - lanes::load(velocity) * keep) * per_velocity / sensitivity;
        let force = (force / lanes::sum_pairs(force.abs()).max(f32x4::ONE)).to_array();
        for (l, i) in [2 * k, 2 * k + 1].into_iter().enumerate() {
            let (movement, utterance) = out[i * act_dim..(i + 1) * act_dim].split_at_mut(MOVE_CHOICES);
            write_movement(force[2 * l], force[2 * l + 1], movement);
            silent(utterance);
        }
    }
    if n % 2 == 1 {
        go_to(world, n - 1, targets[n - 1], &mut out[(n - 1) * act_dim..n * act_dim]);
    }
}

/// The ring's middle radius, `(m + d)/2`: where scripted bodyguards stand.
pub(super) fn ring_mid(s: &Scenario) -> f32 {
    0.5 * (s.reward.ring_min + s.reward.ring_max)
}

pub(super) fn for_each_world(envs: &VecEnv, actions: &mut [f32], mut act: impl FnMut(&World, &mut [f32])) {
    let per_env = envs.guards() * envs.act_dim();
    for (world, out) in envs.worlds().iter().zip(actions.chunks_exact_mut(per_env)) {
        act(world, out);
    }
}

/// `none`: the VIP unprotected. The bodyguards are ghosts (see `World::new`) and stand still.
pub struct Absent;

impl Policy for Absent {
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]) {
        for a in actions.chunks_exact_mut(envs.act_dim()) {
            a.fill(0.0);
            a[0] = 1.0;
            silent(&mut a[MOVE_CHOICES..]);
        }
    }
}

/// `random`: what an untrained policy explores with, a Gumbel-softmax sample of zero logits
/// for both movement and utterance.
pub struct Random {
    rng: Rng,
}

impl Random {
    pub fn new(seed: u64) -> Random {
        Random { rng: Rng::seed_from_u64(seed) }
    }
}

impl Policy for Random {
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]) {
        for a in actions.chunks_exact_mut(envs.act_dim()) {
            let (movement, utterance) = a.split_at_mut(MOVE_CHOICES);
            for part in [movement, utterance] {
                part.iter_mut().for_each(|x| *x = super::gumbel(&mut self.rng));
                super::softmax_in_place(part);
            }
        }
    }
}

/// The points around the VIP that `circle` holds: the starting directions, at the ring's middle.
pub(super) fn circle_offsets(s: &Scenario) -> Vec<Vec2> {
    (0..s.bodyguards).map(|i| spawn_direction(i, s.bodyguards) * ring_mid(s)).collect()
}

/// `circle`: hold evenly spaced points on the ring, in the directions the episode started with.
#[derive(Default)]
pub struct Circle {
    offsets: Vec<Vec2>,
    targets: Vec<Vec2>,
}

impl Policy for Circle {
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]) {
        let Circle { offsets, targets } = self;
        for_each_world(envs, actions, |world, out| {
            if offsets.len() != world.scenario().bodyguards {
                *offsets = circle_offsets(world.scenario());
            }
            targets.clear();
            targets.extend(offsets.iter().map(|offset| world.vip_position() + offset));
            drive_to(world, targets, out);
        });
    }
}

/// `threat-vector`, after Bhatia et al.'s quadrant load balancing: split the plane around the
/// VIP into four quadrants, weigh each by its combined threat `1 − Π(1 − TL)`, and send the
/// nearest free bodyguard to each threatened quadrant in decreasing order of threat. It stands
/// toward the quadrant's TL-weighted threat direction, at 0.6 of the nearest threat's distance
/// (so that it stands between), clamped to the ring. Bodyguards left over hold `circle` points.
#[derive(Default)]
pub struct ThreatVector {
    /// Where bodyguards with no threat to cover stand (the `circle` points).
    offsets: Vec<Vec2>,
    /// Each bodyguard's target in the world being acted for, kept between calls.
    targets: Vec<Vec2>,
}

#[derive(Clone, Copy, Default)]
struct Quadrant {
    safety: f32,
    direction: Vec2,
    nearest: f32,
}

impl Policy for ThreatVector {
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]) {
        let ThreatVector { offsets, targets: drive_targets } = self;
        for_each_world(envs, actions, |world, out| {
            let s = world.scenario();
            let vip = world.vip_position();
            let mut quadrants =
                [Quadrant { safety: 1.0, direction: Vec2::zeros(), nearest: f32::INFINITY }; 4];
            let contact = s.vip.size + s.bystander.size;
            for &b in world.bystander_positions() {
                let rel = b - vip;
                let dist = rel.norm();
                let tl = threat::threat_level(dist, contact, &s.threat);
                if tl <= 0.0 || dist <= 0.0 {
                    continue;
                }
                let q = &mut quadrants[(rel.x < 0.0) as usize * 2 + (rel.y < 0.0) as usize];
                q.safety *= 1.0 - tl;
                q.direction += rel / dist * tl;
                q.nearest = q.nearest.min(dist);
            }
            let mut order = [0usize, 1, 2, 3];
            order.sort_by(|&a, &b| quadrants[a].safety.total_cmp(&quadrants[b].safety));

            let n = s.bodyguards;
            let mut targets: Vec<Option<Vec2>> = vec![None; n];
            let guards = world.guard_positions();
            for &q in &order {
                let quadrant = quadrants[q];
                if quadrant.safety >= 1.0 || quadrant.direction.norm() <= 0.0 {
                    continue;
                }
                let radius = (0.6 * quadrant.nearest).clamp(s.reward.ring_min + 0.02, ring_mid(s));
                let target = vip + quadrant.direction.normalize() * radius;
                let free = (0..n)
                    .filter(|&i| targets[i].is_none())
                    .min_by(|&a, &b| (guards[a] - target).norm().total_cmp(&(guards[b] - target).norm()));
                match free {
                    Some(i) => targets[i] = Some(target),
                    None => break,
                }
            }
            if offsets.len() != n {
                *offsets = circle_offsets(s);
            }
            drive_targets.clear();
            drive_targets.extend((0..n).map(|i| targets[i].unwrap_or(vip + offsets[i])));
            drive_to(world, drive_targets, out);
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn movement_reproduces_small_forces_and_scales_large_ones() {
        let mut a = [0.0; 5];
        movement_for_force(Vec2::new(2.0, -1.0), 5.0, &mut a);
        assert!((a[1] - a[2] - 0.4).abs() < 1e-6 && (a[3] - a[4] + 0.2).abs() < 1e-6);
        assert!((a.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        movement_for_force(Vec2::new(30.0, 10.0), 5.0, &mut a);
        assert!((a[1] - 0.75).abs() < 1e-6 && (a[3] - 0.25).abs() < 1e-6 && a[0].abs() < 1e-6);
    }

    #[test]
    fn driving_every_bodyguard_at_once_matches_one_at_a_time() {
        let config = proto::config::Config::parse("[scenario]\nbodyguards = 5").unwrap();
        let scenario = std::sync::Arc::new(config.scenario.clone());
        let mut world = World::new(scenario.clone(), true, 3);
        let mut rng = Rng::seed_from_u64(9);
        let mut rewards = vec![0.0; 5];
        let still: Vec<f32> = (0..5).flat_map(|_| [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]).collect();
        for _ in 0..20 {
            world.step(&still, &mut rewards);
            let targets: Vec<Vec2> = (0..5)
                .map(|_| {
                    Vec2::new(
                        rand::Rng::random_range(&mut rng, -1.0..1.0),
                        rand::Rng::random_range(&mut rng, -1.0..1.0),
                    )
                })
                .collect();
            let act_dim = scenario.act_dim();
            let mut batch = vec![0.0; 5 * act_dim];
            drive_to(&world, &targets, &mut batch);
            let mut single = vec![0.0; 5 * act_dim];
            for (i, out) in single.chunks_exact_mut(act_dim).enumerate() {
                go_to(&world, i, targets[i], out);
            }
            assert_eq!(batch, single);
        }
    }
}
