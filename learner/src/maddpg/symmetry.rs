//! The square's eight symmetries (quarter turns and reflections), acting on what the cloning
//! term compares: a bodyguard's observation and a demonstrated action. `shield` decides from
//! relative geometry only (no walls, no stores), so turning or mirroring a whole scene turns
//! or mirrors its action the same way; and because the movement choices are ±x and ±y, each
//! of these eight maps a soft one-hot action to another one exactly. A demonstration seen
//! under all eight is eight demonstrations (`[maddpg] cloning_symmetries`).
//!
//! Every 2-vector of the observation (SPEC §3.3: velocities, positions and the goal, all
//! relative) maps by the same signed permutation; the utterances and threat features are
//! scalars that no symmetry changes.

use crate::replay::Batch;
use proto::config::{Scenario, MOVE_CHOICES};
use tch::{Device, Kind, Tensor};

/// How many symmetries the square has.
const ORDER: usize = 8;

/// The symmetries as right-multiplied matrices: `obs · O_k`, `act · A_k`.
#[derive(Debug)]
pub(crate) struct Symmetries {
    obs: Vec<Tensor>,
    act: Vec<Tensor>,
}

/// Symmetry `k` on a 2-vector: a quarter-turn count (`k mod 4`), then a mirror in x if `k ≥ 4`.
fn map_vector(k: usize, [x, y]: [f32; 2]) -> [f32; 2] {
    let turned = (0..k % 4).fold([x, y], |[x, y], _| [-y, x]);
    if k >= 4 {
        [-turned[0], turned[1]]
    } else {
        turned
    }
}

/// `[n, n]` with `m[row, col]`, so that `v · m` maps each row vector `v`.
fn matrix(n: usize, entries: impl Iterator<Item = (usize, usize, f32)>, device: Device) -> Tensor {
    let mut m = vec![0f32; n * n];
    for (row, col, value) in entries {
        m[row * n + col] = value;
    }
    Tensor::from_slice(&m).view([n as i64, n as i64]).to_device(device)
}

impl Symmetries {
    pub(crate) fn new(scenario: &Scenario, device: Device) -> Symmetries {
        let (obs_dim, act_dim) = (scenario.obs_dim(), scenario.act_dim());
        let others = scenario.bodyguards.saturating_sub(1);
        // Own velocity, own − VIP, VIP velocity, goal − VIP, the others, then each bystander's
        // position and velocity: every one a 2-vector, ahead of the scalars.
        let pairs = 4 + others + 2 * scenario.observation.nearest_bystanders;
        // Where each unit direction of the movement lives: +x, −x, +y, −y.
        let slot = |[x, y]: [f32; 2]| match (x.round() as i32, y.round() as i32) {
            (1, 0) => 1,
            (-1, 0) => 2,
            (0, 1) => 3,
            _ => 4,
        };
        let units = [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]];
        let (mut obs, mut act) = (Vec::new(), Vec::new());
        for k in 0..ORDER {
            let (ex, ey) = (map_vector(k, [1.0, 0.0]), map_vector(k, [0.0, 1.0]));
            let vector_part = (0..pairs).flat_map(|p| {
                let (x, y) = (2 * p, 2 * p + 1);
                // Row x carries the input's x into the output as ex; row y as ey.
                [(x, x, ex[0]), (x, y, ex[1]), (y, x, ey[0]), (y, y, ey[1])]
            });
            let scalars = (2 * pairs..obs_dim).map(|i| (i, i, 1.0));
            obs.push(matrix(obs_dim, vector_part.chain(scalars), device));
            let moves = units.iter().enumerate().map(|(u, &v)| (u + 1, slot(map_vector(k, v)), 1.0));
            let kept = std::iter::once(0).chain(MOVE_CHOICES..act_dim).map(|i| (i, i, 1.0));
            act.push(matrix(act_dim, moves.chain(kept), device));
        }
        Symmetries { obs, act }
    }

    /// `demo`'s observations and actions, sample `s` under symmetry `s mod 8` (samples are
    /// drawn at random, so which sample gets which symmetry is immaterial).
    pub(crate) fn spread(&self, demo: &Batch) -> (Tensor, Tensor) {
        let b = demo.obs.size()[0];
        let k = Tensor::arange(b, (Kind::Int64, demo.obs.device())).remainder(ORDER as i64);
        let mut obs = demo.obs.zeros_like();
        let mut act = demo.act.zeros_like();
        for (s, (o, a)) in self.obs.iter().zip(&self.act).enumerate() {
            let mine = k.eq(s as i64).unsqueeze(-1).unsqueeze(-1).to_kind(Kind::Float);
            obs += demo.obs.matmul(o) * &mine;
            act += demo.act.matmul(a) * &mine;
        }
        (obs, act)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use actor::policy::shield::{Plan, Scene, Tuning};
    use actor::policy::PolicySpec;
    use actor::vec_env::VecEnv;
    use actor::world::Vec2;
    use proto::config::Config;
    use std::sync::Arc;

    fn map(k: usize, v: Vec2) -> Vec2 {
        let [x, y] = map_vector(k, [v.x, v.y]);
        Vec2::new(x, y)
    }

    #[test]
    fn the_eight_symmetries_are_distinct_and_keep_lengths() {
        let v = [0.3, -0.7];
        let images: Vec<[f32; 2]> = (0..ORDER).map(|k| map_vector(k, v)).collect();
        for (i, a) in images.iter().enumerate() {
            assert!((a[0].hypot(a[1]) - v[0].hypot(v[1])).abs() < 1e-6);
            assert!(images[i + 1..].iter().all(|b| a != b), "{images:?}");
        }
    }

    /// The premise: `shield` on a scene turned or mirrored as a whole makes the forces of the
    /// original scene, turned or mirrored. Checked on the scenes of a real rollout.
    #[test]
    fn shield_turns_with_its_scene() {
        let config = Config::parse("").unwrap();
        let s = &config.scenario;
        let mut envs = VecEnv::new(Arc::new(s.clone()), 4, 11, true);
        let mut shield = PolicySpec::Shield.build(&config, 11).unwrap();
        let mut actions = vec![0f32; envs.act_dim() * s.bodyguards * 4];
        let (mut plan, mut turned_plan, tuning) = (Plan::default(), Plan::default(), Tuning::default());
        let mut worst = 0f32;
        for _ in 0..20 {
            for world in envs.worlds() {
                let scene = Scene::of(world);
                plan.make(&scene, s, &tuning);
                for k in 1..ORDER {
                    let all = |v: &[Vec2]| v.iter().map(|&p| map(k, p)).collect::<Vec<_>>();
                    let (b, bv, g, gv) = (
                        all(scene.bystanders),
                        all(scene.bystander_velocities),
                        all(scene.guards),
                        all(scene.guard_velocities),
                    );
                    let turned = Scene {
                        vip: map(k, scene.vip),
                        vip_velocity: map(k, scene.vip_velocity),
                        vip_goal: map(k, scene.vip_goal),
                        bystanders: &b,
                        bystander_velocities: &bv,
                        guards: &g,
                        guard_velocities: &gv,
                    };
                    turned_plan.make(&turned, s, &tuning);
                    for (f, t) in plan.forces.iter().zip(&turned_plan.forces) {
                        worst = worst.max((map(k, *f) - t).norm() / f.norm().max(1.0));
                    }
                }
            }
            shield.act(&envs, &mut actions);
            envs.step(&actions);
        }
        assert!(worst < 1e-3, "largest relative force difference {worst}");
    }

    /// The matrices do on observations and actions what `map_vector` does on vectors: the
    /// force an action makes, `(a1 − a2, a3 − a4)`, turns as a vector, and so do the
    /// observation's 2-vectors; stay, utterances and the scalars are left alone.
    #[test]
    fn observations_and_actions_turn_as_vectors() {
        let config = Config::parse("").unwrap();
        let s = &config.scenario;
        let sym = Symmetries::new(s, Device::Cpu);
        let envs = VecEnv::new(Arc::new(s.clone()), 1, 7, true);
        let mut shield = PolicySpec::Shield.build(&config, 7).unwrap();
        let mut actions = vec![0f32; envs.act_dim() * s.bodyguards];
        shield.act(&envs, &mut actions);
        let (a_n, o_n, guards) = (s.act_dim() as i64, s.obs_dim() as i64, s.bodyguards as i64);
        let one = |v: &[f32], n| Tensor::from_slice(v).view([1, guards, n]).repeat([8, 1, 1]);
        let (obs, act) = (one(&envs.observations()[..(o_n * guards) as usize], o_n), one(&actions, a_n));
        let zeros = |shape: &[i64]| Tensor::zeros(shape, tch::kind::FLOAT_CPU);
        let batch = Batch {
            next_obs: obs.copy(),
            obs,
            act,
            rew: zeros(&[8, guards]),
            done: zeros(&[8]),
            ahead: None,
        };
        let (obs, act) = sym.spread(&batch);
        let at = |t: &Tensor, k: usize, g: i64, i: i64| t.double_value(&[k as i64, g, i]) as f32;
        let close = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).abs() < 1e-6 && (a[1] - b[1]).abs() < 1e-6;
        for k in 0..ORDER {
            for g in 0..guards {
                let force =
                    |t: &Tensor, k| [at(t, k, g, 1) - at(t, k, g, 2), at(t, k, g, 3) - at(t, k, g, 4)];
                assert!(close(map_vector(k, force(&batch.act, 0)), force(&act, k)), "symmetry {k}");
                for pair in [0, 1, 2, 3, 4 + s.bodyguards as i64 - 1 + 19] {
                    let v = |t: &Tensor, k| [at(t, k, g, 2 * pair), at(t, k, g, 2 * pair + 1)];
                    assert!(close(map_vector(k, v(&batch.obs, 0)), v(&obs, k)), "symmetry {k}, pair {pair}");
                }
                assert_eq!(at(&act, k, g, 0), at(&batch.act, 0, g, 0));
                assert_eq!(at(&obs, k, g, o_n - 1), at(&batch.obs, 0, g, o_n - 1));
            }
        }
    }
}
