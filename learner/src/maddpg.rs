//! MADDPG (Lowe et al. 2017) and the paper's DDPG baseline, as the reference implementation
//! (`openai/maddpg`, `maddpg/trainer/maddpg.py`) does them. The file reads top to bottom:
//! 1. the hyperparameters, 2. the networks, 3. the update round, 4. export.
//!
//! The agents are independent networks, stacked along a leading agent axis (one batched matmul
//! per layer for the whole team, `stack.rs`, which also holds the hand-written backward pass and
//! Adam) and summed into one loss per role; since agent i's parameters reach only agent i's loss,
//! the gradients are exactly the per-agent ones. `tests.rs` checks the stacked round against a
//! naive per-agent one written with autograd.
//!
//! Where this departs from the reference, and why:
//! - One minibatch per round, shared by every agent (the reference draws a fresh index set per
//!   agent): the round of SPEC §4, one gather instead of N.
//! - The target actions `a'_j` are computed once per round, from the targets as they stand
//!   before any of them moves, and shared by every critic. The reference recomputes them inside
//!   each agent's update, with fresh noise and after the earlier agents' Polyak steps, so agent 2
//!   sees targets 1% (one τ step) fresher. Computing them once makes the agents independent within
//!   a round, which is what lets them be stacked, and saves N−1 target-actor passes.
//! - Adam uses PyTorch's bias correction (TF's Adam, which the reference used, scales ε
//!   differently).

use anyhow::{anyhow, ensure};
use proto::config::{Config, Scenario, MOVE_CHOICES};
use proto::wire::{Layer, MlpWeights, PolicyWeights};
use rand::{RngCore as _, SeedableRng as _};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};
use tch::{Device, Kind, Tensor};

use crate::replay::{Batch, ReplayBuffer};
use stack::{backward, forward, Input, Layout, Nets, Stacking};

mod stack;
#[cfg(test)]
mod tests;

// ------------------------------------------------------------------------------------------
// 1. Hyperparameters: the `[maddpg]` table of the config file.
// ------------------------------------------------------------------------------------------

/// What each agent's critic sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CriticKind {
    /// MADDPG: critic i sees every agent's observation and action (centralised training).
    Global,
    /// DDPG, the paper's baseline: critic i sees only agent i's observation and action.
    Local,
}

/// Every learning hyperparameter, with the reference's value as its default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MaddpgConfig {
    /// "global" (MADDPG) or "local" (DDPG). (default: global)
    pub critic: CriticKind,
    /// Actor hidden widths. Not a `[maddpg]` key: it is `[policy] hidden`, which actors share.
    /// (default: [64, 64], the reference's `num_units`)
    #[serde(skip)]
    pub actor_hidden: Vec<usize>,
    /// Critic hidden widths. (default: [64, 64])
    pub critic_hidden: Vec<usize>,
    /// Adam learning rate of actors and critics. (default: 0.01)
    pub lr: f64,
    /// Adam β1, β2. (default: [0.9, 0.999], TF's and PyTorch's)
    pub adam_betas: [f64; 2],
    /// Adam ε. (default: 1e-8)
    pub adam_eps: f64,
    /// Discount γ. (default: 0.95)
    pub gamma: f64,
    /// Polyak step of the target networks, `θ' ← (1 − τ)θ' + τθ`. (default: 0.01)
    pub tau: f64,
    /// Transitions per minibatch. (default: 1024)
    pub batch_size: usize,
    /// Replay buffer size in transitions. (default: 1,000,000)
    pub replay_capacity: usize,
    /// Transitions in the buffer before the first round; the reference's `batch_size ·
    /// max_episode_len`. (default: 25,600)
    pub warmup_transitions: usize,
    /// Environment steps (summed over envs) per update round. (default: 100)
    pub env_steps_per_round: usize,
    /// Each parameter tensor's gradient is scaled to at most this L2 norm (TF `clip_by_norm`
    /// per gradient, the reference's `grad_norm_clipping`). (default: 0.5)
    pub grad_clip: f64,
    /// Weight of `mean(logits²)` in the actor loss. (default: 1e-3)
    pub logits_l2: f64,
    /// Gumbel-softmax temperature. (default: 1.0)
    pub gumbel_temperature: f64,
}

impl Default for MaddpgConfig {
    fn default() -> Self {
        Self {
            critic: CriticKind::Global,
            actor_hidden: vec![64, 64],
            critic_hidden: vec![64, 64],
            lr: 0.01,
            adam_betas: [0.9, 0.999],
            adam_eps: 1e-8,
            gamma: 0.95,
            tau: 0.01,
            batch_size: 1024,
            replay_capacity: 1_000_000,
            warmup_transitions: 1024 * 25,
            env_steps_per_round: 100,
            grad_clip: 0.5,
            logits_l2: 1e-3,
            gumbel_temperature: 1.0,
        }
    }
}

impl MaddpgConfig {
    /// Reads `[maddpg]` (unknown keys refused) and `[policy] hidden`, and validates them.
    pub fn from_config(config: &Config) -> anyhow::Result<MaddpgConfig> {
        let mut hp: MaddpgConfig = toml::Value::Table(config.maddpg.clone())
            .try_into()
            .map_err(|e: toml::de::Error| anyhow!("[maddpg]: {}", e.message().trim().replace('\n', " ")))?;
        hp.actor_hidden = config.policy.hidden.clone();
        hp.validate()?;
        Ok(hp)
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        let positive = [("lr", self.lr), ("adam_eps", self.adam_eps), ("grad_clip", self.grad_clip)];
        for (key, v) in positive.into_iter().chain([("gumbel_temperature", self.gumbel_temperature)]) {
            ensure!(v.is_finite() && v > 0.0, "maddpg.{key} must be a positive number, got {v}");
        }
        for (key, v) in [("adam_betas[0]", self.adam_betas[0]), ("adam_betas[1]", self.adam_betas[1])] {
            ensure!((0.0..1.0).contains(&v), "maddpg.{key} must be in [0, 1), got {v}");
        }
        ensure!((0.0..=1.0).contains(&self.gamma), "maddpg.gamma must be in [0, 1], got {}", self.gamma);
        ensure!(self.tau > 0.0 && self.tau <= 1.0, "maddpg.tau must be in (0, 1], got {}", self.tau);
        ensure!(
            self.logits_l2.is_finite() && self.logits_l2 >= 0.0,
            "maddpg.logits_l2 must be zero or positive"
        );
        for (key, v) in [("batch_size", self.batch_size), ("replay_capacity", self.replay_capacity)] {
            ensure!(v > 0, "maddpg.{key} must be at least 1");
        }
        ensure!(self.env_steps_per_round > 0, "maddpg.env_steps_per_round must be at least 1");
        ensure!(
            self.warmup_transitions <= self.replay_capacity,
            "maddpg.warmup_transitions ({}) exceeds maddpg.replay_capacity ({}): learning would never start",
            self.warmup_transitions,
            self.replay_capacity
        );
        for (key, hidden) in
            [("maddpg.critic_hidden", &self.critic_hidden), ("policy.hidden", &self.actor_hidden)]
        {
            ensure!(
                !hidden.is_empty() && !hidden.contains(&0),
                "{key} must list non-zero widths, got {hidden:?}"
            );
        }
        Ok(())
    }
}

// ------------------------------------------------------------------------------------------
// 2. Networks: per agent an actor `o_i → 64 → 64 → logits` and a critic
//    `(o, a) → 64 → 64 → Q`, ReLU between, each with a target copy (`stack.rs`).
// ------------------------------------------------------------------------------------------

/// Per-agent figures of one round, for the learner's metrics (`losses/*`).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RoundStats {
    pub critic_loss: Vec<f32>,
    pub actor_loss: Vec<f32>,
    /// Mean Q of the batch's own actions, before the critic step.
    pub q_mean: Vec<f32>,
}

/// Wall time of each stage of the last round (exact on CPU, where tch runs synchronously;
/// on CUDA they time kernel launches unless the device is synchronised).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    pub sample: Duration,
    /// Drawing the round's uniform variates (the Gumbel noise is made from them on the device).
    pub noise: Duration,
    /// Target actors, target critics and `y`.
    pub critic_target: Duration,
    pub critic_forward_backward: Duration,
    /// Clipping and Adam.
    pub critic_step: Duration,
    pub actor_forward_backward: Duration,
    pub actor_step: Duration,
    pub target_update: Duration,
}

/// Every agent's actor and critic, their targets and optimisers. The round's random draws
/// (minibatch indices, Gumbel noise) come from streams seeded by `(seed, round)`, so the round
/// counter is the whole random state a checkpoint needs.
pub struct Maddpg {
    pub(crate) hp: MaddpgConfig,
    pub(crate) seed: u64,
    pub(crate) agents: usize,
    pub(crate) act_dim: usize,
    /// Soft one-hot groups of an action: movement choices, then utterance symbols.
    action_groups: Vec<i64>,
    pub(crate) device: Device,
    pub(crate) actors: Nets,
    pub(crate) critics: Nets,
    pub(crate) rounds: u64,
    /// Batch slices of the stack (see `Stacking`); `None` picks them from the thread count.
    pub(crate) slices: Option<i64>,
    pub timings: Timings,
}

impl Maddpg {
    /// Fresh networks for `scenario`'s team, seeded by `seed` (the run seed: two learners with
    /// the same seed and config are identical), on `device`. Also tunes the process's allocator
    /// for libtorch (`alloc::keep_freed_memory`), worth 8% of a CPU round.
    pub fn new(hp: &MaddpgConfig, scenario: &Scenario, seed: u64, device: Device) -> anyhow::Result<Maddpg> {
        hp.validate()?;
        ensure!(
            scenario.bodyguards > 0 && scenario.act_dim() > MOVE_CHOICES,
            "the scenario has no bodyguards to train"
        );
        crate::alloc::keep_freed_memory();
        let (agents, obs_dim, act_dim) = (scenario.bodyguards, scenario.obs_dim(), scenario.act_dim());
        let mut init = Xoshiro256PlusPlus::seed_from_u64(actor::rng::mix_str(seed, "learner/init"));
        let actor_layout = Layout::mlp(agents, &[("obs", obs_dim)], &hp.actor_hidden, act_dim);
        let actors = Nets::new(actor_layout, &mut init, hp, device);
        let (obs_in, act_in) = match hp.critic {
            CriticKind::Global => (agents * obs_dim, agents * act_dim),
            CriticKind::Local => (obs_dim, act_dim),
        };
        let critic_layout = Layout::mlp(agents, &[("obs", obs_in), ("act", act_in)], &hp.critic_hidden, 1);
        let critics = Nets::new(critic_layout, &mut init, hp, device);
        Ok(Maddpg {
            hp: hp.clone(),
            seed,
            agents,
            act_dim,
            action_groups: vec![MOVE_CHOICES as i64, (act_dim - MOVE_CHOICES) as i64],
            device,
            actors,
            critics,
            rounds: 0,
            slices: None,
            timings: Timings::default(),
        })
    }

    /// `new` from a whole config file: `[maddpg]`, `[policy]`, `[scenario]` and `run.seed`.
    pub fn from_config(config: &Config, device: Device) -> anyhow::Result<Maddpg> {
        Maddpg::new(&MaddpgConfig::from_config(config)?, &config.scenario, config.run.seed, device)
    }

    pub fn config(&self) -> &MaddpgConfig {
        &self.hp
    }

    /// Update rounds completed.
    pub fn rounds(&self) -> u64 {
        self.rounds
    }

    pub fn device(&self) -> Device {
        self.device
    }

    /// The random stream `name` of the coming round.
    fn stream(&self, name: &str) -> Xoshiro256PlusPlus {
        Xoshiro256PlusPlus::seed_from_u64(actor::rng::mix(actor::rng::mix_str(self.seed, name), self.rounds))
    }

    // --------------------------------------------------------------------------------------
    // 3. The update round.
    // --------------------------------------------------------------------------------------

    /// One full round: sample a minibatch from `replay` and update every agent on it.
    pub fn round(&mut self, replay: &ReplayBuffer) -> anyhow::Result<RoundStats> {
        let start = Instant::now();
        let batch = replay.sample(self.hp.batch_size, &mut self.stream("learner/replay"), self.device)?;
        let sample = start.elapsed();
        let stats = self.update(&batch);
        self.timings.sample = sample;
        Ok(stats)
    }

    /// Updates every agent on `batch`, with the round's Gumbel noise.
    pub fn update(&mut self, batch: &Batch) -> RoundStats {
        let start = Instant::now();
        let n = 2 * self.agents * self.act_dim * batch.obs.size()[0] as usize;
        let mut rng = self.stream("learner/gumbel");
        // Uniform in (0, 1), never 0 or 1: (k + ½)/2²³ for a 23-bit k is exact in f32. (With 24
        // bits the largest value rounds to 1.0, and −ln(−ln 1) = +∞ poisons the round.)
        let uniforms: Vec<f32> =
            (0..n).map(|_| ((rng.next_u64() >> 41) as f32 + 0.5) * (1.0 / (1u64 << 23) as f32)).collect();
        let noise = start.elapsed();
        let stats = tch::no_grad(|| self.update_with_noise(batch, &uniforms));
        self.timings.noise = noise;
        stats
    }

    /// The round proper. `uniforms` holds `2 × agents × act_dim × batch` values in (0, 1) for
    /// the Gumbel noise `−ln(−ln u)`, `[agent][action][sample]`: first the target actions', then
    /// the actors' own.
    pub(crate) fn update_with_noise(&mut self, batch: &Batch, uniforms: &[f32]) -> RoundStats {
        let hp = self.hp.clone();
        let (a, b, u) = (self.agents as i64, batch.obs.size()[0], self.act_dim as i64);
        let st = match self.slices {
            Some(slices) => Stacking::sliced(a, b, slices),
            None => Stacking::new(a, b, self.device),
        };
        let mut timings = Timings::default();
        let mut clock = Instant::now();
        let mut lap = || {
            let t = clock.elapsed();
            clock = Instant::now();
            t
        };
        let noise = -(-Tensor::from_slice(uniforms).to_device(self.device).view([2, a, u, b]).log()).log();
        // Each agent's own observation and action, `[S·A, dim, B/S]` (see `Stacking`).
        let (obs, act) = (st.per_agent(&batch.obs), st.per_agent(&batch.act));
        let reward = st.per_agent(&batch.rew.unsqueeze(-1));
        let not_done = st.per_agent(&(1.0f64 - &batch.done).view([b, 1, 1]).expand([b, a, 1], false));

        // Critic target, no gradient: y_i = r_i + γ(1 − done)·Q'_i(o', a'_1..a'_N), with the
        // target actions a'_j = gumbel_softmax(target_actor_j(o'_j)).
        let next_obs = st.per_agent(&batch.next_obs);
        let next_logits =
            forward(&self.actors.target_views, vec![Input::Own(next_obs.shallow_clone())], &st).out;
        let next_act = self.gumbel_softmax(&next_logits, &st.columns(&noise.get(0)));
        let next_inputs = match hp.critic {
            CriticKind::Global => {
                vec![Input::Shared(st.shared(&batch.next_obs)), Input::Shared(st.join(&next_act))]
            }
            CriticKind::Local => vec![Input::Own(next_obs), Input::Own(next_act)],
        };
        let y = reward + hp.gamma * not_done * forward(&self.critics.target_views, next_inputs, &st).out;
        timings.critic_target = lap();

        // Critic: minimise mean((Q_i(o, a_1..a_N) − y_i)²), a_j the batch's actions.
        let critic_inputs = |act: Input| match hp.critic {
            CriticKind::Global => vec![Input::Shared(st.shared(&batch.obs)), act],
            CriticKind::Local => vec![Input::Own(obs.shallow_clone()), act],
        };
        let batch_act = match hp.critic {
            CriticKind::Global => Input::Shared(st.shared(&batch.act)),
            CriticKind::Local => Input::Own(act.shallow_clone()),
        };
        let pass = forward(&self.critics.views, critic_inputs(batch_act), &st);
        let td = &pass.out - &y;
        let critic_loss = st.agent_mean(&td.square());
        let q_mean = st.agent_mean(&pass.out);
        let (grads, _) = backward(&self.critics.views, &pass, td * (2.0 / b as f64), &st, true, None);
        timings.critic_forward_backward = lap();
        self.critics.apply(&grads, hp.grad_clip);
        timings.critic_step = lap();

        // Actor: a_i = gumbel_softmax(actor_i(o_i)), the other agents' actions from the batch;
        // minimise −mean(Q_i(o, a_1..a_i..a_N)) + logits_l2·mean(logits_i²), on the updated critic.
        let actor_pass = forward(&self.actors.views, vec![Input::Own(obs.shallow_clone())], &st);
        let logits = &actor_pass.out;
        let own = self.gumbel_softmax(logits, &st.columns(&noise.get(1)));
        let mut critic_params: Vec<Tensor> = self.critics.views.iter().map(Tensor::shallow_clone).collect();
        let (inputs, own_input) = match hp.critic {
            // Q_i's first layer on (…, a_i, …) is its first layer on the batch's joint action
            // plus W_i·(a_i − a_i^batch), W_i being the columns that read agent i's action.
            CriticKind::Global => {
                critic_params.insert(2, own_action_columns(&critic_params[1], a, u));
                let mut inputs = critic_inputs(Input::Shared(st.shared(&batch.act)));
                inputs.push(Input::Own(&own - &act));
                (inputs, 2)
            }
            CriticKind::Local => (critic_inputs(Input::Own(own.shallow_clone())), 1),
        };
        let q_pass = forward(&critic_params, inputs, &st);
        let actor_loss = -st.agent_mean(&q_pass.out) + hp.logits_l2 * st.agent_mean(&logits.square());
        let d_q = q_pass.out.full_like(-1.0 / b as f64);
        let d_own = backward(&critic_params, &q_pass, d_q, &st, false, Some(own_input)).1.expect("asked for");
        let d_logits =
            self.gumbel_softmax_backward(&own, &d_own) + logits * (2.0 * hp.logits_l2 / (b * u) as f64);
        let (grads, _) = backward(&self.actors.views, &actor_pass, d_logits, &st, true, None);
        timings.actor_forward_backward = lap();
        self.actors.apply(&grads, hp.grad_clip);
        timings.actor_step = lap();

        // The targets follow the online networks.
        self.actors.polyak(hp.tau);
        self.critics.polyak(hp.tau);
        timings.target_update = lap();

        self.rounds += 1;
        self.timings = timings;
        let stats = Tensor::stack(&[critic_loss, actor_loss, q_mean], 0).to_device(Device::Cpu);
        let stats = Vec::<f32>::try_from(stats.flatten(0, -1)).expect("f32 stats");
        let n = self.agents;
        RoundStats {
            critic_loss: stats[..n].to_vec(),
            actor_loss: stats[n..2 * n].to_vec(),
            q_mean: stats[2 * n..].to_vec(),
        }
    }

    /// `softmax((logits + g)/T)`, separately over the movement choices and the utterance
    /// symbols (the reference's `SoftMultiCategoricalPd` for MPE's multi-discrete action).
    fn gumbel_softmax(&self, logits: &Tensor, gumbel: &Tensor) -> Tensor {
        let z = (logits + gumbel) / self.hp.gumbel_temperature;
        let groups: Vec<Tensor> =
            z.split_with_sizes(&self.action_groups, 1).iter().map(|g| g.softmax(1, Kind::Float)).collect();
        Tensor::cat(&groups, 1)
    }

    /// ∂loss/∂logits from ∂loss/∂soft, `soft` being `gumbel_softmax`'s output: per group,
    /// `(s ⊙ ∂s − s·Σ(s ⊙ ∂s)) / T`.
    fn gumbel_softmax_backward(&self, soft: &Tensor, d_soft: &Tensor) -> Tensor {
        let product = soft * d_soft;
        let groups: Vec<Tensor> = product
            .split_with_sizes(&self.action_groups, 1)
            .iter()
            .zip(soft.split_with_sizes(&self.action_groups, 1))
            .map(|(p, s)| p - s * p.sum_dim_intlist(&[1i64][..], true, Kind::Float))
            .collect();
        Tensor::cat(&groups, 1) / self.hp.gumbel_temperature
    }

    /// Every actor's logits for `obs` (`[B, A, obs_dim]`), `[B, A, act_dim]`, without noise.
    pub fn actor_logits(&self, obs: &Tensor) -> Tensor {
        let st = Stacking::unsliced(self.agents as i64, obs.size()[0]);
        let obs = st.per_agent(&obs.to_device(self.device));
        tch::no_grad(|| forward(&self.actors.views, vec![Input::Own(obs)], &st).out.permute([2, 0, 1]))
    }

    // --------------------------------------------------------------------------------------
    // 4. Export: the current actors in the wire format actors run (`actor::policy::mlp`).
    // --------------------------------------------------------------------------------------

    /// The current actors as `PolicyWeights`, each layer row-major `outputs × inputs`.
    pub fn export(&self, version: u64) -> PolicyWeights {
        let views: Vec<Tensor> = self.actors.views.iter().map(|t| t.to_device(Device::Cpu)).collect();
        let floats = |t: Tensor| Vec::<f32>::try_from(t.contiguous().flatten(0, -1)).expect("f32 parameters");
        let agents = (0..self.agents as i64)
            .map(|i| MlpWeights {
                layers: views
                    .chunks(2)
                    .map(|wb| {
                        let (w, bias) = (wb[0].get(i), wb[1].get(i));
                        let (outputs, inputs) = (w.size()[0] as u32, w.size()[1] as u32);
                        Layer { inputs, outputs, weight: floats(w).into(), bias: floats(bias).into() }
                    })
                    .collect(),
            })
            .collect();
        PolicyWeights { version, agents }
    }
}

/// From a global critic's action weights `[A, h, A·u]`, the columns by which critic i reads
/// agent i's own action: `[A, h, u]`.
fn own_action_columns(w: &Tensor, a: i64, u: i64) -> Tensor {
    let h = w.size()[1];
    w.view([a, h, a, u]).diagonal(0, 0, 2).permute([2, 0, 1]).contiguous()
}
