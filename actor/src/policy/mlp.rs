//! The learned policy in plain Rust (nalgebra, no libtorch): every bodyguard's MLP applied to
//! all envs at once as one matrix product per layer, then Gumbel-softmax exploration or the
//! noiseless softmax of evaluation, separately over movement and utterance (SPEC §3.4). A
//! residual policy (`[policy] residual`) then adds the observation's `shield_advice` to the
//! movement. With `[policy] goal_frame` each network reads its observation in the goal frame
//! (`frame`) and its movement logits are turned back to the world's.

use super::frame::GoalFrame;
use super::scripted::write_movement;
use super::{gumbel, softmax_in_place, Policy};
use crate::rng::Rng;
use crate::vec_env::VecEnv;
use anyhow::Context as _;
use nalgebra::{DMatrix, DVector};
use proto::config::{Config, PolicyShape, Scenario, MOVE_CHOICES};
use proto::wire::PolicyWeights;
use std::path::Path;

/// How actions are drawn from the logits.
pub enum Exploration {
    /// `softmax(logits)`: evaluation.
    Greedy,
    /// `softmax(logits + scale · Gumbel noise)`: training rollouts (`[actor]
    /// exploration_noise` is the scale; 1 is Gumbel-softmax at temperature 1).
    Gumbel { rng: Rng, scale: f32 },
}

struct Dense {
    /// `outputs × inputs`.
    weight: DMatrix<f32>,
    bias: DVector<f32>,
}

pub struct MlpPolicy {
    agents: Vec<Vec<Dense>>,
    version: u64,
    exploration: Exploration,
    obs_dim: usize,
    act_dim: usize,
    /// With `[policy] residual`: where the observation holds the advice the movement adds to.
    advice_at: Option<usize>,
    /// With `[policy] goal_frame`.
    frame: Option<GoalFrame>,
    /// With it, the turn of each env's observation for the agent in hand.
    turns: Vec<usize>,
    /// Per layer, the activations of one agent over all envs (`width × envs`), reused.
    activations: Vec<DMatrix<f32>>,
    logits: Vec<f32>,
}

impl MlpPolicy {
    /// A policy from exported weights, which must fit `scenario`'s observation and action sizes,
    /// acting as `shape` says (residual or not).
    pub fn new(
        weights: &PolicyWeights,
        scenario: &Scenario,
        shape: &PolicyShape,
        exploration: Exploration,
    ) -> anyhow::Result<MlpPolicy> {
        let advice_at = scenario.residual_advice_at(shape.residual)?;
        let mut policy = MlpPolicy {
            agents: Vec::new(),
            version: 0,
            exploration,
            obs_dim: scenario.obs_dim(),
            act_dim: scenario.act_dim(),
            advice_at,
            frame: shape.goal_frame.then(|| GoalFrame::new(scenario)),
            turns: Vec::new(),
            activations: Vec::new(),
            logits: Vec::new(),
        };
        policy.set_weights(weights, scenario)?;
        Ok(policy)
    }

    /// Replaces the weights (a new broadcast from the learner).
    pub fn set_weights(&mut self, weights: &PolicyWeights, scenario: &Scenario) -> anyhow::Result<()> {
        let hidden: Vec<usize> = weights
            .agents
            .first()
            .map(|a| a.layers.iter().skip(1).map(|l| l.inputs as usize).collect())
            .unwrap_or_default();
        weights.validate(scenario.bodyguards, self.obs_dim, &hidden, self.act_dim)?;
        self.agents = weights
            .agents
            .iter()
            .map(|mlp| {
                mlp.layers
                    .iter()
                    .map(|l| Dense {
                        weight: DMatrix::from_row_slice(l.outputs as usize, l.inputs as usize, &l.weight),
                        bias: DVector::from_column_slice(&l.bias),
                    })
                    .collect()
            })
            .collect();
        self.version = weights.version;
        self.activations.clear();
        Ok(())
    }

    pub fn version(&self) -> u64 {
        self.version
    }

    /// Logits of every bodyguard in every env: `obs` is `envs × guards × obs_dim`, the result
    /// `envs × guards × act_dim` (held by the policy until the next call).
    pub fn forward(&mut self, obs: &[f32]) -> &[f32] {
        let guards = self.agents.len();
        let envs = obs.len() / (guards * self.obs_dim);
        if self.activations.first().is_none_or(|m| m.ncols() != envs) {
            let widths = std::iter::once(self.obs_dim).chain(self.agents[0].iter().map(|l| l.weight.nrows()));
            self.activations = widths.map(|w| DMatrix::zeros(w, envs)).collect();
        }
        self.logits.resize(envs * guards * self.act_dim, 0.0);
        self.turns.resize(envs, 0);
        for (agent, layers) in self.agents.iter().enumerate() {
            // Column e of the input is env e's observation for this agent.
            let input = &mut self.activations[0];
            for e in 0..envs {
                let at = (e * guards + agent) * self.obs_dim;
                let own = &obs[at..at + self.obs_dim];
                match &self.frame {
                    Some(frame) => {
                        self.turns[e] = frame.symmetry_of(own);
                        frame.turn(self.turns[e], own, input.column_mut(e).as_mut_slice());
                    }
                    None => input.column_mut(e).copy_from_slice(own),
                }
            }
            for (l, layer) in layers.iter().enumerate() {
                let (before, after) = self.activations.split_at_mut(l + 1);
                let (x, y) = (&before[l], &mut after[0]);
                // y = W·x + b as one GEMM onto columns preset to b, then ReLU over the whole
                // (contiguous) matrix: both loops are plain slices, which vectorise.
                let bias = layer.bias.as_slice();
                for column in y.as_mut_slice().chunks_exact_mut(bias.len()) {
                    column.copy_from_slice(bias);
                }
                y.gemm(1.0, &layer.weight, x, 1.0);
                if l + 1 < layers.len() {
                    y.as_mut_slice().iter_mut().for_each(|v| *v = v.max(0.0));
                }
            }
            let out = self.activations.last().expect("at least one layer");
            for e in 0..envs {
                let at = (e * guards + agent) * self.act_dim;
                let logits = &mut self.logits[at..at + self.act_dim];
                logits.copy_from_slice(out.column(e).as_slice());
                if let Some(frame) = &self.frame {
                    frame.turn_back_logits(self.turns[e], logits);
                }
            }
        }
        &self.logits
    }
}

impl Policy for MlpPolicy {
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]) {
        let obs = envs.observations();
        self.forward(obs);
        actions.copy_from_slice(&self.logits);
        let mut advice = [0.0; MOVE_CHOICES];
        for (a, o) in actions.chunks_exact_mut(self.act_dim).zip(obs.chunks_exact(self.obs_dim)) {
            if let Exploration::Gumbel { rng, scale } = &mut self.exploration {
                a.iter_mut().for_each(|x| *x += *scale * gumbel(rng));
            }
            let (movement, utterance) = a.split_at_mut(MOVE_CHOICES);
            softmax_in_place(movement);
            softmax_in_place(utterance);
            if let Some(at) = self.advice_at {
                write_movement(o[at], o[at + 1], &mut advice);
                movement.iter_mut().zip(&advice).for_each(|(m, a)| *m += a);
            }
        }
    }
}

/// Reads exported weights (`learner`'s `policy.bin`), checking they were trained for `config`.
pub fn load_weights(path: &Path, config: &Config) -> anyhow::Result<PolicyWeights> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read weights {}", path.display()))?;
    let weights: PolicyWeights = proto::envelope::decode(&bytes, config.fingerprint())
        .with_context(|| format!("weights {} do not fit this config", path.display()))?;
    weights
        .validate(
            config.scenario.bodyguards,
            config.scenario.obs_dim(),
            &config.policy.hidden,
            config.scenario.act_dim(),
        )
        .with_context(|| format!("weights {} have the wrong shape", path.display()))?;
    Ok(weights)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::wire::{Layer, MlpWeights};
    use rand::{Rng as _, SeedableRng};

    pub fn random_weights(agents: usize, widths: &[usize], seed: u64) -> PolicyWeights {
        let mut rng = Rng::seed_from_u64(seed);
        let mut uniform = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-0.5..0.5)).collect() };
        PolicyWeights {
            version: 1,
            agents: (0..agents)
                .map(|_| MlpWeights {
                    layers: widths
                        .windows(2)
                        .map(|w| Layer {
                            inputs: w[0] as u32,
                            outputs: w[1] as u32,
                            weight: uniform(w[0] * w[1]).into(),
                            bias: uniform(w[1]).into(),
                        })
                        .collect(),
                })
                .collect(),
        }
    }

    /// The batched forward equals a naive per-sample loop.
    #[test]
    fn batched_forward_equals_a_naive_loop() {
        let scenario = Scenario::default();
        let widths = [60, 64, 64, 9];
        let weights = random_weights(3, &widths, 5);
        let mut policy =
            MlpPolicy::new(&weights, &scenario, &PolicyShape::default(), Exploration::Greedy).unwrap();
        let mut rng = Rng::seed_from_u64(9);
        let envs = 7;
        let obs: Vec<f32> = (0..envs * 3 * 60).map(|_| rng.random_range(-1.0..1.0)).collect();
        let logits = policy.forward(&obs).to_vec();
        for e in 0..envs {
            for (a, mlp) in weights.agents.iter().enumerate() {
                let mut x: Vec<f32> = obs[(e * 3 + a) * 60..(e * 3 + a + 1) * 60].to_vec();
                for (l, layer) in mlp.layers.iter().enumerate() {
                    let mut y: Vec<f32> = (0..layer.outputs as usize)
                        .map(|o| {
                            let row =
                                &layer.weight[o * layer.inputs as usize..(o + 1) * layer.inputs as usize];
                            row.iter().zip(&x).map(|(w, v)| w * v).sum::<f32>() + layer.bias[o]
                        })
                        .collect();
                    if l + 1 < mlp.layers.len() {
                        y.iter_mut().for_each(|v| *v = v.max(0.0));
                    }
                    x = y;
                }
                let got = &logits[(e * 3 + a) * 9..(e * 3 + a + 1) * 9];
                for (g, w) in got.iter().zip(&x) {
                    assert!((g - w).abs() <= 1e-5 * w.abs().max(1.0), "env {e} agent {a}: {g} vs {w}");
                }
            }
        }
    }

    /// A residual policy whose network adds nothing (equal logits: a uniform movement, whose
    /// force is zero) moves exactly as `shield` does, over the states of real rollouts: the
    /// observation's advice is shield's movement, and the policy adds it as shield writes it.
    #[test]
    fn a_residual_policy_that_adds_nothing_is_shield() {
        use crate::policy::shield::Shield;
        use crate::rollout::Rollout;
        use crate::vec_env::VecEnv;
        let mut config = Config::default();
        config.scenario.observation.shield_advice = true;
        config.policy.residual = true;
        let s = &config.scenario;
        let (obs_dim, act_dim) = (s.obs_dim(), s.act_dim());
        let mut weights = random_weights(3, &[obs_dim, 16, act_dim], 3);
        for agent in &mut weights.agents {
            let last = agent.layers.last_mut().unwrap();
            last.weight.0.fill(0.0);
            last.bias.0.fill(0.0);
        }
        let mut residual = MlpPolicy::new(&weights, s, &config.policy, Exploration::Greedy).unwrap();
        let mut rollout = Rollout::new(VecEnv::new(std::sync::Arc::new(s.clone()), 4, 11, true));
        let (mut theirs, mut ours) = (vec![0.0; 4 * 3 * act_dim], vec![0.0; 4 * 3 * act_dim]);
        let mut moved = 0.0f32;
        for _ in 0..60 {
            Shield::default().act(rollout.envs(), &mut theirs);
            residual.act(rollout.envs(), &mut ours);
            for (t, o) in theirs.chunks_exact(act_dim).zip(ours.chunks_exact(act_dim)) {
                let force = |a: &[f32]| [a[1] - a[2], a[3] - a[4]];
                let (t, o) = (force(t), force(o));
                assert!((t[0] - o[0]).abs() < 1e-6 && (t[1] - o[1]).abs() < 1e-6, "{t:?} vs {o:?}");
                moved += t[0].abs() + t[1].abs();
            }
            rollout.step(&mut Shield::default());
        }
        assert!(moved > 10.0, "shield hardly moved ({moved}): the test would prove nothing");
    }

    /// In the goal frame, a scene turned or mirrored as a whole gets the same movement turned
    /// or mirrored alike: `logits(T·o)` at choice `T(c)` is `logits(o)` at `c`.
    #[test]
    fn a_goal_frame_policy_turns_with_its_scene() {
        use crate::policy::frame::{self, GoalFrame};
        let mut config = Config::default();
        config.scenario.observation.shield_advice = true;
        config.policy.goal_frame = true;
        let s = &config.scenario;
        let (obs_dim, act_dim) = (s.obs_dim(), s.act_dim());
        let weights = random_weights(3, &[obs_dim, 32, act_dim], 4);
        let mut policy = MlpPolicy::new(&weights, s, &config.policy, Exploration::Greedy).unwrap();
        let mut rng = Rng::seed_from_u64(2);
        let obs: Vec<f32> = (0..5 * 3 * obs_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let logits = policy.forward(&obs).to_vec();
        let table = GoalFrame::new(s);
        let mut plain = MlpPolicy::new(&weights, s, &PolicyShape::default(), Exploration::Greedy).unwrap();
        assert_ne!(
            plain.forward(&obs),
            &logits[..],
            "the frame changed nothing: the test would prove nothing"
        );
        for k in 0..frame::ORDER {
            let mut turned = vec![0.0; obs.len()];
            for (t, o) in turned.chunks_exact_mut(obs_dim).zip(obs.chunks_exact(obs_dim)) {
                table.turn(k, o, t);
            }
            let turned_logits = policy.forward(&turned).to_vec();
            let moves = frame::movement_map(k);
            for (got, want) in turned_logits.chunks_exact(act_dim).zip(logits.chunks_exact(act_dim)) {
                for c in 0..act_dim {
                    let image = if c < MOVE_CHOICES { moves[c] } else { c };
                    assert!((got[image] - want[c]).abs() < 1e-5, "symmetry {k}, choice {c}");
                }
            }
        }
    }

    #[test]
    fn a_residual_policy_without_advice_is_refused() {
        let scenario = Scenario::default();
        let shape = PolicyShape { residual: true, ..PolicyShape::default() };
        let weights = random_weights(3, &[60, 8, 9], 1);
        assert!(MlpPolicy::new(&weights, &scenario, &shape, Exploration::Greedy).is_err());
    }

    #[test]
    fn weights_of_the_wrong_shape_are_refused() {
        let scenario = Scenario::default();
        let weights = random_weights(3, &[59, 64, 9], 1);
        assert!(MlpPolicy::new(&weights, &scenario, &PolicyShape::default(), Exploration::Greedy).is_err());
    }
}
