//! `learner bench`: the wall time of one MADDPG update round (SPEC §7: ≤ 17 ms on CPU, half of
//! eager PyTorch's 34 ms), with the cost of each stage, on a replay buffer of random
//! transitions. A benchmark, never a timed test.

use crate::maddpg::{Maddpg, MaddpgConfig, Timings};
use crate::replay::ReplayBuffer;
use proto::config::Config;
use rand::{Rng as _, SeedableRng as _};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Serialize;
use std::time::{Duration, Instant};
use tch::Device;

/// What `update_round` measured. Times are milliseconds per round.
#[derive(Debug, Clone, Serialize)]
pub struct UpdateRoundReport {
    /// Median wall time of a whole round, sampling included.
    pub update_round_ms: f64,
    pub mean_ms: f64,
    pub min_ms: f64,
    /// Rounds timed (after the warm-up rounds).
    pub rounds: usize,
    /// libtorch intra-op threads the rounds ran with.
    pub threads: usize,
    pub device: String,
    pub agents: usize,
    pub batch_size: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub critic: String,
    /// Median of each stage; they add up to about `update_round_ms`.
    pub parts_ms: PartsMs,
}

/// Median milliseconds of each stage of the round (see `maddpg::Timings`).
#[derive(Debug, Clone, Serialize)]
pub struct PartsMs {
    pub sample: f64,
    pub noise: f64,
    pub critic_target: f64,
    pub critic_forward_backward: f64,
    pub critic_step: f64,
    pub actor_forward_backward: f64,
    pub actor_step: f64,
    pub target_update: f64,
}

/// Transitions in the benchmark's buffer: the paper's whole run (10,000 episodes × 25 steps), so
/// that sampling gathers from as much memory as it does at the end of training.
const FILL: usize = 250_000;
const WARMUP_ROUNDS: usize = 10;

/// Times `rounds` update rounds of `config`'s learner (its scenario, networks and `[maddpg]`)
/// with `threads` libtorch threads on `device`, after a warm-up.
pub fn update_round(
    config: &Config,
    threads: usize,
    rounds: usize,
    device: Device,
) -> anyhow::Result<UpdateRoundReport> {
    anyhow::ensure!(threads > 0 && rounds > 0, "bench needs at least one thread and one round");
    tch::set_num_threads(threads as i32);
    let hp = MaddpgConfig::from_config(config)?;
    let scenario = &config.scenario;
    let (agents, obs_dim, act_dim) = (scenario.bodyguards, scenario.obs_dim(), scenario.act_dim());
    let fill = FILL.min(hp.replay_capacity);
    let mut replay = ReplayBuffer::new(fill, agents, obs_dim, act_dim)?;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(config.run.seed);
    let mut random = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
    for _ in 0..fill {
        let (obs, act, rew, next_obs) =
            (random(agents * obs_dim), random(agents * act_dim), random(agents), random(agents * obs_dim));
        replay.insert(&obs, &act, &rew, &next_obs, false)?;
    }
    let mut learner = Maddpg::new(&hp, scenario, config.run.seed, device)?;
    // A learner that clones demonstrations draws them from a second buffer of the same shape.
    let demonstrations = (hp.cloning_weight > 0.0).then_some(&replay);
    for _ in 0..WARMUP_ROUNDS {
        learner.round_with(&replay, demonstrations)?;
    }
    let mut totals = Vec::with_capacity(rounds);
    let mut parts: Vec<Timings> = Vec::with_capacity(rounds);
    for _ in 0..rounds {
        let start = Instant::now();
        learner.round_with(&replay, demonstrations)?;
        totals.push(start.elapsed());
        parts.push(learner.timings);
    }
    let part = |f: fn(&Timings) -> Duration| median_ms(parts.iter().map(f).collect());
    Ok(UpdateRoundReport {
        update_round_ms: median_ms(totals.clone()),
        mean_ms: totals.iter().map(Duration::as_secs_f64).sum::<f64>() * 1e3 / rounds as f64,
        min_ms: totals.iter().min().map_or(0.0, |d| d.as_secs_f64() * 1e3),
        rounds,
        threads: tch::get_num_threads() as usize,
        device: format!("{device:?}"),
        agents,
        batch_size: hp.batch_size,
        obs_dim,
        act_dim,
        critic: format!("{:?}", hp.critic).to_lowercase(),
        parts_ms: PartsMs {
            sample: part(|t| t.sample),
            noise: part(|t| t.noise),
            critic_target: part(|t| t.critic_target),
            critic_forward_backward: part(|t| t.critic_forward_backward),
            critic_step: part(|t| t.critic_step),
            actor_forward_backward: part(|t| t.actor_forward_backward),
            actor_step: part(|t| t.actor_step),
            target_update: part(|t| t.target_update),
        },
    })
}

fn median_ms(mut times: Vec<Duration>) -> f64 {
    times.sort();
    times.get(times.len() / 2).map_or(0.0, |d| d.as_secs_f64() * 1e3)
}

impl std::fmt::Display for UpdateRoundReport {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        writeln!(
            f,
            "MADDPG update round ({} critic, {} agents, batch {}, obs {}, act {}) on {} with {} thread(s), {} rounds:",
            self.critic, self.agents, self.batch_size, self.obs_dim, self.act_dim, self.device, self.threads, self.rounds
        )?;
        let p = &self.parts_ms;
        for (name, ms) in [
            ("sample", p.sample),
            ("noise", p.noise),
            ("critic target", p.critic_target),
            ("critic forward/backward", p.critic_forward_backward),
            ("critic step", p.critic_step),
            ("actor forward/backward", p.actor_forward_backward),
            ("actor step", p.actor_step),
            ("target update", p.target_update),
        ] {
            writeln!(f, "  {name:<24} {ms:>7.2} ms")?;
        }
        write!(
            f,
            "update_round_ms {:.2} (median; mean {:.2}, min {:.2})",
            self.update_round_ms, self.mean_ms, self.min_ms
        )
    }
}
