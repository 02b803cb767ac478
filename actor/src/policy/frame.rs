//! The square's eight symmetries (quarter turns and mirrors) acting on a bodyguard's
//! observation and action, and the goal frame built from them (`[policy] goal_frame`).
//!
//! Every 2-vector of the observation (SPEC §3.3: velocities, positions, the goal, and
//! `shield_advice`, all relative) maps by the same signed permutation of its two coordinates;
//! utterances, threat features and closing speeds are scalars no symmetry changes. Because
//! the movement choices are `(stay, +x, −x, +y, −y)`, each symmetry maps a soft one-hot
//! movement onto another one exactly, by permuting its last four entries.
//!
//! The goal frame: a policy that reads the scene turned or mirrored by the symmetry that puts
//! the VIP's goal direction between 0° and 45°, and whose movement is turned back. It is the
//! VIP's frame snapped to the symmetries that keep the action space, so one network serves
//! every orientation of the scene: what it learns walking east it knows walking north.
//!
//! The mirrors are not quite symmetries of this world (the crowd keeps right,
//! `world::steering`), and the octant's edges include the axes, along which 52 of the mall's
//! 132 store-to-store walks run, so such a walk's frame flips between two mirror images as it
//! wobbles. A frame of the four turns alone (the sector `x ≥ |y|`, edged by the diagonals)
//! avoids both, and measured no better: it kept the ring less well (docs/results/notes.md,
//! hypothesis 35). Both implementations of an actor (`mlp` here, the learner's stacked one)
//! take their tables from `GoalFrame`.

use crate::world::observe::GOAL_MINUS_VIP;
use proto::config::{Scenario, MOVE_CHOICES};

/// How many symmetries the square has: four quarter turns, then each turn mirrored.
pub const ORDER: usize = 8;

/// Symmetry `k` on a 2-vector: `k mod 4` quarter turns, then a mirror in x if `k ≥ 4`.
pub fn map_vector(k: usize, [x, y]: [f32; 2]) -> [f32; 2] {
    let turned = (0..k % 4).fold([x, y], |[x, y], _| [-y, x]);
    if k >= 4 {
        [-turned[0], turned[1]]
    } else {
        turned
    }
}

/// Where symmetry `k` sends each movement choice: `moves[c]` is the choice that `c`'s
/// direction becomes (stay stays).
pub fn movement_map(k: usize) -> [usize; MOVE_CHOICES] {
    let slot = |[x, y]: [f32; 2]| match (x.round() as i32, y.round() as i32) {
        (1, 0) => 1,
        (-1, 0) => 2,
        (0, 1) => 3,
        _ => 4,
    };
    let units = [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]];
    let mut moves = [0; MOVE_CHOICES];
    for (u, &v) in units.iter().enumerate() {
        moves[u + 1] = slot(map_vector(k, v));
    }
    moves
}

/// Where each 2-vector of `scenario`'s observation starts: own velocity, own − VIP, VIP
/// velocity, goal − VIP, the other bodyguards, each bystander's position and velocity, and the
/// advice when observed.
pub fn vector_columns(scenario: &Scenario) -> Vec<usize> {
    let others = scenario.bodyguards.saturating_sub(1);
    let leading = 4 + others + 2 * scenario.observation.nearest_bystanders;
    (0..leading).map(|p| 2 * p).chain(scenario.shield_advice_offset()).collect()
}

/// The symmetry that puts `goal` in the octant `x ≥ y ≥ 0`: the first in `0..ORDER` that does
/// (every vector's orbit meets that octant; on its edges two symmetries do, and the first is
/// taken; a NaN goal gets 0). The images are exact (signed permutations), so the learner's
/// tensor version agrees.
pub fn goal_symmetry(goal: [f32; 2]) -> usize {
    (0..ORDER)
        .find(|&k| {
            let [x, y] = map_vector(k, goal);
            x >= y && y >= 0.0
        })
        .unwrap_or(0)
}

/// The tables of the goal frame for one scenario: per symmetry, each observation column's
/// source and sign, and each movement choice's image.
#[derive(Debug, Clone)]
pub struct GoalFrame {
    /// `turned[j] = sign[k][j] · obs[source[k][j]]`.
    pub source: Vec<Vec<usize>>,
    pub sign: Vec<Vec<f32>>,
    /// `world_logits[c] = turned_logits[moves[k][c]]` over the movement; utterances as they are.
    pub moves: Vec<[usize; MOVE_CHOICES]>,
    obs_dim: usize,
}

impl GoalFrame {
    pub fn new(scenario: &Scenario) -> GoalFrame {
        let obs_dim = scenario.obs_dim();
        let columns = vector_columns(scenario);
        let (mut source, mut sign) = (Vec::new(), Vec::new());
        for k in 0..ORDER {
            let (mut from, mut by): (Vec<usize>, Vec<f32>) = ((0..obs_dim).collect(), vec![1.0; obs_dim]);
            // Output x is ex·(input x) + ey·(input y) with one of the two zero: read off where
            // the unit vectors go.
            let (ex, ey) = (map_vector(k, [1.0, 0.0]), map_vector(k, [0.0, 1.0]));
            for &c in &columns {
                for out in 0..2 {
                    let (from_x, coefficient) =
                        if ex[out] != 0.0 { (true, ex[out]) } else { (false, ey[out]) };
                    from[c + out] = if from_x { c } else { c + 1 };
                    by[c + out] = coefficient;
                }
            }
            source.push(from);
            sign.push(by);
        }
        GoalFrame { source, sign, moves: (0..ORDER).map(movement_map).collect(), obs_dim }
    }

    /// The goal-frame symmetry of one bodyguard's observation.
    pub fn symmetry_of(&self, obs: &[f32]) -> usize {
        goal_symmetry([obs[GOAL_MINUS_VIP], obs[GOAL_MINUS_VIP + 1]])
    }

    /// `obs` under symmetry `k`, into `out`.
    pub fn turn(&self, k: usize, obs: &[f32], out: &mut [f32]) {
        debug_assert_eq!(obs.len(), self.obs_dim);
        for ((o, &from), &by) in out.iter_mut().zip(&self.source[k]).zip(&self.sign[k]) {
            *o = by * obs[from];
        }
    }

    /// Logits chosen in the frame of symmetry `k`, back in the world's, in place: the world's
    /// choice `c` is the frame's choice `moves[k][c]` (its direction turned by `k`).
    pub fn turn_back_logits(&self, k: usize, logits: &mut [f32]) {
        let mut turned = [0.0; MOVE_CHOICES];
        turned.copy_from_slice(&logits[..MOVE_CHOICES]);
        for (world, &from) in logits.iter_mut().zip(&self.moves[k]) {
            *world = turned[from];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::config::Config;

    #[test]
    fn the_goal_symmetry_puts_every_direction_in_the_first_octant() {
        for i in 0..360 {
            let angle = (i as f32).to_radians();
            let goal = [0.7 * angle.cos(), 0.7 * angle.sin()];
            let [x, y] = map_vector(goal_symmetry(goal), goal);
            assert!(x >= y && y >= 0.0, "{i}°: {x}, {y}");
        }
        // On an edge the first symmetry is taken, on either side of the zero.
        for zero in [0.0, -0.0] {
            assert_eq!(goal_symmetry([0.6, zero]), 0);
            assert_eq!(goal_symmetry([zero, 0.6]), 3);
        }
        assert_eq!(goal_symmetry([0.0, 0.0]), 0);
        assert_eq!(goal_symmetry([f32::NAN, 0.0]), 0);
    }

    #[test]
    fn every_symmetry_maps_movements_and_vectors_alike() {
        // A movement choice's direction under k is the direction of the choice it maps to.
        let direction = [[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]];
        for k in 0..ORDER {
            for (c, &to) in movement_map(k).iter().enumerate() {
                assert_eq!(map_vector(k, direction[c]), direction[to], "symmetry {k}, choice {c}");
            }
        }
    }

    #[test]
    fn turning_an_observation_turns_each_vector_and_keeps_the_scalars() {
        let config =
            Config::parse("[scenario.observation]\nshield_advice = true\nthreat_features = true\n").unwrap();
        let frame = GoalFrame::new(&config.scenario);
        let dim = config.scenario.obs_dim();
        let obs: Vec<f32> = (0..dim).map(|i| i as f32 + 1.0).collect();
        let columns = vector_columns(&config.scenario);
        assert_eq!(columns.last(), config.scenario.shield_advice_offset().as_ref());
        let mut out = vec![0.0; dim];
        for k in 0..ORDER {
            frame.turn(k, &obs, &mut out);
            for j in 0..dim {
                match columns.iter().find(|&&c| j == c || j == c + 1) {
                    Some(&c) => {
                        let want = map_vector(k, [obs[c], obs[c + 1]])[j - c];
                        assert_eq!(out[j], want, "symmetry {k}, column {j}");
                    }
                    None => assert_eq!(out[j], obs[j], "symmetry {k}: scalar column {j} moved"),
                }
            }
        }
    }

    #[test]
    fn turned_scenes_share_one_goal_frame() {
        // The turned observation of a scene and of any symmetric copy of it are the same.
        let config = Config::parse("[scenario.observation]\nshield_advice = true\n").unwrap();
        let frame = GoalFrame::new(&config.scenario);
        let dim = config.scenario.obs_dim();
        let obs: Vec<f32> = (0..dim).map(|i| ((i * 37 % 11) as f32 - 5.0) / 7.0).collect();
        let (mut copy, mut a, mut b) = (vec![0.0; dim], vec![0.0; dim], vec![0.0; dim]);
        frame.turn(frame.symmetry_of(&obs), &obs, &mut a);
        for k in 0..ORDER {
            frame.turn(k, &obs, &mut copy);
            frame.turn(frame.symmetry_of(&copy), &copy, &mut b);
            assert_eq!(a, b, "copy under symmetry {k}");
        }
    }
}
