//! `shield`: a strong hand-written bodyguard team, the bar a learned team must clear.
//!
//! It is `circle` made to protect. The evenly spaced formation turns toward where the threat
//! will come from, and each bodyguard then turns, within its own sector of the formation, to
//! meet the bystanders that threaten from there. The team stands close to the VIP (0.23–0.28,
//! where a bodyguard's disc hides a wide angle), moves along its circle instead of cutting
//! through it, and leans against bystanders who push it toward the VIP. Most of what it gains
//! is physical: a bodyguard's disc (0.08) holds an approaching bystander off by MPE contact
//! forces before it can touch the VIP, and a touching bystander's threat is 1 whoever blocks
//! its line. Every choice was measured with `actor eval` (see the README's figures).

use super::scripted::{for_each_world, silent, write_movement};
use super::Policy;
use crate::vec_env::VecEnv;
use crate::world::{steering, threat, Vec2, World};
use proto::config::{Scenario, MOVE_CHOICES};
use std::f32::consts::{PI, TAU};

/// The choices of `shield`, fixed by evaluation on `configs/mall.toml`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tuning {
    /// Where the bodyguards stand, from the VIP: `[inner, outer]`. The nearest threat at
    /// distance `d` puts them at `d − reach`, clamped to this band; the inner edge keeps a
    /// margin over the ring's (0.2) for the pushes bystanders give.
    pub radius: [f32; 2],
    /// How far from the nearest threat (centre to centre) the formation stands; touching is 0.13.
    pub reach: f32,
    /// A bodyguard's waypoint is at most this far ahead of it along its circle (arc length).
    pub lead: f32,
    /// Bystanders are followed this many steps ahead, at constant velocity, in the VIP's frame.
    pub horizon_steps: f32,
    /// A bystander is met where it will cross this circle around the VIP (where it would
    /// first touch a bodyguard standing at the outer edge of the band, with room to spare).
    pub meet_radius: f32,
    /// The force a bodyguard adds toward a bystander pushing it inward, in units of its
    /// largest force (more than 1 outweighs its drive along the ring; from 1.4 on it chases
    /// bystanders out of the ring).
    pub lean: f32,
    /// A bystander this much beyond touching already counts as pushing.
    pub lean_margin: f32,
    /// The outward force, in units of the largest, of a bodyguard that is within `hold_band`
    /// of the ring's inner edge (full at the edge).
    pub hold: f32,
    pub hold_band: f32,
    /// Weight of the formation's present orientation against the threat's when choosing
    /// where it turns: with no threat it holds still; with a faint one it does not swing.
    pub inertia: f32,
}

impl Default for Tuning {
    fn default() -> Tuning {
        Tuning {
            radius: [0.23, 0.28],
            reach: 0.13,
            lead: 0.15,
            horizon_steps: 5.0,
            meet_radius: 0.5,
            lean: 1.2,
            lean_margin: 0.03,
            hold: 1.5,
            hold_band: 0.015,
            inertia: 0.05,
        }
    }
}

/// What `shield` sees of one world (hand-built in tests).
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    pub vip: Vec2,
    pub vip_velocity: Vec2,
    pub vip_goal: Vec2,
    pub bystanders: &'a [Vec2],
    pub bystander_velocities: &'a [Vec2],
    pub guards: &'a [Vec2],
    pub guard_velocities: &'a [Vec2],
}

impl<'a> Scene<'a> {
    pub fn of(world: &'a World) -> Scene<'a> {
        Scene {
            vip: world.vip_position(),
            vip_velocity: world.vip_velocity(),
            vip_goal: world.vip_goal(),
            bystanders: world.bystander_positions(),
            bystander_velocities: world.bystander_velocities(),
            guards: world.guard_positions(),
            guard_velocities: world.guard_velocities(),
        }
    }
}

/// `shield`; see the module's doc.
#[derive(Default)]
pub struct Shield {
    tuning: Tuning,
    plan: Plan,
}

impl Shield {
    pub fn new(tuning: Tuning) -> Shield {
        Shield { tuning, plan: Plan::default() }
    }
}

impl Policy for Shield {
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]) {
        let Shield { tuning, plan } = self;
        let default_tuning = *tuning == Tuning::default();
        for_each_world(envs, actions, |world, out| {
            let s = world.scenario();
            // A world that observes shield's advice has planned this state already.
            let plan = match world.shield_plan().filter(|_| default_tuning) {
                Some(made) => made,
                None => {
                    plan.make(&Scene::of(world), s, tuning);
                    &*plan
                }
            };
            plan.write_actions(s, out);
        });
    }
}

/// The movement that asks for `force`, in units of the largest (`|x| + |y| ≤ 1`, the most a
/// soft one-hot movement can say): what `shield` writes, and the observation's `shield_advice`.
pub fn movement_of(force: Vec2, s: &Scenario) -> [f32; 2] {
    let (fx, fy) = (force.x / s.physics.sensitivity, force.y / s.physics.sensitivity);
    let scale = (fx.abs() + fy.abs()).max(1.0);
    [fx / scale, fy / scale]
}

/// `shield`'s plan for `world`, into `plan`: bodyguard `i`'s advice is `movement_of` its force.
pub fn advise(world: &World, plan: &mut Plan) {
    plan.make(&Scene::of(world), world.scenario(), &Tuning::default());
}

/// A threatening bystander as `shield` weighs it: the angle around the VIP at which a
/// bodyguard should meet it, how much it threatens, and how far it is now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Approach {
    pub angle: f32,
    pub weight: f32,
    pub distance: f32,
}

/// One step's decisions for one world. Its buffers are reused from step to step (the world
/// allocates nothing per step, and neither does its policy).
#[derive(Debug, Default, Clone)]
pub struct Plan {
    pub approaches: Vec<Approach>,
    /// Per bodyguard: its angle around the VIP now; the angle of the slot it heads for; the
    /// point it heads for this step (a waypoint on its circle); the force it applies.
    pub angles: Vec<f32>,
    pub slots: Vec<f32>,
    pub waypoints: Vec<Vec2>,
    pub forces: Vec<Vec2>,
    /// The circle the bodyguards stand on (radius around the VIP).
    pub radius: f32,
    /// Bodyguards in increasing angle around the VIP.
    by_angle: Vec<usize>,
}

impl Plan {
    /// Writes the team's actions (`guards × act_dim`): each bodyguard's force as its movement
    /// (`movement_of`), and silence.
    pub fn write_actions(&self, s: &Scenario, out: &mut [f32]) {
        for (force, a) in self.forces.iter().zip(out.chunks_exact_mut(s.act_dim())) {
            let (movement, utterance) = a.split_at_mut(MOVE_CHOICES);
            let [x, y] = movement_of(*force, s);
            write_movement(x, y, movement);
            silent(utterance);
        }
    }

    /// Decides every bodyguard's slot, waypoint and force for `scene`.
    pub fn make(&mut self, scene: &Scene, s: &Scenario, tuning: &Tuning) {
        let n = scene.guards.len();
        let vip_velocity = next_vip_velocity(scene, s);
        approaches(scene, s, tuning, vip_velocity, &mut self.approaches);
        let nearest = self.approaches.iter().map(|a| a.distance).fold(f32::INFINITY, f32::min);
        self.radius = (nearest - tuning.reach).clamp(tuning.radius[0], tuning.radius[1]);
        self.assign_slots(scene, formation_angle(&self.approaches, scene, tuning));
        self.turn_within_sectors();
        self.waypoints.clear();
        self.forces.clear();
        for i in 0..n {
            let waypoint = along_ring(scene.guards[i], scene.vip, self.slots[i], self.radius, tuning.lead);
            let mut force = drive_force(scene, i, waypoint, vip_velocity, s);
            if let Some(push) = inward_push(scene, i, s, tuning.lean_margin) {
                force -= push * (tuning.lean * s.physics.sensitivity);
            }
            let out = scene.guards[i] - scene.vip;
            let r = out.norm();
            if r > 0.0 {
                let short = ((s.reward.ring_min + tuning.hold_band - r) / tuning.hold_band).clamp(0.0, 1.0);
                force += out / r * (tuning.hold * short * s.physics.sensitivity);
            }
            self.waypoints.push(waypoint);
            self.forces.push(force);
        }
    }

    /// Gives each bodyguard one of the formation's `n` evenly spaced slots (one at
    /// `formation`), keeping their order around the VIP so that none crosses another's path,
    /// and choosing the rotation of that order that moves them least.
    fn assign_slots(&mut self, scene: &Scene, formation: f32) {
        let n = scene.guards.len();
        self.angles.clear();
        self.angles.extend(scene.guards.iter().map(|g| angle_of(g - scene.vip)));
        self.by_angle.clear();
        self.by_angle.extend(0..n);
        let angles = &self.angles;
        self.by_angle.sort_unstable_by(|&a, &b| angles[a].total_cmp(&angles[b]).then(a.cmp(&b)));
        self.slots.clear();
        self.slots.resize(n, 0.0);
        let Some(&first) = self.by_angle.first() else { return };
        let spacing = TAU / n as f32;
        // The slots in increasing angle, from the one at or below the first bodyguard's angle.
        let base = formation + ((angles[first] - formation) / spacing).floor() * spacing;
        let slot = |k: usize| base + spacing * k as f32;
        let cost = |shift: usize| -> f32 {
            (0..n).map(|j| wrap(slot((j + shift) % n) - angles[self.by_angle[j]]).abs()).sum()
        };
        let best = (0..n).min_by(|&a, &b| cost(a).total_cmp(&cost(b))).unwrap_or(0);
        for j in 0..n {
            self.slots[self.by_angle[j]] = wrap(slot((j + best) % n));
        }
    }

    /// Each bodyguard owns the sector of its slot (half the spacing either side) and turns
    /// from the slot to the weighted mean angle of the approaches in that sector.
    fn turn_within_sectors(&mut self) {
        let half_sector = PI / self.slots.len().max(1) as f32;
        for slot in &mut self.slots {
            let (mut turn, mut weight) = (0.0, 0.0);
            for a in &self.approaches {
                let off = wrap(a.angle - *slot);
                if off.abs() < half_sector {
                    turn += off * a.weight;
                    weight += a.weight;
                }
            }
            // The small constant lets faint threats turn a bodyguard only part of the way.
            *slot = wrap(*slot + turn / (weight + 1e-3));
        }
    }
}

/// `a` wrapped into `(−π, π]`.
fn wrap(a: f32) -> f32 {
    let a = a.rem_euclid(TAU);
    if a > PI {
        a - TAU
    } else {
        a
    }
}

fn angle_of(v: Vec2) -> f32 {
    v.y.atan2(v.x)
}

fn direction(angle: f32) -> Vec2 {
    let (sin, cos) = angle.sin_cos();
    Vec2::new(cos, sin)
}

/// Every threatening bystander's approach, into `out`. A bystander is followed over the next
/// `horizon_steps` (in the VIP's frame, at constant velocities): it weighs by its threat level
/// at its closest, and is met where it will cross the `meet_radius` circle before that (where
/// it is now if already inside; at its closest if it never crosses).
pub fn approaches(scene: &Scene, s: &Scenario, tuning: &Tuning, vip_velocity: Vec2, out: &mut Vec<Approach>) {
    out.clear();
    let contact = s.vip.size + s.bystander.size;
    let horizon = tuning.horizon_steps * s.physics.dt;
    let circle = tuning.meet_radius;
    for (b, v) in scene.bystanders.iter().zip(scene.bystander_velocities) {
        let rel = b - scene.vip;
        let distance = rel.norm();
        let w = v - vip_velocity;
        let w2 = w.norm_squared();
        let closest_at = if w2 > 0.0 { (-rel.dot(&w) / w2).clamp(0.0, horizon) } else { 0.0 };
        let closest = rel + w * closest_at;
        let weight = threat::threat_level(closest.norm(), contact, &s.threat);
        if weight <= 0.0 {
            continue;
        }
        let meet = if distance <= circle || w2 == 0.0 {
            rel
        } else {
            // The first τ with |rel + w·τ| = circle, if there is one before the closest point.
            let (half_b, c) = (rel.dot(&w), distance * distance - circle * circle);
            let disc = half_b * half_b - w2 * c;
            let tau = (-half_b - disc.max(0.0).sqrt()) / w2;
            if disc >= 0.0 && (0.0..=closest_at).contains(&tau) {
                rel + w * tau
            } else {
                closest
            }
        };
        if meet.norm_squared() > 0.0 {
            out.push(Approach { angle: angle_of(meet), weight, distance });
        }
    }
}

/// The angle the formation turns to (one slot faces it): the N-fold mean of the approaches'
/// angles by weight (N bodyguards: angles are multiplied by N, averaged as unit vectors and
/// divided back), so that two threats a slot apart each get a bodyguard rather than one
/// standing between them. The formation's present orientation weighs `inertia`.
pub fn formation_angle(approaches: &[Approach], scene: &Scene, tuning: &Tuning) -> f32 {
    let n = scene.guards.len().max(1) as f32;
    let threat: Vec2 = approaches.iter().map(|a| direction(a.angle * n) * a.weight).sum();
    let present: Vec2 = scene.guards.iter().map(|g| direction(angle_of(g - scene.vip) * n)).sum();
    angle_of(threat + present * (tuning.inertia / n)) / n
}

/// Where a bodyguard at `guard` heads for to reach the slot at `slot_angle` on the circle of
/// `radius` around the VIP: a point on that circle at most `lead` (arc length) ahead of it, so
/// that it travels around the VIP, never through it.
pub fn along_ring(guard: Vec2, vip: Vec2, slot_angle: f32, radius: f32, lead: f32) -> Vec2 {
    let at = angle_of(guard - vip);
    let max_turn = lead / radius;
    let turn = wrap(slot_angle - at).clamp(-max_turn, max_turn);
    vip + direction(at + turn) * radius
}

/// The VIP's velocity after this step: it steers to its preferred velocity (toward its goal,
/// slowed for bystanders ahead in its personal space), as `world::steering` has it. Moving
/// the bodyguards with the VIP as it will move keeps the leading one from being run into.
pub fn next_vip_velocity(scene: &Scene, s: &Scenario) -> Vec2 {
    let intent = steering::Intent::toward(scene.vip, scene.vip_goal, s.vip.preferred_speed, s.physics.dt);
    let cos_cone = s.vip.yield_cone_deg.to_radians().cos();
    let factor = scene.bystanders.iter().fold(1.0f32, |f, b| {
        let rel = b - scene.vip;
        f.min(steering::vip_yield_factor(
            rel,
            rel.norm_squared(),
            intent.dir,
            &s.vip,
            s.bystander.size,
            cos_cone,
        ))
    });
    let force =
        steering::steering_force(scene.vip_velocity, intent.velocity() * factor, &s.physics, s.vip.max_force);
    scene.vip_velocity * (1.0 - s.physics.damping) + force * (s.physics.dt / s.physics.mass)
}

/// The force that brings bodyguard `i` to `target` in about two steps and then moves it along
/// with the VIP (as `circle` drives its bodyguards).
fn drive_force(scene: &Scene, i: usize, target: Vec2, vip_velocity: Vec2, s: &Scenario) -> Vec2 {
    let (p, v) = (scene.guards[i], scene.guard_velocities[i]);
    let desired = vip_velocity + (target - p) * (0.5 / s.physics.dt);
    let desired = desired * (s.bodyguard.max_speed / desired.norm().max(s.bodyguard.max_speed));
    (desired - v * (1.0 - s.physics.damping)) * (s.physics.mass / s.physics.dt)
}

/// The unit direction in which touching bystanders push bodyguard `i` toward the VIP (their
/// contact directions, summed over those whose push has an inward part), if any does.
pub fn inward_push(scene: &Scene, i: usize, s: &Scenario, margin: f32) -> Option<Vec2> {
    let g = scene.guards[i];
    let outward = g - scene.vip;
    let touch = s.bodyguard.size + s.bystander.size + margin;
    let mut push = Vec2::zeros();
    for b in scene.bystanders {
        let away = g - b;
        let d2 = away.norm_squared();
        if d2 < touch * touch && d2 > 0.0 && away.dot(&outward) < 0.0 {
            push += away / d2.sqrt();
        }
    }
    (push.norm_squared() > 0.0).then(|| push.normalize())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario() -> Scenario {
        proto::config::Config::parse("").unwrap().scenario
    }

    /// The plan a world that observes the advice keeps, which `Shield` acts on, is the plan of
    /// the state the policy acts in, after resets and steps alike.
    #[test]
    fn the_worlds_plan_is_the_plan_of_its_current_state() {
        let mut s = scenario();
        s.observation.shield_advice = true;
        let mut rollout =
            crate::rollout::Rollout::new(VecEnv::new(std::sync::Arc::new(s.clone()), 4, 5, true));
        let mut own = Plan::default();
        for _ in 0..60 {
            for world in rollout.envs().worlds() {
                own.make(&Scene::of(world), &s, &Tuning::default());
                assert_eq!(world.shield_plan().expect("observed").forces, own.forces);
            }
            rollout.step(&mut Shield::default());
        }
    }

    /// Three bodyguards evenly at radius 0.24 around the VIP (at the origin), the first at
    /// angle `first` (radians).
    fn guards_at(first: f32) -> Vec<Vec2> {
        (0..3).map(|i| direction(first + TAU * i as f32 / 3.0) * 0.24).collect()
    }

    /// Everyone at rest, the VIP at its goal (so it stays).
    fn scene<'a>(bystanders: &'a [Vec2], still: &'a [Vec2], guards: &'a [Vec2]) -> Scene<'a> {
        Scene {
            vip: Vec2::zeros(),
            vip_velocity: Vec2::zeros(),
            vip_goal: Vec2::zeros(),
            bystanders,
            bystander_velocities: &still[..bystanders.len()],
            guards,
            guard_velocities: &still[..guards.len()],
        }
    }

    fn degrees_between(a: f32, b: f32) -> f32 {
        wrap(a - b).abs().to_degrees()
    }

    #[test]
    fn the_formation_turns_toward_a_single_threat() {
        let s = scenario();
        let still = [Vec2::zeros(); 4];
        let guards = guards_at(0.0);
        let mut plan = Plan::default();
        for threat_deg in [10.0f32, 75.0, 160.0, -100.0] {
            let at = threat_deg.to_radians();
            let bystanders = [direction(at) * 0.3, Vec2::new(0.9, 0.9)];
            let seen = scene(&bystanders, &still, &guards);
            // Without inertia the formation itself faces the threat, evenly spaced.
            let steady = Tuning { inertia: 0.0, ..Tuning::default() };
            plan.make(&seen, &s, &steady);
            let mut slots = plan.slots.clone();
            slots.sort_by(f32::total_cmp);
            let off = slots.iter().map(|&a| degrees_between(a, at)).fold(f32::INFINITY, f32::min);
            assert!(off < 0.1, "a slot faces the threat at {threat_deg}°: {off}° off");
            for k in 0..3 {
                let gap = degrees_between(slots[(k + 1) % 3], slots[k]);
                assert!((gap - 120.0).abs() < 0.1, "evenly spaced: {slots:?}");
            }
            // With it, the formation turns part of the way and the bodyguard whose sector
            // holds the threat the rest (all but a few degrees).
            plan.make(&seen, &s, &Tuning::default());
            let off = plan.slots.iter().map(|&a| degrees_between(a, at)).fold(f32::INFINITY, f32::min);
            assert!(off < 3.0, "a bodyguard turns to the threat at {threat_deg}°: {off}° off");
        }
    }

    #[test]
    fn the_nearest_bodyguard_takes_the_slot_facing_the_threat() {
        let s = scenario();
        let still = [Vec2::zeros(); 4];
        let guards = guards_at(0.0); // at 0°, 120°, 240°
        let bystanders = [direction(100f32.to_radians()) * 0.3];
        let mut plan = Plan::default();
        plan.make(&scene(&bystanders, &still, &guards), &s, &Tuning { inertia: 0.0, ..Tuning::default() });
        assert!(degrees_between(plan.slots[1], 100f32.to_radians()) < 0.1, "{:?}", plan.slots);
        // Every bodyguard turns the same way (−20°): none crosses another.
        for (i, &slot) in plan.slots.iter().enumerate() {
            let turn = wrap(slot - TAU * i as f32 / 3.0).to_degrees();
            assert!((turn + 20.0).abs() < 0.1, "guard {i} turns {turn}°");
        }
    }

    #[test]
    fn a_threat_on_its_way_is_met_where_it_will_arrive() {
        let s = scenario();
        let guards = guards_at(0.0);
        let still = [Vec2::zeros(); 3];
        // A bystander at 0.6 on the +x axis walking at 0.5 straight at a point 0.05 above
        // the VIP: met where it crosses the 0.5 circle, a little above the axis, not at 0°.
        let from = Vec2::new(0.6, 0.0);
        let velocity = [(Vec2::new(0.0, 0.05) - from).normalize() * 0.5];
        let seen = Scene {
            bystanders: std::slice::from_ref(&from),
            bystander_velocities: &velocity,
            ..scene(&[], &still, &guards)
        };
        let mut out = Vec::new();
        approaches(&seen, &s, &Tuning::default(), Vec2::zeros(), &mut out);
        assert_eq!(out.len(), 1);
        let meet = direction(out[0].angle) * 0.5 - from;
        assert!(meet.normalize().dot(&velocity[0].normalize()) > 0.9999, "on its path");
        assert!(out[0].angle > 0.0 && out[0].angle.to_degrees() < 10.0, "{}", out[0].angle.to_degrees());
        // Five steps of 0.05 take it from 0.6 to about 0.35: its threat level there.
        let closest = (from + velocity[0] * 0.5).norm();
        let expected = threat::threat_level(closest, 0.1, &s.threat);
        assert!(expected > 0.0 && (out[0].weight - expected).abs() < 1e-6);
        assert!((out[0].distance - 0.6).abs() < 1e-6);
        // Walking away, it threatens nothing.
        let away = [Vec2::new(0.5, 0.0)];
        approaches(
            &Scene { bystander_velocities: &away, ..seen },
            &s,
            &Tuning::default(),
            Vec2::zeros(),
            &mut out,
        );
        assert!(out.is_empty());
    }

    #[test]
    fn waypoints_stay_in_the_ring_band() {
        let s = scenario();
        let tuning = Tuning::default();
        let still = [Vec2::zeros(); 12];
        let mut plan = Plan::default();
        let mut rng = <crate::rng::Rng as rand::SeedableRng>::seed_from_u64(3);
        let mut uniform = |lo: f32, hi: f32| rand::Rng::random_range(&mut rng, lo..hi);
        for _ in 0..500 {
            let bystanders: Vec<Vec2> =
                (0..10).map(|_| Vec2::new(uniform(-0.5, 0.5), uniform(-0.5, 0.5))).collect();
            let guards: Vec<Vec2> =
                (0..3).map(|_| direction(uniform(-PI, PI)) * uniform(0.1, 0.45)).collect();
            plan.make(&scene(&bystanders, &still, &guards), &s, &tuning);
            for w in &plan.waypoints {
                let r = w.norm();
                assert!(
                    r >= tuning.radius[0] - 1e-5 && r <= tuning.radius[1] + 1e-5,
                    "waypoint at {r}, band {:?}",
                    tuning.radius
                );
                assert!(r >= s.reward.ring_min && r <= s.reward.ring_max);
            }
        }
    }

    #[test]
    fn a_bodyguard_changing_sides_goes_around_the_vip() {
        let (vip, radius, lead) = (Vec2::new(0.3, -0.2), 0.22, 0.2);
        let mut guard = vip + direction(0.0) * radius;
        let slot = 170f32.to_radians();
        let mut closest = f32::INFINITY;
        for _ in 0..20 {
            let next = along_ring(guard, vip, slot, radius, lead);
            assert!(((next - vip).norm() - radius).abs() < 1e-5, "the waypoint is on the circle");
            assert!((next - guard).norm() <= lead + 1e-5, "at most `lead` ahead");
            // The straight way from the guard to its waypoint keeps clear of the VIP.
            let segment = threat::disc_cuts_segment(vip, 0.8 * radius, guard, next);
            assert!(!segment, "the path from {guard} to {next} cuts toward the VIP");
            closest = closest.min((next - vip).norm());
            guard = next;
        }
        assert!(degrees_between(angle_of(guard - vip), slot) < 1e-3, "it arrives");
        assert!(closest >= radius - 1e-5);
    }

    #[test]
    fn a_bodyguard_pushed_toward_the_vip_leans_back() {
        let s = scenario();
        let still = [Vec2::zeros(); 4];
        let guards = guards_at(0.0);
        // A bystander overlapping the first bodyguard from outside, on its line to the VIP.
        let pusher = [Vec2::new(0.24 + 0.12, 0.0)];
        let pushed = scene(&pusher, &still, &guards);
        let push = inward_push(&pushed, 0, &s, 0.01).unwrap();
        assert!(push.x < -0.99, "the contact pushes it inward: {push}");
        let (mut leaning, mut upright) = (Plan::default(), Plan::default());
        leaning.make(&pushed, &s, &Tuning::default());
        upright.make(&pushed, &s, &Tuning { lean: 0.0, ..Tuning::default() });
        let (f, g) = (leaning.forces[0], upright.forces[0]);
        assert!(f.x > 0.5 * s.physics.sensitivity, "it pushes back outward: {f}");
        assert!(f.x > g.x + 0.5 * s.physics.sensitivity, "leaning adds the push: {f} vs {g}");
        // The others are not touched and do not lean.
        assert!(inward_push(&pushed, 1, &s, 0.01).is_none());
        assert_eq!(leaning.forces[1], upright.forces[1]);
        // A bystander touching from the VIP's side pushes it outward: no leaning.
        let inside = [Vec2::new(0.24 - 0.12, 0.0)];
        assert!(inward_push(&scene(&inside, &still, &guards), 0, &s, 0.01).is_none());
    }

    #[test]
    fn a_bodyguard_at_the_rings_inner_edge_is_held_out() {
        let s = scenario();
        let still = [Vec2::zeros(); 3];
        let mut guards = guards_at(0.0);
        guards[0] = Vec2::new(s.reward.ring_min, 0.0);
        let (mut held, mut free) = (Plan::default(), Plan::default());
        held.make(&scene(&[], &still, &guards), &s, &Tuning::default());
        free.make(&scene(&[], &still, &guards), &s, &Tuning { hold: 0.0, ..Tuning::default() });
        let extra = held.forces[0] - free.forces[0];
        assert!((extra.x - 1.5 * s.physics.sensitivity).abs() < 1e-3 && extra.y.abs() < 1e-4, "{extra}");
        assert_eq!(held.forces[1], free.forces[1], "the others are well inside the band");
    }

    #[test]
    fn shield_protects_better_than_circle() {
        let config = proto::config::Config::parse("").unwrap();
        let run = |p| crate::eval::evaluate(&config, &p, 300, 1, false).unwrap();
        let (circle, shield) = (run(super::super::PolicySpec::Circle), run(super::super::PolicySpec::Shield));
        assert!(
            shield.residual_threat.mean < circle.residual_threat.mean - 0.2,
            "{} vs {}",
            shield.residual_threat.mean,
            circle.residual_threat.mean
        );
        assert!(shield.return_.mean > circle.return_.mean + 0.2);
        assert!(shield.ring_violations.mean < 0.5, "{}", shield.ring_violations.mean);
    }
}
