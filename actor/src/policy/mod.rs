//! Bodyguard policies behind one interface, so that the same rollout loop serves training,
//! evaluation and benchmarks: the scripted baselines (`scripted`), the learned MLP (`mlp`), and
//! the chooser distilled from the planner (`distilled`).

pub mod advice;
mod chooser_net;
mod dense;
pub mod distilled;
pub mod frame;
pub mod mlp;
pub mod planner;
pub mod scripted;
pub mod shield;

use crate::rng::Rng;
use crate::vec_env::VecEnv;
use proto::config::Config;
use rand::Rng as _;
use std::path::PathBuf;

/// Chooses every bodyguard's action in every env.
pub trait Policy {
    /// Fills `actions` (`envs × guards × act_dim`) for the envs' current state.
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]);
}

/// A policy named on the command line.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicySpec {
    None,
    Random,
    Circle,
    ThreatVector,
    Shield,
    /// `shield` improved by trying alternatives in copies of the world: a measurement of what
    /// one step's decisions could still gain, not one of the baselines (it needs the simulator).
    Planner(planner::Planner),
    /// The movement each bodyguard observes as its advice (`shield`'s, or the advice
    /// chooser's): what a residual policy adds to.
    Advice,
    /// Exported learned weights (`PolicyWeights`, e.g. a run's `policy.bin`).
    Weights(PathBuf),
    /// `shield`, leaving its movement where a network distilled from the planner's decisions
    /// puts more than `threshold` on leaving it (`distilled:NET[@THRESHOLD]`); with a
    /// `fallback` (`distilled:NET[@THRESHOLD]+NET2[@THRESHOLD2]`), the second network decides
    /// where the first keeps shield's movement.
    Distilled {
        net: PathBuf,
        threshold: f32,
        fallback: Option<(PathBuf, f32)>,
    },
}

impl PolicySpec {
    pub const SCRIPTED: [PolicySpec; 5] = [
        PolicySpec::None,
        PolicySpec::Random,
        PolicySpec::Circle,
        PolicySpec::ThreatVector,
        PolicySpec::Shield,
    ];

    /// `none`, `random`, `circle`, `threat-vector`, `shield`, `planner[…]`, `planner-guess[…]`,
    /// `distilled:NET[@THRESHOLD]`, or the path of an existing weights file.
    pub fn parse(text: &str) -> Result<PolicySpec, String> {
        if let Some(rest) = text.strip_prefix("distilled:") {
            return parse_distilled(rest);
        }
        Ok(match text {
            "none" => PolicySpec::None,
            "random" => PolicySpec::Random,
            "circle" => PolicySpec::Circle,
            "threat-vector" => PolicySpec::ThreatVector,
            "shield" => PolicySpec::Shield,
            "advice" => PolicySpec::Advice,
            planner if planner::Planner::names(planner) => PolicySpec::Planner(planner::Planner::parse(planner)?),
            path if std::path::Path::new(path).is_file() => PolicySpec::Weights(path.into()),
            other => {
                return Err(format!(
                    "unknown policy {other:?}: expected none, random, circle, threat-vector, shield, advice, planner, planner-guess, distilled:NET or a weights file"
                ))
            }
        })
    }

    pub fn name(&self) -> String {
        match self {
            PolicySpec::None => "none".into(),
            PolicySpec::Random => "random".into(),
            PolicySpec::Circle => "circle".into(),
            PolicySpec::ThreatVector => "threat-vector".into(),
            PolicySpec::Shield => "shield".into(),
            PolicySpec::Advice => "advice".into(),
            PolicySpec::Planner(planner) => planner.name(),
            PolicySpec::Weights(path) => path.display().to_string(),
            PolicySpec::Distilled { net, threshold, fallback } => {
                let first = format!("distilled:{}@{threshold}", net.display());
                match fallback {
                    Some((net, threshold)) => format!("{first}+{}@{threshold}", net.display()),
                    None => first,
                }
            }
        }
    }

    /// Whether the bodyguards exist physically under this policy (not for `none`).
    pub fn guards_present(&self) -> bool {
        *self != PolicySpec::None
    }

    /// Builds the policy. Learned weights act greedily (noiseless softmax), as in evaluation.
    pub fn build(&self, config: &Config, seed: u64) -> anyhow::Result<Box<dyn Policy>> {
        self.build_with(config, seed, false)
    }

    /// Builds the policy as training rollouts use it: learned weights explore with
    /// Gumbel-softmax noise from a stream seeded by `seed`.
    pub fn build_exploring(&self, config: &Config, seed: u64) -> anyhow::Result<Box<dyn Policy>> {
        self.build_with(config, seed, true)
    }

    fn build_with(&self, config: &Config, seed: u64, explore: bool) -> anyhow::Result<Box<dyn Policy>> {
        Ok(match self {
            PolicySpec::None => Box::new(scripted::Absent),
            PolicySpec::Random => Box::new(scripted::Random::new(seed)),
            PolicySpec::Circle => Box::new(scripted::Circle::default()),
            PolicySpec::ThreatVector => Box::new(scripted::ThreatVector::default()),
            PolicySpec::Shield => Box::new(shield::Shield::default()),
            PolicySpec::Advice => Box::new(advice::Advice::new(&config.scenario)),
            PolicySpec::Planner(planner) => Box::new(*planner),
            PolicySpec::Weights(path) => {
                let weights = mlp::load_weights(path, config)?;
                let exploration = if explore {
                    mlp::Exploration::Gumbel {
                        rng: <Rng as rand::SeedableRng>::seed_from_u64(seed),
                        scale: config.actor.exploration_noise,
                    }
                } else {
                    mlp::Exploration::Greedy
                };
                Box::new(mlp::MlpPolicy::new(&weights, &config.scenario, &config.policy, exploration)?)
            }
            PolicySpec::Distilled { net, threshold, fallback } => {
                Box::new(distilled::Distilled::load_with_fallback(
                    net,
                    *threshold,
                    fallback.as_ref(),
                    &config.scenario,
                )?)
            }
        })
    }
}

/// `NET[@THRESHOLD][+NET2[@THRESHOLD2]]` of `distilled:…`.
fn parse_distilled(rest: &str) -> Result<PolicySpec, String> {
    let networks = proto::config::chooser_networks(rest);
    let (net, threshold) = parse_network(networks[0])?;
    let fallback = networks.get(1).map(|second| parse_network(second)).transpose()?;
    Ok(PolicySpec::Distilled { net, threshold, fallback })
}

/// `NET[@THRESHOLD]`: one network of a `distilled:` policy.
fn parse_network(text: &str) -> Result<(PathBuf, f32), String> {
    let (net, threshold) = match proto::config::split_threshold(text) {
        (net, "") => (net, distilled::DEFAULT_THRESHOLD),
        (net, at) => {
            let threshold = &at[1..];
            let t: f32 = threshold
                .parse()
                .map_err(|_| format!("distilled:{text}: the threshold {threshold:?} is not a number"))?;
            (net, t)
        }
    };
    if !(0.0..1.0).contains(&threshold) {
        return Err(format!("distilled:{text}: the threshold must be in [0, 1), not {threshold}"));
    }
    if !std::path::Path::new(net).is_file() {
        let hint = proto::config::missing_network_hint(net);
        return Err(format!("distilled:{text}: no network file {net:?} ({hint})"));
    }
    Ok((net.into(), threshold))
}

/// A standard Gumbel sample, `−ln(−ln u)` with `u` uniform in (0, 1).
pub fn gumbel(rng: &mut Rng) -> f32 {
    let u: f32 = rng.random::<f32>().max(f32::MIN_POSITIVE);
    -(-u.ln()).ln()
}

/// Softmax over `x`, in place, stable for large logits.
pub fn softmax_in_place(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    x.iter_mut().for_each(|v| *v /= sum);
}
