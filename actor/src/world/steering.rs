//! Scripted steering of the VIP and the bystanders (SPEC §3.2). Each scripted agent forms an
//! `Intent` (where it walks and how fast), adjusts it to the neighbours it meets among the
//! step's close pairs (the VIP yields, bystanders keep right), and `steering_force` turns the
//! resulting preferred velocity into the force MPE's integrator needs to reach it.

use super::proximity::ClosePair;
use super::{lanes, Vec2};
use proto::config::{Bystander, CrowdProtocol, Physics, Vip};
use std::hint::select_unpredictable;
use wide::{f32x4, CmpGt, CmpLe, CmpLt};

/// The force that makes the next velocity equal `v_pref`: `u = m·(v_pref − (1 − damping)·v)/dt`,
/// clipped to `max_force` in norm.
pub fn steering_force(v: Vec2, v_pref: Vec2, physics: &Physics, max_force: f32) -> Vec2 {
    let u = (v_pref - v * (1.0 - physics.damping)) * (physics.mass / physics.dt);
    // Branch-free clip: agents hover around the limit, where a branch would be a coin toss.
    let norm = u.norm();
    u * (max_force / norm.max(max_force))
}

/// `steering_force` for agents `0..v_pref.len()` (agent 0 with `first_max_force`, the rest
/// with `max_force`), two agents per instruction (see `lanes`): square roots and divisions are
/// the slowest instructions of the step. The same IEEE operations in the same order as
/// `steering_force`, so the same bits.
pub fn steering_forces(
    vel: &[Vec2],
    v_pref: &[Vec2],
    physics: &Physics,
    first_max_force: f32,
    max_force: f32,
    force: &mut [Vec2],
) {
    let n = v_pref.len();
    let (keep, per_velocity) = (f32x4::splat(1.0 - physics.damping), f32x4::splat(physics.mass / physics.dt));
    let mut limit = lanes::per_agent(first_max_force, max_force);
    let (vel2, force2) = (vel[..n].as_chunks::<2>().0, force[..n].as_chunks_mut::<2>().0);
    for ((f, v), want) in force2.iter_mut().zip(vel2).zip(v_pref.as_chunks::<2>().0) {
        let u = (lanes::load(want) - lanes::load(v) * keep) * per_velocity;
        let norm = lanes::norm_squared(u).sqrt();
        lanes::store(u * (limit / norm.max(limit)), f);
        limit = f32x4::splat(max_force);
    }
    if n % 2 == 1 {
        let i = n - 1;
        force[i] =
            steering_force(vel[i], v_pref[i], physics, if i == 0 { first_max_force } else { max_force });
    }
}

/// Where a scripted agent walks this step: a unit direction and a speed (0: standing still).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Intent {
    pub dir: Vec2,
    pub speed: f32,
}

impl Intent {
    pub const STILL: Intent = Intent { dir: Vec2::new(0.0, 0.0), speed: 0.0 };

    /// Toward `target` at `speed`, slowing so as to stop on it rather than overshoot.
    pub fn toward(from: Vec2, target: Vec2, speed: f32, dt: f32) -> Intent {
        let to = target - from;
        let dist = to.norm();
        if dist > 1e-6 {
            Intent { dir: to / dist, speed: speed.min(dist / dt) }
        } else {
            Intent::STILL
        }
    }

    pub fn walking(&self) -> bool {
        self.speed > 0.0
    }

    pub fn velocity(&self) -> Vec2 {
        self.dir * self.speed
    }
}

/// A bystander's current errand: walk to a store, dwell there, pick another.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Errand {
    pub store: usize,
    /// The store's centre pulled inside the mall, so that walking to it never leaves the mall.
    pub target: Vec2,
    /// Preferred walking speed, drawn once per bystander per episode.
    pub speed: f32,
    /// Steps left to stand at the store; 0 while walking.
    pub dwell_left: u32,
}

impl Errand {
    pub fn intent(&self, pos: Vec2, dt: f32) -> Intent {
        if self.dwell_left > 0 {
            Intent::STILL
        } else {
            Intent::toward(pos, self.target, self.speed, dt)
        }
    }
}

/// `errands[b].intent(pos[b], dt)` for every bystander `b`, two per instruction (see
/// `steering_forces`); the same bits as `Intent::toward`.
pub fn errand_intents(pos: &[Vec2], errands: &[Errand], dt: f32, intents: &mut [Intent]) {
    let n = errands.len();
    let (dt4, zero) = (f32x4::splat(dt), f32x4::ZERO);
    let (pos2, intents2) = (pos[..n].as_chunks::<2>().0, intents[..n].as_chunks_mut::<2>().0);
    for ((out, p), e) in intents2.iter_mut().zip(pos2).zip(errands.as_chunks::<2>().0) {
        let to = lanes::load(&[e[0].target, e[1].target]) - lanes::load(p);
        let dist = lanes::norm_squared(to).sqrt();
        let walks = dist.cmp_gt(f32x4::splat(1e-6));
        let dir = walks.blend(to / dist, zero).to_array();
        let speed = walks.blend(lanes::per_agent(e[0].speed, e[1].speed).min(dist / dt4), zero).to_array();
        for k in 0..2 {
            let walking = Intent { dir: Vec2::new(dir[2 * k], dir[2 * k + 1]), speed: speed[2 * k] };
            out[k] = if e[k].dwell_left > 0 { Intent::STILL } else { walking };
        }
    }
    if n % 2 == 1 {
        intents[n - 1] = errands[n - 1].intent(pos[n - 1], dt);
    }
}

/// Whether each bystander is within `radius` of its errand's target (`arrived[b]`), two per
/// instruction; the same bits as `(pos[b] − target).norm() <= radius`.
pub fn arrivals(pos: &[Vec2], errands: &[Errand], radius: f32, arrived: &mut Vec<bool>) {
    let n = errands.len();
    arrived.resize(n, false);
    let radius4 = f32x4::splat(radius);
    let pairs = pos[..n].as_chunks::<2>().0.iter().zip(errands.as_chunks::<2>().0);
    for ((p, e), out) in pairs.zip(arrived.as_chunks_mut::<2>().0) {
        let to = lanes::load(p) - lanes::load(&[e[0].target, e[1].target]);
        let within = lanes::norm_squared(to).sqrt().cmp_le(radius4).move_mask();
        *out = [within & 1 != 0, within & 4 != 0];
    }
    if n % 2 == 1 {
        arrived[n - 1] = (pos[n - 1] - errands[n - 1].target).norm() <= radius;
    }
}

/// How much the VIP slows for a bystander at `rel` (from the VIP, `d2 = |rel|²`): inside its
/// personal space and ahead of it, the speed falls linearly from full at `personal_space` to
/// zero at contact; otherwise 1.
pub fn vip_yield_factor(
    rel: Vec2,
    d2: f32,
    dir: Vec2,
    params: &Vip,
    bystander_size: f32,
    cos_cone: f32,
) -> f32 {
    // Branch-free: every close pair of every step goes through here.
    let d = d2.sqrt();
    let yields = (d2 < params.personal_space * params.personal_space) & (rel.dot(&dir) >= d * cos_cone);
    let contact = params.size + bystander_size;
    let factor = ((d - contact) / (params.personal_space - contact).max(1e-6)).clamp(0.0, 1.0);
    if yields {
        factor
    } else {
        1.0
    }
}

/// Who a bystander meets this step: the nearest agent ahead of it within its lookahead.
///
/// Kept as one key, `(d2 bits << 32) | other`: a non-negative f32's bits order like the float,
/// so the nearest candidate, the lowest index among equals, is the smallest key, and meeting
/// one more candidate is a single integer `min`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Encounter {
    key: u64,
}

impl Default for Encounter {
    fn default() -> Self {
        Encounter { key: u64::MAX }
    }
}

impl Encounter {
    fn candidate(other: usize, d2: f32) -> u64 {
        (d2.to_bits() as u64) << 32 | other as u64
    }

    pub fn nearest_ahead(&self) -> Option<usize> {
        (self.key != u64::MAX).then_some(self.key as u32 as usize)
    }
}

/// The crowd's constants of one scenario, derived once per world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CrowdTuning {
    /// The keep-right turn, as `(sin, cos)` of its angle.
    veer: (f32, f32),
    /// `cos` of the VIP's yield cone half-angle.
    pub cos_cone: f32,
    lookahead2: f32,
}

impl CrowdTuning {
    pub fn new(vip: &Vip, bystander: &Bystander) -> CrowdTuning {
        CrowdTuning {
            veer: bystander.keep_right_deg.to_radians().sin_cos(),
            cos_cone: vip.yield_cone_deg.to_radians().cos(),
            lookahead2: bystander.lookahead * bystander.lookahead,
        }
    }

    fn veer(&self, v: Vec2) -> Vec2 {
        let (s, c) = self.veer;
        Vec2::new(v.x * c + v.y * s, -v.x * s + v.y * c)
    }
}

/// Scans the step's close pairs once: for each bystander (agents `bystanders`, a range of
/// indices) the nearest agent ahead of it, and for the VIP (agent 0) its yield factor.
/// `intents[i]` is agent `i`'s intent (still for non-scripted agents).
pub fn scan_encounters(
    pairs: &[ClosePair],
    intents: &[Intent],
    bystanders: std::ops::RangeInclusive<usize>,
    tuning: &CrowdTuning,
    vip: &Vip,
    bystander_size: f32,
    encounters: &mut [Encounter],
) -> f32 {
    let (first, last) = (*bystanders.start(), *bystanders.end());
    // The pairs are ordered by their first agent, so the VIP's (agent 0's) come first: only
    // those can slow the VIP, and only they pay for its yield test.
    let vip_pairs = pairs.iter().take_while(|p| p.a == 0).count();
    let mut vip_factor = 1.0f32;
    if intents[0].walking() {
        for p in &pairs[..vip_pairs] {
            let factor =
                vip_yield_factor(-p.delta, p.d2, intents[0].dir, vip, bystander_size, tuning.cos_cone);
            let counts = (p.b >= first) & (p.b <= last);
            vip_factor = vip_factor.min(select_unpredictable(counts, factor, 1.0));
        }
    }
    // Only walking bystanders look for whom they meet. Everyone else's direction is zero, so
    // no one is ahead of them, except the VIP's: the VIP's own pairs meet only one way.
    debug_assert!(intents
        .iter()
        .enumerate()
        .all(|(i, intent)| i == 0 || bystanders.contains(&i) || !intent.walking()));
    // Which pair matters to whom is a coin toss: selects, not branches.
    let mut meet = |me: usize, other: usize, rel: Vec2, d2: f32| {
        let e = &mut encounters[me];
        let ahead = (rel.dot(&intents[me].dir) > 0.0) & (d2 < tuning.lookahead2);
        e.key = e.key.min(select_unpredictable(ahead, Encounter::candidate(other, d2), u64::MAX));
    };
    for p in &pairs[..vip_pairs] {
        meet(p.b, 0, p.delta, p.d2);
    }
    for p in &pairs[vip_pairs..] {
        meet(p.a, p.b, -p.delta, p.d2);
        meet(p.b, p.a, p.delta, p.d2);
    }
    vip_factor
}

/// What a bystander sees of a neighbour when negotiating right of way.
#[derive(Debug, Clone, Copy)]
pub struct Neighbour {
    pub pos: Vec2,
    pub vel: Vec2,
}

fn cross(a: Vec2, b: Vec2) -> f32 {
    a.x * b.y - a.y * b.x
}

/// The keep-right protocol: a bystander at `me` walking `intent` meets `other`, the nearest
/// agent ahead of it:
/// - someone standing or coming the other way: veer right by `keep_right_deg`;
/// - someone going the same way: do not walk faster than they do;
/// - someone crossing: whoever is closer to the crossing point goes first; the other slows to
///   `yield_speed_factor` of its speed.
pub fn give_way(
    me: Vec2,
    intent: Intent,
    other: Neighbour,
    tuning: &CrowdTuning,
    params: &Bystander,
) -> Vec2 {
    // Every case is computed and one is selected: which case a meeting falls in is a coin toss
    // for the branch predictor, and the arithmetic is cheaper than its mispredictions. (A
    // standing neighbour's heading is 0/0; the select never picks what depends on it.)
    let Intent { dir, speed } = intent;
    let other_speed = other.vel.norm();
    let heading = other.vel / other_speed;
    let alignment = heading.dot(&dir);
    let veer = tuning.veer(dir) * speed;
    let follow = dir * speed.min(other_speed * alignment);
    // Crossing paths: solve me + s·dir = other + u·heading.
    let rel = other.pos - me;
    let denom = cross(dir, heading);
    let s = cross(rel, heading) / denom;
    let u = cross(rel, dir) / denom;
    let i_yield = (denom.abs() > 1e-6) & (s > 0.0) & (u > 0.0) & (u < s);
    let crossing = dir * select_unpredictable(i_yield, speed * params.yield_speed_factor, speed);
    let same_way = alignment > std::f32::consts::FRAC_1_SQRT_2;
    let veers = (other_speed < 1e-3) | (alignment < -std::f32::consts::FRAC_1_SQRT_2);
    select_unpredictable(veers, veer, select_unpredictable(same_way, follow, crossing))
}

/// `give_way` for two bystanders at once (see `lanes`): `me`, `dir` and the neighbours' `pos`
/// and `vel` as pairs, `speed` per agent. The same IEEE operations in the same order, so the
/// same bits; lanes whose neighbour is a stand-in compute garbage the caller does not select.
fn give_way_lanes(
    me: f32x4,
    dir: f32x4,
    speed: f32x4,
    other_pos: f32x4,
    other_vel: f32x4,
    tuning: &CrowdTuning,
    params: &Bystander,
) -> f32x4 {
    let splat = f32x4::splat;
    let other_speed = lanes::norm_squared(other_vel).sqrt();
    let heading = other_vel / other_speed;
    let alignment = lanes::sum_pairs(heading * dir);
    let (sin, cos) = tuning.veer;
    let veer = (dir * splat(cos) + lanes::swap(dir) * f32x4::from([sin, -sin, sin, -sin])) * speed;
    let follow = dir * speed.min(other_speed * alignment);
    let rel = other_pos - me;
    let denom = lanes::cross(dir, heading);
    let s = lanes::cross(rel, heading) / denom;
    let u = lanes::cross(rel, dir) / denom;
    let zero = f32x4::ZERO;
    let i_yield = denom.abs().cmp_gt(splat(1e-6)) & s.cmp_gt(zero) & u.cmp_gt(zero) & u.cmp_lt(s);
    let crossing = dir * i_yield.blend(speed * splat(params.yield_speed_factor), speed);
    let same_way = alignment.cmp_gt(splat(std::f32::consts::FRAC_1_SQRT_2));
    let veers = other_speed.cmp_lt(splat(1e-3)) | alignment.cmp_lt(splat(-std::f32::consts::FRAC_1_SQRT_2));
    veers.blend(veer, same_way.blend(follow, crossing))
}

/// `bystander_preferred_velocity` of every bystander (agents `bystanders`) into `v_pref`, each
/// meeting its encounter, two per instruction: every pair computes `give_way` and selects it
/// where the bystander walks and met someone, where one branch per bystander would be a coin
/// toss. The same bits as `bystander_preferred_velocity`.
#[allow(clippy::too_many_arguments)]
pub fn bystanders_preferred_velocities(
    pos: &[Vec2],
    vel: &[Vec2],
    intents: &[Intent],
    encounters: &[Encounter],
    bystanders: std::ops::RangeInclusive<usize>,
    tuning: &CrowdTuning,
    params: &Bystander,
    v_pref: &mut [Vec2],
) {
    let (first, last) = (*bystanders.start(), *bystanders.end());
    let keep_right = params.protocol == CrowdProtocol::KeepRight;
    let mut me = first;
    while me < last {
        let pair = [me, me + 1];
        let [i0, i1] = pair.map(|i| intents[i]);
        let met = pair.map(|i| encounters[i].nearest_ahead());
        // A bystander who met no one stands in as its own neighbour: the lanes compute
        // nonsense for it, and the select below takes its intent instead.
        let [o0, o1] = [0, 1].map(|k| met[k].unwrap_or(pair[k]));
        let gives_way = [0, 1].map(|k| keep_right & met[k].is_some() & [i0, i1][k].walking());
        let dir = lanes::load(&[i0.dir, i1.dir]);
        let speed = lanes::per_agent(i0.speed, i1.speed);
        let yielding = give_way_lanes(
            lanes::load(&[pos[me], pos[me + 1]]),
            dir,
            speed,
            lanes::load(&[pos[o0], pos[o1]]),
            lanes::load(&[vel[o0], vel[o1]]),
            tuning,
            params,
        );
        let lane_mask = |on: bool| f32::from_bits(0u32.wrapping_sub(on as u32));
        let mask = lanes::per_agent(lane_mask(gives_way[0]), lane_mask(gives_way[1]));
        let v = mask.blend(yielding, dir * speed).to_array();
        (v_pref[me], v_pref[me + 1]) = (Vec2::new(v[0], v[1]), Vec2::new(v[2], v[3]));
        me += 2;
    }
    if me == last {
        let met = encounters[me].nearest_ahead().map(|j| Neighbour { pos: pos[j], vel: vel[j] });
        v_pref[me] = bystander_preferred_velocity(pos[me], intents[me], met, tuning, params);
    }
}

/// A bystander's preferred velocity: its intent, adjusted to whom it meets under the protocol.
#[inline]
pub fn bystander_preferred_velocity(
    me: Vec2,
    intent: Intent,
    encounter: Option<Neighbour>,
    tuning: &CrowdTuning,
    params: &Bystander,
) -> Vec2 {
    match (params.protocol, encounter) {
        (CrowdProtocol::KeepRight, Some(other)) if intent.walking() => {
            give_way(me, intent, other, tuning, params)
        }
        _ => intent.velocity(),
    }
}

/// Keeps a disc whose centre must stay within `[-half, half]²` inside, cancelling the outward
/// part of its velocity. (MPE has no walls; this applies only to bystanders, who never leave.)
pub fn confine(pos: &mut Vec2, vel: &mut Vec2, half: f32) {
    for axis in 0..2 {
        if pos[axis] > half {
            pos[axis] = half;
            vel[axis] = vel[axis].min(0.0);
        } else if pos[axis] < -half {
            pos[axis] = -half;
            vel[axis] = vel[axis].max(0.0);
        }
    }
}

/// `confine` for every agent, two per instruction: each coordinate is clamped on its own, so
/// the lanes need no pairing at all. Selects, not branches: who touches a wall is a coin toss.
pub fn confine_all(pos: &mut [Vec2], vel: &mut [Vec2], half: f32) {
    let n = pos.len();
    let (high, low, zero) = (f32x4::splat(half), f32x4::splat(-half), f32x4::ZERO);
    for (p, v) in pos.as_chunks_mut::<2>().0.iter_mut().zip(vel[..n].as_chunks_mut::<2>().0) {
        let (x, w) = (lanes::load(p), lanes::load(v));
        let (over, under) = (x.cmp_gt(high), x.cmp_lt(low));
        lanes::store(over.blend(high, under.blend(low, x)), p);
        lanes::store(over.blend(w.min(zero), under.blend(w.max(zero), w)), v);
    }
    if n % 2 == 1 {
        confine(&mut pos[n - 1], &mut vel[n - 1], half);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::proximity::Proximity;

    fn tuning() -> CrowdTuning {
        CrowdTuning::new(&Vip::default(), &Bystander::default())
    }

    fn east(speed: f32) -> Intent {
        Intent { dir: Vec2::new(1.0, 0.0), speed }
    }

    #[test]
    fn steering_reaches_the_preferred_velocity_in_one_step() {
        let physics = Physics::default();
        let v = Vec2::new(0.2, -0.1);
        let target = Vec2::new(0.3, 0.0);
        let u = steering_force(v, target, &physics, 100.0);
        let next = v * (1.0 - physics.damping) + u * (physics.dt / physics.mass);
        assert!((next - target).norm() < 1e-6);
        assert!(
            (steering_force(Vec2::zeros(), Vec2::new(10.0, 0.0), &physics, 5.0).norm() - 5.0).abs() < 1e-5
        );
    }

    #[test]
    fn intents_walk_at_speed_and_stop_on_the_target() {
        let i = Intent::toward(Vec2::zeros(), Vec2::new(1.0, 0.0), 0.4, 0.1);
        assert_eq!(i, east(0.4));
        // 0.02 away at dt 0.1: 0.2 per second lands exactly on it.
        let i = Intent::toward(Vec2::zeros(), Vec2::new(0.02, 0.0), 0.4, 0.1);
        assert!((i.speed - 0.2).abs() < 1e-6);
        let mut errand = Errand { store: 0, target: Vec2::new(1.0, 0.0), speed: 0.4, dwell_left: 3 };
        assert!(!errand.intent(Vec2::zeros(), 0.1).walking(), "dwelling bystanders stand");
        errand.dwell_left = 0;
        assert!(errand.intent(Vec2::zeros(), 0.1).walking());
    }

    #[test]
    fn the_vip_yields_to_someone_ahead_only() {
        let vip = Vip::default();
        let t = tuning();
        let dir = Vec2::new(1.0, 0.0);
        // Ahead at 0.2: factor (0.2 − 0.1)/(0.3 − 0.1) = 0.5.
        assert!(
            (vip_yield_factor(Vec2::new(0.2, 0.0), 0.04, dir, &vip, 0.05, t.cos_cone) - 0.5).abs() < 1e-6
        );
        assert_eq!(vip_yield_factor(Vec2::new(-0.2, 0.0), 0.04, dir, &vip, 0.05, t.cos_cone), 1.0, "behind");
        assert_eq!(
            vip_yield_factor(Vec2::new(0.35, 0.0), 0.1225, dir, &vip, 0.05, t.cos_cone),
            1.0,
            "too far"
        );
    }

    /// Agents: 0 the VIP walking east, 1 and 2 bystanders, 3 a bodyguard.
    #[test]
    fn encounters_come_from_the_close_pairs() {
        let pos = [Vec2::zeros(), Vec2::new(0.2, 0.0), Vec2::new(0.45, 0.05), Vec2::new(0.6, 0.0)];
        let mut near = Proximity::default();
        near.compute(&pos, &[true; 4], 0.3);
        let intents = [east(0.3), east(0.4), Intent { dir: Vec2::new(-1.0, 0.0), speed: 0.4 }, Intent::STILL];
        let mut encounters = [Encounter::default(); 4];
        let factor =
            scan_encounters(near.pairs(), &intents, 1..=2, &tuning(), &Vip::default(), 0.05, &mut encounters);
        assert!((factor - 0.5).abs() < 1e-6, "the VIP yields to bystander 1");
        assert_eq!(
            encounters[1].nearest_ahead(),
            Some(2),
            "1 meets 2 ahead (0.25 away), not the VIP behind it"
        );
        assert_eq!(encounters[2].nearest_ahead(), Some(1), "2, walking west, meets 1");
        assert_eq!(encounters[0].nearest_ahead(), None, "the VIP is not a bystander");
    }

    #[test]
    fn keep_right_veers_right_of_someone_coming_head_on_or_standing() {
        let params = Bystander::default();
        let oncoming = Neighbour { pos: Vec2::new(0.2, 0.0), vel: Vec2::new(-0.3, 0.0) };
        let v = give_way(Vec2::zeros(), east(0.4), oncoming, &tuning(), &params);
        assert!(v.y < 0.0, "right of +x is −y: {v:?}");
        assert!((v.norm() - 0.4).abs() < 1e-5);
        let standing = Neighbour { pos: Vec2::new(0.2, 0.0), vel: Vec2::zeros() };
        assert!(give_way(Vec2::zeros(), east(0.4), standing, &tuning(), &params).y < 0.0);
    }

    #[test]
    fn following_someone_matches_their_speed() {
        let slower = Neighbour { pos: Vec2::new(0.2, 0.0), vel: Vec2::new(0.25, 0.0) };
        let v = give_way(Vec2::zeros(), east(0.4), slower, &tuning(), &Bystander::default());
        assert!((v - Vec2::new(0.25, 0.0)).norm() < 1e-6);
    }

    #[test]
    fn whoever_is_farther_from_the_crossing_yields() {
        let params = Bystander::default();
        // The other is 0.05 from the crossing at (0.2, 0); I am 0.2 from it: I yield.
        let close_crosser = Neighbour { pos: Vec2::new(0.2, -0.05), vel: Vec2::new(0.0, 0.3) };
        let v = give_way(Vec2::zeros(), east(0.4), close_crosser, &tuning(), &params);
        assert!((v.x - 0.4 * params.yield_speed_factor).abs() < 1e-6);
        // The other is 0.25 from the crossing at (0.1, 0): I go first.
        let far_crosser = Neighbour { pos: Vec2::new(0.1, -0.25), vel: Vec2::new(0.0, 0.3) };
        let v = give_way(Vec2::zeros(), east(0.4), far_crosser, &tuning(), &params);
        assert!((v.x - 0.4).abs() < 1e-6);
    }

    #[test]
    fn without_a_protocol_bystanders_walk_straight() {
        let params = Bystander { protocol: CrowdProtocol::None, ..Bystander::default() };
        let oncoming = Neighbour { pos: Vec2::new(0.2, 0.0), vel: Vec2::new(-0.3, 0.0) };
        let v = bystander_preferred_velocity(Vec2::zeros(), east(0.4), Some(oncoming), &tuning(), &params);
        assert_eq!(v, Vec2::new(0.4, 0.0));
    }

    #[test]
    fn confine_clamps_and_stops_outward_motion() {
        let mut p = Vec2::new(0.97, -0.99);
        let mut v = Vec2::new(0.5, -0.2);
        confine(&mut p, &mut v, 0.95);
        assert_eq!(p, Vec2::new(0.95, -0.95));
        assert_eq!(v, Vec2::new(0.0, 0.0));
    }

    fn random_vec(rng: &mut crate::rng::Rng, half: f32) -> Vec2 {
        use rand::Rng as _;
        Vec2::new(rng.random_range(-half..half), rng.random_range(-half..half))
    }

    #[test]
    fn batched_steering_forces_match_one_at_a_time() {
        use rand::SeedableRng;
        let mut rng = crate::rng::Rng::seed_from_u64(11);
        let physics = Physics::default();
        for n in [1, 3, 4, 5, 11, 13] {
            let vel: Vec<Vec2> = (0..n).map(|_| random_vec(&mut rng, 1.0)).collect();
            let v_pref: Vec<Vec2> = (0..n).map(|_| random_vec(&mut rng, 0.6)).collect();
            let mut force = vec![Vec2::zeros(); n];
            steering_forces(&vel, &v_pref, &physics, 2.0, 5.0, &mut force);
            for i in 0..n {
                let max_force = if i == 0 { 2.0 } else { 5.0 };
                assert_eq!(
                    force[i],
                    steering_force(vel[i], v_pref[i], &physics, max_force),
                    "agent {i} of {n}"
                );
            }
        }
    }

    #[test]
    fn batched_confinement_and_arrivals_match_one_at_a_time() {
        use rand::SeedableRng;
        let mut rng = crate::rng::Rng::seed_from_u64(16);
        for n in [1, 2, 5, 10] {
            // Positions up to 1.2 from the centre of a mall whose inner half-size is 0.95:
            // some agents are past one wall or two.
            let pos: Vec<Vec2> = (0..n).map(|_| random_vec(&mut rng, 1.2)).collect();
            let vel: Vec<Vec2> = (0..n).map(|_| random_vec(&mut rng, 0.5)).collect();
            let (mut p, mut v) = (pos.clone(), vel.clone());
            confine_all(&mut p, &mut v, 0.95);
            for i in 0..n {
                let (mut p1, mut v1) = (pos[i], vel[i]);
                confine(&mut p1, &mut v1, 0.95);
                assert_eq!((p[i], v[i]), (p1, v1), "agent {i} of {n}");
            }
            let errands: Vec<Errand> = (0..n)
                .map(|b| Errand {
                    store: 0,
                    target: pos[b] + random_vec(&mut rng, 0.2),
                    speed: 0.3,
                    dwell_left: 0,
                })
                .collect();
            let mut arrived = Vec::new();
            arrivals(&pos, &errands, 0.1, &mut arrived);
            let want: Vec<bool> = (0..n).map(|b| (pos[b] - errands[b].target).norm() <= 0.1).collect();
            assert_eq!(arrived, want, "{n} bystanders");
        }
    }

    #[test]
    fn batched_preferred_velocities_match_one_at_a_time() {
        use rand::{Rng as _, SeedableRng};
        let mut rng = crate::rng::Rng::seed_from_u64(14);
        for protocol in [CrowdProtocol::KeepRight, CrowdProtocol::None] {
            let params = Bystander { protocol, ..Bystander::default() };
            for n in [2, 3, 6, 11] {
                for _ in 0..100 {
                    let pos: Vec<Vec2> = (0..n).map(|_| random_vec(&mut rng, 1.0)).collect();
                    // Some stand still: a neighbour's heading is then 0/0.
                    let vel: Vec<Vec2> =
                        (0..n).map(|i| random_vec(&mut rng, 0.5) * (i % 4 != 1) as u8 as f32).collect();
                    let intents: Vec<Intent> = (0..n)
                        .map(|i| match i % 5 {
                            0 => Intent::STILL,
                            _ => Intent::toward(pos[i], random_vec(&mut rng, 1.0), 0.4, 0.1),
                        })
                        .collect();
                    let encounters: Vec<Encounter> = (0..n)
                        .map(|i| match rng.random_range(0..3) {
                            0 => Encounter::default(),
                            _ => Encounter { key: Encounter::candidate((i + 1 + i % 2) % n, 0.01) },
                        })
                        .collect();
                    let mut v_pref = vec![Vec2::new(9.0, 9.0); n];
                    bystanders_preferred_velocities(
                        &pos,
                        &vel,
                        &intents,
                        &encounters,
                        1..=n - 1,
                        &tuning(),
                        &params,
                        &mut v_pref,
                    );
                    for me in 1..n {
                        let met =
                            encounters[me].nearest_ahead().map(|j| Neighbour { pos: pos[j], vel: vel[j] });
                        let want =
                            bystander_preferred_velocity(pos[me], intents[me], met, &tuning(), &params);
                        assert_eq!(v_pref[me], want, "bystander {me} of {n}");
                    }
                    assert_eq!(v_pref[0], Vec2::new(9.0, 9.0), "outside the range: untouched");
                }
            }
        }
    }

    #[test]
    fn batched_errand_intents_match_one_at_a_time() {
        use rand::{Rng as _, SeedableRng};
        let mut rng = crate::rng::Rng::seed_from_u64(12);
        for n in [1, 4, 6, 10] {
            let pos: Vec<Vec2> = (0..n).map(|_| random_vec(&mut rng, 1.0)).collect();
            let errands: Vec<Errand> = (0..n)
                .map(|b| Errand {
                    store: 0,
                    // Some stand on their target, some are close, some far.
                    target: [pos[b], pos[b] + Vec2::new(0.01, 0.0), random_vec(&mut rng, 1.0)][b % 3],
                    speed: rng.random_range(0.2..0.5),
                    dwell_left: (b % 4 == 1) as u32 * 3,
                })
                .collect();
            let mut intents = vec![Intent { dir: Vec2::new(9.0, 9.0), speed: 9.0 }; n];
            errand_intents(&pos, &errands, 0.1, &mut intents);
            for b in 0..n {
                assert_eq!(intents[b], errands[b].intent(pos[b], 0.1), "bystander {b} of {n}");
            }
        }
    }
}
