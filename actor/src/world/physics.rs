//! MPE's physics, exactly (SPEC §3.1): softplus contact forces, then damped semi-implicit Euler
//! with a speed clamp. Every function works on plain slices so it can be tested on its own.

use super::proximity::ClosePair;
use super::{lanes, Vec2};
use proto::config::Physics;
use wide::{f32x4, CmpGt};

/// How far (in multiples of `contact_margin`) past touching a pair may be before its contact
/// force is skipped. At 25 margins the softplus term is `k·e^-25 ≈ 1.4e-14·k`: a force far
/// below what can move an f32 position within an episode, and skipping it keeps the step fast.
const CONTACT_CUTOFF_MARGINS: f32 = 25.0;

/// `ln(1 + e^x)` without overflow for large `x` (numpy's `logaddexp(0, x)`).
fn softplus(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// The MPE contact force pushing `a` away from `b` (apply `-F` to `b`), given
/// `delta = p_a − p_b`, or `None` when the pair is too far apart for the force to matter.
///
/// `dist = |p_a − p_b|`, `pen = k·ln(1 + exp(−(dist − (s_a + s_b))/k))`,
/// `F = contact_force · (p_a − p_b)/dist · pen`. Two entities at the same point would divide by
/// zero; they are pushed apart along `tie_break` instead (a unit vector the caller seeds).
pub fn contact_force(
    delta: Vec2,
    size_sum: f32,
    physics: &Physics,
    tie_break: impl FnOnce() -> Vec2,
) -> Option<Vec2> {
    let k = physics.contact_margin;
    let reach = contact_reach(size_sum, physics);
    let dist2 = delta.norm_squared();
    if dist2 > reach * reach {
        return None;
    }
    let dist = dist2.sqrt();
    let penetration = k * softplus(-(dist - size_sum) / k);
    let direction = if dist > 0.0 { delta / dist } else { tie_break() };
    Some(direction * (physics.contact_force * penetration))
}

/// How far apart two agents of radii summing to `size_sum` may be and still push each other.
pub fn contact_reach(size_sum: f32, physics: &Physics) -> f32 {
    size_sum + CONTACT_CUTOFF_MARGINS * physics.contact_margin
}

/// Adds the contact force of every close pair to `force` (MPE's `apply_environment_force`).
/// `pairs` must hold every pair within `contact_reach` (the broad phase guarantees it).
pub fn add_contact_forces(
    pairs: &[ClosePair],
    size: &[f32],
    physics: &Physics,
    mut tie_break: impl FnMut(usize, usize) -> Vec2,
    force: &mut [Vec2],
) {
    for p in pairs {
        if let Some(f) = contact_force(p.delta, size[p.a] + size[p.b], physics, || tie_break(p.a, p.b)) {
            force[p.a] += f;
            force[p.b] -= f;
        }
    }
}

/// MPE's `integrate_state`: `v ← v·(1 − damping)`, `v ← v + f/m·dt`, clamp `|v|` to
/// `max_speed[i]`, `p ← p + v·dt`. Two agents per instruction (see `lanes`); an odd last agent
/// takes `integrate_one`, which is also the reference the lanes are tested against.
pub fn integrate(pos: &mut [Vec2], vel: &mut [Vec2], force: &[Vec2], max_speed: &[f32], physics: &Physics) {
    let n = pos.len();
    let keep = f32x4::splat(1.0 - physics.damping);
    let accel_per_force = f32x4::splat(physics.dt / physics.mass);
    let dt = f32x4::splat(physics.dt);
    let (pos2, vel2) = (pos.as_chunks_mut::<2>().0, vel[..n].as_chunks_mut::<2>().0);
    let (force2, max2) = (force[..n].as_chunks::<2>().0, max_speed[..n].as_chunks::<2>().0);
    for (((p, v), f), max) in pos2.iter_mut().zip(vel2).zip(force2).zip(max2) {
        let next = lanes::load(v) * keep + lanes::load(f) * accel_per_force;
        let speed2 = lanes::norm_squared(next);
        let max = lanes::per_agent(max[0], max[1]);
        let next = speed2.cmp_gt(max * max).blend(next * (max / speed2.sqrt()), next);
        lanes::store(next, v);
        lanes::store(lanes::load(p) + next * dt, p);
    }
    if n % 2 == 1 {
        let i = n - 1;
        integrate_one(&mut pos[i], &mut vel[i], force[i], max_speed[i], physics);
    }
}

/// `integrate` for one agent.
pub fn integrate_one(pos: &mut Vec2, vel: &mut Vec2, force: Vec2, max_speed: f32, physics: &Physics) {
    let mut v = *vel * (1.0 - physics.damping) + force * (physics.dt / physics.mass);
    let speed2 = v.norm_squared();
    if speed2 > max_speed * max_speed {
        v *= max_speed / speed2.sqrt();
    }
    *vel = v;
    *pos += v * physics.dt;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn physics() -> Physics {
        Physics::default()
    }

    fn contacts(
        pos: &[Vec2],
        size: &[f32],
        active: &[bool],
        tie: impl FnMut(usize, usize) -> Vec2,
    ) -> Vec<Vec2> {
        let mut near = super::super::proximity::Proximity::default();
        near.compute(pos, active, contact_reach(0.1, &physics()));
        let mut force = vec![Vec2::zeros(); pos.len()];
        add_contact_forces(near.pairs(), size, &physics(), tie, &mut force);
        force
    }

    fn no_tie(_: usize, _: usize) -> Vec2 {
        unreachable!("no two entities coincide in this test")
    }

    fn close(actual: f32, expected: f64) {
        let tol = 1e-5 * expected.abs().max(1e-6);
        assert!(((actual as f64) - expected).abs() <= tol, "got {actual}, want {expected} (±{tol})");
    }

    /// Two discs of radius 0.05 with centres 0.09 apart overlap by 0.01. By hand (f64):
    /// x = −(0.09 − 0.1)/0.001 = 10, pen = 0.001·ln(1 + e^10) = 0.010000045398899218,
    /// F = 100·pen = 1.0000045398899218 along +x on a, −x on b.
    #[test]
    fn one_contact_matches_the_hand_worked_value() {
        let pos = [Vec2::new(0.09, 0.0), Vec2::new(0.0, 0.0)];
        let force = contacts(&pos, &[0.05, 0.05], &[true, true], no_tie);
        let pen = 0.001 * (1.0f64 + 10f64.exp()).ln();
        close(force[0].x, 100.0 * pen);
        close(force[1].x, -100.0 * pen);
        assert_eq!(force[0].y, 0.0);
    }

    /// Just apart (0.002 beyond touching): the softplus tail still pushes, 100·0.001·ln(1+e^−2).
    #[test]
    fn near_miss_feels_the_softplus_tail() {
        let f = contact_force(Vec2::new(0.0, 0.102), 0.1, &physics(), || unreachable!()).unwrap();
        close(f.y, 100.0 * 0.001 * (1.0f64 + (-2f64).exp()).ln());
    }

    #[test]
    fn far_pairs_and_ghosts_feel_nothing() {
        assert!(contact_force(Vec2::new(0.5, 0.0), 0.1, &physics(), || unreachable!()).is_none());
        let pos = [Vec2::new(0.09, 0.0), Vec2::zeros()];
        assert_eq!(contacts(&pos, &[0.05, 0.05], &[true, false], no_tie), [Vec2::zeros(); 2]);
    }

    #[test]
    fn coincident_entities_are_pushed_apart_without_nan() {
        let pos = [Vec2::new(0.3, 0.3), Vec2::new(0.3, 0.3)];
        let force = contacts(&pos, &[0.05, 0.05], &[true, true], |_, _| Vec2::new(0.0, 1.0));
        // dist = 0: pen = 0.001·ln(1 + e^100) = 0.1 + 0.001·ln(1 + e^−100) ≈ 0.1, F ≈ 10.
        close(force[0].y, 10.0);
        close(force[1].y, -10.0);
        assert!(force.iter().all(|f| f.x.is_finite() && f.y.is_finite()));
    }

    /// A crowd of 12 (two padded lanes' worth): the broad phase finds exactly the pairs a
    /// brute-force sum over all pairs finds.
    #[test]
    fn the_broad_phase_misses_no_pair() {
        let pos: Vec<Vec2> = (0..12).map(|i| Vec2::new(0.07 * i as f32, 0.02 * (i % 3) as f32)).collect();
        let size = [0.05; 12];
        let force = contacts(&pos, &size, &[true; 12], no_tie);
        for a in 0..12 {
            let mut want = Vec2::zeros();
            for b in 0..12 {
                if b != a {
                    if let Some(f) = contact_force(pos[a] - pos[b], 0.1, &physics(), || unreachable!()) {
                        want += f;
                    }
                }
            }
            assert!(
                (force[a] - want).norm() <= 1e-5 * want.norm().max(1e-6),
                "agent {a}: {:?} vs {want:?}",
                force[a]
            );
        }
        assert!(force[0].norm() > 0.1 && force[11].norm() > 0.1, "the ends of the line are pushed outward");
    }

    /// With no force the speed decays by (1 − 0.25) per step: after 3 steps 0.8 → 0.3375, and
    /// the position advances by dt·(0.6 + 0.45 + 0.3375) = 0.13875.
    #[test]
    fn damping_decays_velocity_geometrically() {
        let mut pos = [Vec2::zeros()];
        let mut vel = [Vec2::new(0.8, 0.0)];
        for _ in 0..3 {
            integrate(&mut pos, &mut vel, &[Vec2::zeros()], &[10.0], &physics());
        }
        close(vel[0].x, 0.3375);
        close(pos[0].x, 0.13875);
    }

    /// v = 0.5·0.75 + 5·0.1 = 0.875 per axis, |v| = 1.2374 > 1 → v = (1/√2, 1/√2),
    /// p = 0.1·v. Semi-implicit: the clamped velocity moves the position.
    #[test]
    fn speed_clamp_applies_before_the_position_update() {
        let mut pos = [Vec2::zeros()];
        let mut vel = [Vec2::new(0.5, 0.5)];
        integrate(&mut pos, &mut vel, &[Vec2::new(5.0, 5.0)], &[1.0], &physics());
        let h = std::f64::consts::FRAC_1_SQRT_2;
        close(vel[0].x, h);
        close(vel[0].y, h);
        close(pos[0].x, 0.1 * h);
    }

    #[test]
    fn integrating_in_lanes_matches_one_agent_at_a_time() {
        use rand::{Rng as _, SeedableRng};
        let mut rng = crate::rng::Rng::seed_from_u64(13);
        let mut v = || Vec2::new(rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0));
        for n in [1, 2, 5, 14] {
            let pos: Vec<Vec2> = (0..n).map(|_| v()).collect();
            let vel: Vec<Vec2> = (0..n).map(|_| v()).collect();
            let force: Vec<Vec2> = (0..n).map(|_| v() * 5.0).collect();
            let max_speed: Vec<f32> = (0..n).map(|i| [1.0, 0.5, 10.0][i % 3]).collect();
            let (mut p, mut w) = (pos.clone(), vel.clone());
            integrate(&mut p, &mut w, &force, &max_speed, &physics());
            for i in 0..n {
                let (mut p1, mut w1) = (pos[i], vel[i]);
                integrate_one(&mut p1, &mut w1, force[i], max_speed[i], &physics());
                assert_eq!((p[i], w[i]), (p1, w1), "agent {i} of {n}");
            }
        }
    }

    #[test]
    fn force_accelerates_by_dt_over_mass() {
        let mut pos = [Vec2::zeros()];
        let mut vel = [Vec2::zeros()];
        let p = Physics { mass: 2.0, ..physics() };
        integrate(&mut pos, &mut vel, &[Vec2::new(1.0, -3.0)], &[10.0], &p);
        close(vel[0].x, 0.05);
        close(vel[0].y, -0.15);
        close(pos[0].y, -0.015);
    }
}
