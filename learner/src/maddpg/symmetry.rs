//! The square's eight symmetries (quarter turns and reflections) as tensors, for two uses:
//!
//! - the cloning term's spread (`[maddpg] cloning_symmetries`): `shield` decides from relative
//!   geometry only (no walls, no stores), so turning or mirroring a whole scene turns or
//!   mirrors its action the same way, and a demonstration seen under all eight is eight
//!   demonstrations;
//! - the goal frame (`[policy] goal_frame`): the actors read each observation turned by the
//!   symmetry of its goal direction, and their movement logits are turned back.
//!
//! Every 2-vector of the observation maps by the same signed permutation, and each symmetry
//! maps a soft one-hot movement onto another exactly. The tables are `actor::policy::frame`'s,
//! which the actors' own `mlp` uses, so the learner's actors and the actors' agree.

use crate::replay::Batch;
use actor::policy::frame::{GoalFrame, ORDER};
use actor::world::observe::GOAL_MINUS_VIP;
use proto::config::{Scenario, MOVE_CHOICES};
use tch::{Device, Kind, Tensor};

/// The symmetries as right-multiplied matrices: `obs · O_k`, `act · A_k`.
#[derive(Debug)]
pub(crate) struct Symmetries {
    obs: Vec<Tensor>,
    act: Vec<Tensor>,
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
        let frame = GoalFrame::new(scenario);
        let (mut obs, mut act) = (Vec::new(), Vec::new());
        for k in 0..ORDER {
            // Turned column j is sign · column source: row source of O_k carries it there.
            let columns =
                frame.source[k].iter().zip(&frame.sign[k]).enumerate().map(|(j, (&r, &v))| (r, j, v));
            obs.push(matrix(obs_dim, columns, device));
            // A demonstrated choice c becomes the choice its direction turns to.
            let moves = (0..MOVE_CHOICES).map(|c| (c, frame.moves[k][c], 1.0));
            let kept = (MOVE_CHOICES..act_dim).map(|i| (i, i, 1.0));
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

/// The goal frame on the stacked actors' layout, `[S·A, dim, B/S]`: per sample, the symmetry
/// of its goal direction, the observation turned by it, and logits turned back.
#[derive(Debug)]
pub(crate) struct TurnedFrame {
    /// `[ORDER, obs_dim]`: turned column j is `sign · column source`.
    source: Tensor,
    sign: Tensor,
    /// `[ORDER, act_dim]`: the world's choice c is the turned frame's choice `moves[k][c]`
    /// (utterances map to themselves), and `back` is its inverse.
    moves: Tensor,
    back: Tensor,
}

impl TurnedFrame {
    pub(crate) fn new(scenario: &Scenario, device: Device) -> TurnedFrame {
        let frame = GoalFrame::new(scenario);
        let act_dim = scenario.act_dim();
        let table = |rows: Vec<Vec<i64>>| {
            let width = rows[0].len() as i64;
            Tensor::from_slice(&rows.concat()).view([ORDER as i64, width]).to_device(device)
        };
        let source = table(frame.source.iter().map(|r| r.iter().map(|&c| c as i64).collect()).collect());
        let sign = Tensor::from_slice(&frame.sign.concat()).view([ORDER as i64, -1]).to_device(device);
        let choices: Vec<Vec<usize>> = (0..ORDER)
            .map(|k| (0..act_dim).map(|c| if c < MOVE_CHOICES { frame.moves[k][c] } else { c }).collect())
            .collect();
        let moves = table(choices.iter().map(|row| row.iter().map(|&c| c as i64).collect()).collect());
        let inverse = |row: &Vec<usize>| {
            let mut back = vec![0i64; act_dim];
            for (c, &to) in row.iter().enumerate() {
                back[to] = c as i64;
            }
            back
        };
        let back = table(choices.iter().map(inverse).collect());
        TurnedFrame { source, sign, moves, back }
    }

    /// `table`'s row `k[n, m]` for each column `m` of entry `n`: `[N, width, M]`.
    fn per_column(table: &Tensor, k: &Tensor) -> Tensor {
        let (n, m) = (k.size()[0], k.size()[1]);
        table.index_select(0, &k.reshape([-1])).view([n, m, -1]).permute([0, 2, 1])
    }

    /// Each column's symmetry, `[N, M]`: the first that puts its goal direction in the octant
    /// `x ≥ y ≥ 0`, on exactly the values `GoalFrame::symmetry_of` compares.
    pub(crate) fn symmetry(&self, obs: &Tensor) -> Tensor {
        let goal = obs.narrow(1, GOAL_MINUS_VIP as i64, 2);
        let mut chosen = Tensor::zeros([obs.size()[0], obs.size()[2]], (Kind::Int64, obs.device()));
        for k in (0..ORDER as i64).rev() {
            let index = self.source.get(k).narrow(0, GOAL_MINUS_VIP as i64, 2) - GOAL_MINUS_VIP as i64;
            let image = goal.index_select(1, &index)
                * self.sign.get(k).narrow(0, GOAL_MINUS_VIP as i64, 2).view([1, 2, 1]);
            let (x, y) = (image.select(1, 0), image.select(1, 1));
            let inside = x.ge_tensor(&y).logical_and(&y.ge(0.0));
            chosen = chosen.where_self(&inside.logical_not(), &chosen.full_like(k));
        }
        chosen
    }

    /// `obs` (`[N, obs_dim, M]`) with each column turned by its symmetry `k` (`[N, M]`).
    pub(crate) fn turn(&self, k: &Tensor, obs: &Tensor) -> Tensor {
        obs.gather(1, &Self::per_column(&self.source, k), false) * Self::per_column(&self.sign, k)
    }

    /// Logits the actors chose in the turned frame (`[N, act_dim, M]`), in the world's.
    pub(crate) fn logits_to_world(&self, k: &Tensor, logits: &Tensor) -> Tensor {
        logits.gather(1, &Self::per_column(&self.moves, k), false)
    }

    /// The gradient of the world's logits as the gradient of the turned ones.
    pub(crate) fn gradient_to_frame(&self, k: &Tensor, d_logits: &Tensor) -> Tensor {
        d_logits.gather(1, &Self::per_column(&self.back, k), false)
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

    use actor::policy::frame::map_vector;

    fn map(k: usize, v: Vec2) -> Vec2 {
        let [x, y] = map_vector(k, [v.x, v.y]);
        Vec2::new(x, y)
    }

    /// The tensor frame chooses the actor crate's symmetry, on the cases where a choice could go
    /// either way: axes, diagonals, zero and negative zero, NaN, and a few ordinary directions.
    #[test]
    fn the_tensor_frame_turns_as_the_actor_crates_frame_does() {
        use actor::policy::frame::goal_symmetry;
        let s = Config::parse("").unwrap().scenario;
        let frame = TurnedFrame::new(&s, Device::Cpu);
        let goals: Vec<[f32; 2]> = [0.0f32, -0.0, 0.3, -0.3, 1e-7, -1e-7]
            .iter()
            .flat_map(|&x| [0.0f32, -0.0, 0.3, -0.3, 1e-7, -1e-7, 0.7].map(|y| [x, y]))
            .chain([[0.5, 0.2], [-0.2, 0.9], [0.1, -0.8], [f32::NAN, 0.3], [0.3, 0.3], [-0.3, 0.3]])
            .collect();
        let dim = s.obs_dim();
        let mut obs = vec![0f32; goals.len() * dim];
        for (row, goal) in obs.chunks_exact_mut(dim).zip(&goals) {
            row[GOAL_MINUS_VIP..GOAL_MINUS_VIP + 2].copy_from_slice(goal);
        }
        // `[1, obs_dim, N]`: one stack entry, a column per goal.
        let obs =
            Tensor::from_slice(&obs).view([goals.len() as i64, dim as i64]).transpose(0, 1).unsqueeze(0);
        let turns = Vec::<i64>::try_from(frame.symmetry(&obs).view(-1)).unwrap();
        for (goal, turn) in goals.iter().zip(turns) {
            assert_eq!(turn as usize, goal_symmetry(*goal), "goal {goal:?}");
        }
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
