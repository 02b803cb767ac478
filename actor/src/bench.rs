//! `actor bench`: environment steps per second on one thread, through the same rollout loop
//! that training uses (policy, world step, observations, rewards, auto-reset).

use crate::policy::PolicySpec;
use crate::rollout::Rollout;
use crate::vec_env::VecEnv;
use crate::world::timing::{Stage, StageTimes};
use proto::config::Config;
use serde::Serialize;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Serialize)]
pub struct BenchResult {
    pub policy: String,
    pub envs: usize,
    pub steps: u64,
    pub seconds: f64,
    pub steps_per_sec: f64,
    /// With stage timing: nanoseconds per env step in each stage, and in the policy.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub stage_ns_per_step: Vec<(String, f64)>,
}

/// Steps `envs` worlds under `policy` for `warmup`, then counts env steps for `measure`.
///
/// With `stages`, every world also times its stages (which slows it a little: read the split,
/// not the total, from such a run).
pub fn bench(
    config: &Config,
    policy: &PolicySpec,
    envs: usize,
    warmup: Duration,
    measure: Duration,
    stages: bool,
) -> anyhow::Result<BenchResult> {
    anyhow::ensure!(envs > 0, "--envs must be at least 1");
    let scenario = Arc::new(config.scenario.clone());
    let mut vec_env = VecEnv::new(scenario, envs, config.run.seed, policy.guards_present());
    if stages {
        vec_env.enable_stage_timing();
    }
    let mut rollout = Rollout::new(vec_env);
    let mut acting = policy.build_exploring(config, config.run.seed)?;
    let run_for = |rollout: &mut Rollout, acting: &mut dyn crate::policy::Policy, budget: Duration| {
        let start = Instant::now();
        let mut iterations = 0u64;
        loop {
            for _ in 0..64 {
                rollout.step(acting);
            }
            iterations += 64;
            if start.elapsed() >= budget {
                return (iterations, start.elapsed().as_secs_f64());
            }
        }
    };
    run_for(&mut rollout, acting.as_mut(), warmup);
    let before = total_stage_times(rollout.envs());
    let (iterations, seconds) = run_for(&mut rollout, acting.as_mut(), measure);
    let steps = iterations * envs as u64;
    let mut stage_ns_per_step = Vec::new();
    if stages {
        let after = total_stage_times(rollout.envs());
        let mut world_ns = 0.0;
        for (stage, (a, b)) in Stage::ALL.iter().zip(after.nanos.iter().zip(before.nanos)) {
            let ns = (a - b) as f64 / steps as f64;
            world_ns += ns;
            stage_ns_per_step.push((stage.name().to_string(), ns));
        }
        stage_ns_per_step.push(("policy and batching".to_string(), seconds * 1e9 / steps as f64 - world_ns));
    }
    Ok(BenchResult {
        policy: policy.name(),
        envs,
        steps,
        seconds,
        steps_per_sec: steps as f64 / seconds,
        stage_ns_per_step,
    })
}

fn total_stage_times(envs: &VecEnv) -> StageTimes {
    let mut total = StageTimes::default();
    for world in envs.worlds() {
        if let Some(t) = world.stage_times() {
            total.add(t);
        }
    }
    total
}
