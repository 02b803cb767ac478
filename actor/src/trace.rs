//! Episode traces (JSON lines): the first line holds the config and what was played, then one
//! line per state, from the start (t = 0) to the end of the episode. `render` draws them.

use crate::policy::PolicySpec;
use crate::rng::mix;
use crate::rollout::Rollout;
use crate::vec_env::VecEnv;
use crate::world::{Kind, Vec2, World};
use anyhow::Context as _;
use proto::config::Config;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};
use std::path::Path;
use std::sync::Arc;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TraceHeader {
    pub config: Config,
    pub policy: String,
    /// The evaluation seed; the episode is episode 0 of it (world seed `mix(seed, 0)`).
    pub seed: u64,
    pub stores: Vec<[f32; 2]>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TraceEntity {
    pub kind: Kind,
    pub pos: [f32; 2],
    pub vel: [f32; 2],
    pub size: f32,
    /// The force applied in the step that led here (zero at t = 0).
    pub force: [f32; 2],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TraceStep {
    pub t: u32,
    pub entities: Vec<TraceEntity>,
    pub vip_goal: [f32; 2],
    /// Per bodyguard, the action that led here (empty at t = 0).
    pub actions: Vec<Vec<f32>>,
    /// Per bodyguard, the reward of the step that led here (empty at t = 0).
    pub rewards: Vec<f32>,
    pub residual_threat: f32,
    pub total_threat: f32,
    /// Per bystander: its line of sight to the VIP is cut by a bodyguard.
    pub blocked: Vec<bool>,
    pub terminal: bool,
    pub truncated: bool,
}

fn xy(v: Vec2) -> [f32; 2] {
    [v.x, v.y]
}

fn snapshot(world: &World, actions: &[f32], rewards: &[f32]) -> TraceStep {
    let mut blocked = Vec::new();
    let threat = world.assess_threat(Some(&mut blocked));
    let act_dim = world.scenario().act_dim();
    TraceStep {
        t: world.t(),
        entities: world
            .agents()
            .map(|(kind, pos, vel, size, force)| TraceEntity {
                kind,
                pos: xy(pos),
                vel: xy(vel),
                size,
                force: xy(force),
            })
            .collect(),
        vip_goal: xy(world.vip_goal()),
        actions: actions.chunks_exact(act_dim).map(|a| a.to_vec()).collect(),
        rewards: rewards.to_vec(),
        residual_threat: threat.residual,
        total_threat: threat.total,
        blocked,
        terminal: false,
        truncated: false,
    }
}

/// Plays episode 0 of `seed` under `policy` and returns its trace.
pub fn record(
    config: &Config,
    policy: &PolicySpec,
    seed: u64,
) -> anyhow::Result<(TraceHeader, Vec<TraceStep>)> {
    let scenario = Arc::new(config.scenario.clone());
    let envs = VecEnv::new(scenario, 1, seed, policy.guards_present()).with_episode_limit(1);
    let mut rollout = Rollout::new(envs);
    let mut acting = policy.build(config, mix(seed, u64::MAX))?;
    let mut steps = vec![snapshot(&rollout.envs().worlds()[0], &[], &[])];
    while rollout.envs().any_active() {
        rollout.step(acting.as_mut());
        let envs = rollout.envs();
        let report = envs.report(0);
        let mut step = snapshot(&envs.worlds()[0], rollout.actions_of(0), envs.rewards(0));
        step.terminal = report.terminal;
        step.truncated = report.truncated;
        steps.push(step);
    }
    let header = TraceHeader {
        config: config.clone(),
        policy: policy.name(),
        seed,
        stores: config.scenario.stores.clone(),
    };
    Ok((header, steps))
}

pub fn write(path: &Path, header: &TraceHeader, steps: &[TraceStep]) -> anyhow::Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut out = std::io::BufWriter::new(file);
    serde_json::to_writer(&mut out, header)?;
    writeln!(out)?;
    for step in steps {
        serde_json::to_writer(&mut out, step)?;
        writeln!(out)?;
    }
    out.flush().with_context(|| format!("cannot write {}", path.display()))
}

pub fn read(path: &Path) -> anyhow::Result<(TraceHeader, Vec<TraceStep>)> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot read trace {}", path.display()))?;
    let mut lines = std::io::BufReader::new(file).lines();
    let first = lines.next().with_context(|| format!("trace {} is empty", path.display()))??;
    let header: TraceHeader = serde_json::from_str(&first)
        .with_context(|| format!("trace {} line 1 is not a trace header", path.display()))?;
    let mut steps = Vec::new();
    for (i, line) in lines.enumerate() {
        let line = line?;
        let step: TraceStep = serde_json::from_str(&line)
            .with_context(|| format!("trace {} line {} is not a trace step", path.display(), i + 2))?;
        steps.push(step);
    }
    anyhow::ensure!(!steps.is_empty(), "trace {} has no steps", path.display());
    Ok((header, steps))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trace_holds_every_entity_every_step_and_round_trips() {
        let config = Config::parse("").unwrap();
        let (header, steps) = record(&config, &PolicySpec::Circle, 4).unwrap();
        assert_eq!(steps[0].t, 0);
        assert!(steps.last().unwrap().terminal || steps.last().unwrap().truncated);
        assert!(steps.len() <= 26);
        for step in &steps[1..] {
            assert_eq!(step.entities.len(), 14);
            assert_eq!(step.actions.len(), 3);
            assert_eq!(step.rewards.len(), 3);
            assert_eq!(step.blocked.len(), 10);
        }
        let path = std::env::temp_dir().join(format!("bodyguard-trace-{}.jsonl", std::process::id()));
        write(&path, &header, &steps).unwrap();
        let (h2, s2) = read(&path).unwrap();
        std::fs::remove_file(&path).ok();
        assert_eq!(h2, header);
        assert_eq!(s2, steps);
    }
}
