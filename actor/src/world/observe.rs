//! The bodyguards' observation (SPEC §3.3): fixed size, relative coordinates.
//!
//! Layout for bodyguard `i` (default sizes in brackets, total 60):
//!
//! | offset | what | size |
//! | --- | --- | --- |
//! | 0 | own velocity | 2 |
//! | 2 | own position − VIP position | 2 |
//! | 4 | VIP velocity | 2 |
//! | 6 | VIP goal − VIP position | 2 |
//! | 8 | each other bodyguard's position − own, in index order (0 with `teammates = false`) | 2·(N−1) [4] |
//! | … | the K bystanders nearest the VIP (with `nearest_to = "bodyguard"`, nearest this bodyguard), nearest first: position − own, then velocity | 4·K [40] |
//! | … | each other bodyguard's last utterance, in index order | dim_c·(N−1) [8] |
//! | … | with `threat_features` only: per observed bystander, its threat level and 1 if a bodyguard blocks it | 2·K [0] |
//! | … | with `closing_speeds` only: per observed bystander, how fast its distance to the VIP shrinks | K [0] |
//! | … | with `shield_advice` only: `shield`'s movement in this bodyguard's place, `(x, y)` with `\|x\| + \|y\| ≤ 1` (written by `World`, not here; 0 for ghost bodyguards) | 2 [0] |

use super::Vec2;

/// Where "own velocity" sits: a critic can read a teammate's off its observation.
pub const OWN_VELOCITY: usize = 0;
/// Where "own position − VIP position" sits: the learner reads the ring term off it.
pub const OWN_MINUS_VIP: usize = 2;
/// Where "VIP goal − VIP position" sits: the goal frame (`policy::frame`) turns by it.
pub const GOAL_MINUS_VIP: usize = 6;

pub fn obs_dim(guards: usize, nearest: usize, dim_c: usize) -> usize {
    crowd_at(guards) + 4 * nearest + dim_c * (guards - 1)
}

/// Where the observed bystanders start, in a team of `guards`.
pub fn crowd_at(guards: usize) -> usize {
    8 + 2 * (guards - 1)
}

/// The bystanders in order of distance to a point (the VIP, or a bodyguard), kept from step to step: the crowd moves
/// little in a step, so re-sorting last step's order is a near-no-op insertion sort, where a
/// fresh sort would pay a mispredicted branch per comparison.
#[derive(Debug, Clone, Default)]
pub struct CrowdOrder {
    /// `(distance² bits << 32) | index`: a non-negative f32's bits order like the float and the
    /// index breaks ties, so the order is total and the result deterministic.
    keys: Vec<u64>,
}

impl CrowdOrder {
    /// Re-sorts for this step; afterwards `nearest()` lists indices nearest `centre` first.
    #[inline]
    pub fn update(&mut self, centre: Vec2, bystanders: &[Vec2]) {
        if self.keys.len() != bystanders.len() {
            self.keys = (0..bystanders.len() as u64).collect();
        }
        for key in &mut self.keys {
            let i = (*key & 0xffff_ffff) as usize;
            *key = ((bystanders[i] - centre).norm_squared().to_bits() as u64) << 32 | i as u64;
        }
        for i in 1..self.keys.len() {
            let mut j = i;
            while j > 0 && self.keys[j - 1] > self.keys[j] {
                self.keys.swap(j - 1, j);
                j -= 1;
            }
        }
    }

    pub fn nearest(&self) -> impl Iterator<Item = usize> + '_ {
        self.keys.iter().map(|&key| (key & 0xffff_ffff) as usize)
    }
}

/// Everything an observation is built from, borrowed from the world.
pub struct ObservationInputs<'a> {
    pub vip_pos: Vec2,
    pub vip_vel: Vec2,
    pub vip_goal: Vec2,
    pub guard_pos: &'a [Vec2],
    pub guard_vel: &'a [Vec2],
    /// Whether a bodyguard sees the others' positions (`[scenario.observation] teammates`).
    pub teammates: bool,
    /// `guards × dim_c`.
    pub utterances: &'a [f32],
    pub dim_c: usize,
    /// The observed bystanders, nearest first, as `[x, y, vx, vy]` in the world frame (each
    /// bodyguard subtracts its own position; `World` gathers them once for the team, or once
    /// per bodyguard with `nearest_to = "bodyguard"`).
    pub crowd: &'a [[f32; 4]],
    /// Per observed bystander `[threat level, blocked]`, when the scenario observes them; else empty.
    pub crowd_threat: &'a [[f32; 2]],
    /// Per observed bystander its `closing_speed`, when the scenario observes them; else empty.
    pub crowd_closing: &'a [f32],
}

/// How fast a bystander at `b` moving at `b_vel` closes on the VIP at `vip` moving at
/// `vip_vel`: the rate its distance shrinks (0 where they touch centres).
#[inline]
pub fn closing_speed(b: Vec2, b_vel: Vec2, vip: Vec2, vip_vel: Vec2) -> f32 {
    let (offset, relative) = (b - vip, b_vel - vip_vel);
    let distance = offset.norm();
    if distance > 0.0 {
        -offset.dot(&relative) / distance
    } else {
        0.0
    }
}

/// Fills `crowd` with the first `k` bystanders of `order`, as `ObservationInputs::crowd`.
#[inline]
pub fn crowd_block(order: &CrowdOrder, pos: &[Vec2], vel: &[Vec2], k: usize, crowd: &mut Vec<[f32; 4]>) {
    // Sized first, then filled: `extend` from this iterator would check the capacity per push.
    crowd.resize(k.min(order.keys.len()), [0.0; 4]);
    for (slot, b) in crowd.iter_mut().zip(order.nearest()) {
        *slot = [pos[b].x, pos[b].y, vel[b].x, vel[b].y];
    }
}

/// Writes bodyguard `me`'s observation into `out` (exactly `obs_dim` long).
///
/// Sections are filled through fixed-width chunks (`as_chunks_mut`) and the other bodyguards
/// as the two runs before and after `me`: a runtime chunk width costs an integer division per
/// section, and this runs three times per step.
#[inline]
pub fn observe(inputs: &ObservationInputs, me: usize, out: &mut [f32]) {
    let own = inputs.guard_pos[me];
    let (v, vip, goal, vip_vel) = (inputs.guard_vel[me], inputs.vip_pos, inputs.vip_goal, inputs.vip_vel);
    let (head, rest) = out.split_at_mut(8);
    head.copy_from_slice(&[
        v.x,
        v.y,
        own.x - vip.x,
        own.y - vip.y,
        vip_vel.x,
        vip_vel.y,
        goal.x - vip.x,
        goal.y - vip.y,
    ]);

    let others = inputs.guard_pos.len() - 1;
    let (teammates, rest) = rest.split_at_mut(2 * others);
    let (before, after) = (&inputs.guard_pos[..me], &inputs.guard_pos[me + 1..]);
    if inputs.teammates {
        for (slot, p) in teammates.as_chunks_mut::<2>().0.iter_mut().zip(before.iter().chain(after)) {
            *slot = [p.x - own.x, p.y - own.y];
        }
    } else {
        teammates.fill(0.0);
    }

    let (crowd, rest) = rest.split_at_mut(4 * inputs.crowd.len());
    // One SIMD subtraction per bystander (LLVM split the plain loop into halves).
    let shift = wide::f32x4::from([own.x, own.y, 0.0, 0.0]);
    for (slot, b) in crowd.as_chunks_mut::<4>().0.iter_mut().zip(inputs.crowd) {
        *slot = (wide::f32x4::from(*b) - shift).to_array();
    }

    let dim_c = inputs.dim_c;
    let (said, rest) = rest.split_at_mut(dim_c * others);
    let (threat, closing) = rest.split_at_mut(2 * inputs.crowd_threat.len());
    let (said_before, said_after) = said.split_at_mut(dim_c * me);
    said_before.copy_from_slice(&inputs.utterances[..dim_c * me]);
    said_after.copy_from_slice(&inputs.utterances[dim_c * (me + 1)..]);
    for (slot, t) in threat.as_chunks_mut::<2>().0.iter_mut().zip(inputs.crowd_threat) {
        *slot = *t;
    }
    debug_assert_eq!(closing.len(), inputs.crowd_closing.len(), "observation layout and obs_dim disagree");
    closing.copy_from_slice(inputs.crowd_closing);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crowd_order_is_nearest_first_with_ties_in_index_order() {
        let mut order = CrowdOrder::default();
        let crowd = [Vec2::new(0.1, 0.0), Vec2::new(0.0, 0.1), Vec2::new(0.05, 0.0)];
        order.update(Vec2::zeros(), &crowd);
        assert_eq!(order.nearest().collect::<Vec<_>>(), [2, 0, 1]);
        // Whatever order it starts from, the result is the same.
        let moved = [Vec2::new(0.9, 0.0), Vec2::new(0.0, 0.1), Vec2::new(0.0, -0.1)];
        order.update(Vec2::zeros(), &moved);
        assert_eq!(order.nearest().collect::<Vec<_>>(), [1, 2, 0]);
        let mut fresh = CrowdOrder::default();
        fresh.update(Vec2::zeros(), &moved);
        assert_eq!(fresh.nearest().collect::<Vec<_>>(), [1, 2, 0]);
    }

    #[test]
    fn layout_matches_the_documented_table() {
        let guard_pos = [Vec2::new(0.2, 0.0), Vec2::new(-0.1, 0.1), Vec2::new(0.0, -0.2)];
        let guard_vel = [Vec2::new(0.5, 0.6), Vec2::zeros(), Vec2::zeros()];
        let bystander_pos = [Vec2::new(0.9, 0.9), Vec2::new(0.3, 0.0)];
        let bystander_vel = [Vec2::new(0.1, 0.1), Vec2::new(-0.2, 0.0)];
        let utterances = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let mut order = CrowdOrder::default();
        order.update(Vec2::zeros(), &bystander_pos);
        let mut crowd = Vec::new();
        crowd_block(&order, &bystander_pos, &bystander_vel, 2, &mut crowd);
        let inputs = ObservationInputs {
            vip_pos: Vec2::zeros(),
            vip_vel: Vec2::new(0.3, 0.0),
            vip_goal: Vec2::new(0.9, -0.5),
            guard_pos: &guard_pos,
            guard_vel: &guard_vel,
            teammates: true,
            utterances: &utterances,
            dim_c: 4,
            crowd: &crowd,
            crowd_threat: &[],
            crowd_closing: &[],
        };
        let dim = obs_dim(3, 2, 4);
        assert_eq!(dim, 8 + 4 + 8 + 8);
        let mut out = vec![f32::NAN; dim];
        observe(&inputs, 0, &mut out);
        let want = [
            0.5,
            0.6, // own velocity
            0.2,
            0.0, // own − VIP
            0.3,
            0.0, // VIP velocity
            0.9,
            -0.5, // goal − VIP
            -0.3,
            0.1,
            0.0 - 0.2,
            -0.2, // other bodyguards − own
            0.3 - 0.2,
            0.0,
            -0.2,
            0.0, // nearest bystander: position − own, velocity
            0.9 - 0.2,
            0.9,
            0.1,
            0.1, // next nearest
            0.0,
            1.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            1.0, // utterances of bodyguards 1 and 2
        ];
        for (i, (got, want)) in out.iter().zip(want).enumerate() {
            assert!((got - want).abs() < 1e-6, "index {i}: got {got}, want {want}");
        }

        // Blind to the teammates: their four slots read 0, and nothing else moves.
        let mut blind = vec![f32::NAN; dim];
        observe(&ObservationInputs { teammates: false, ..inputs }, 0, &mut blind);
        for (i, (got, seen)) in blind.iter().zip(&out).enumerate() {
            let want = if (8..12).contains(&i) { 0.0 } else { *seen };
            assert_eq!(*got, want, "index {i}");
        }
    }

    #[test]
    fn paper_scale_observation_is_60_long() {
        assert_eq!(obs_dim(3, 10, 4), 60);
    }
}
