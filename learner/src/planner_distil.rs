//! `learner distil-eval`: does a network that imitates the planner's decisions beat `shield`
//! in closed loop?
//!
//! `learner/analysis/planner_distil.py` fits, from `learner planner-dump`'s states, a classifier
//! over "keep shield's movement" and the planner's candidates (docs/results/notes.md,
//! hypothesis 23). This plays it: each bodyguard keeps shield's movement unless the network
//! puts more than `threshold` on leaving it, and then takes the candidate it rates highest.
//! The network is read from the script's safetensors file and applied in plain Rust, one
//! bodyguard at a time.

use crate::checkpoint::floats;
use crate::episode_search::VALIDATION_SEED;
use crate::slope_follow::{paired, EVAL_EPISODES, EVAL_SEED};
use actor::policy::planner::{shield_movements, write_team, CANDIDATES};
use actor::policy::{Policy, PolicySpec};
use actor::vec_env::VecEnv;
use actor::world::EpisodeStats;
use anyhow::Context as _;
use proto::config::Config;
use safetensors::SafeTensors;
use std::path::Path;

/// One dense layer, `outputs × inputs` row-major.
struct Dense {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Dense {
    fn apply(&self, input: &[f32], relu: bool) -> Vec<f32> {
        self.bias
            .iter()
            .zip(self.weight.chunks_exact(input.len()))
            .map(|(b, row)| {
                let z = b + row.iter().zip(input).map(|(w, x)| w * x).sum::<f32>();
                if relu {
                    z.max(0.0)
                } else {
                    z
                }
            })
            .collect()
    }
}

/// The fitted classifier: standardisation, then ReLU layers; logit 0 is "keep shield's
/// movement", logit `1 + k` is `CANDIDATES[k]`.
pub struct Distilled {
    mean: Vec<f32>,
    std: Vec<f32>,
    layers: Vec<Dense>,
    threshold: f32,
    /// Bodyguard-steps of episodes still playing, and those where it left shield's movement.
    decisions: u64,
    departures: u64,
}

impl Distilled {
    pub fn load(path: &Path, obs_dim: usize, threshold: f32) -> anyhow::Result<Distilled> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let file = SafeTensors::deserialize(&bytes)
            .with_context(|| format!("{} is not safetensors", path.display()))?;
        let other_size = || {
            format!(
                "{}: not fitted on this scenario's observations (the scenario's have {obs_dim} values)",
                path.display()
            )
        };
        let mean = floats(&file, "mean", &[obs_dim]).with_context(other_size)?.into_owned();
        let std = floats(&file, "std", &[obs_dim]).with_context(other_size)?.into_owned();
        let mut layers = Vec::new();
        let mut inputs = obs_dim;
        // Layers l0, l1, … for as long as the file has them; a layer that is there but wrong is
        // an error, not the end of the network.
        while let Ok(weight) = file.tensor(&format!("l{}.weight", layers.len())) {
            let (name, outputs) =
                (format!("l{}", layers.len()), weight.shape().first().copied().unwrap_or(0));
            let layer = || format!("{}: layer {name}", path.display());
            let bias = floats(&file, &format!("{name}.bias"), &[outputs]).with_context(layer)?.into_owned();
            let weight = floats(&file, &format!("{name}.weight"), &[outputs, inputs])
                .with_context(layer)?
                .into_owned();
            inputs = outputs;
            layers.push(Dense { weight, bias });
        }
        anyhow::ensure!(
            inputs == 1 + CANDIDATES.len(),
            "{}: {inputs} outputs, expected {}",
            path.display(),
            1 + CANDIDATES.len()
        );
        Ok(Distilled { mean, std, layers, threshold, decisions: 0, departures: 0 })
    }

    /// The candidate this bodyguard takes instead of shield's movement, if any.
    fn choice(&self, obs: &[f32]) -> Option<usize> {
        let mut x: Vec<f32> =
            obs.iter().zip(&self.mean).zip(&self.std).map(|((o, m), s)| (o - m) / s).collect();
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.apply(&x, i + 1 < self.layers.len());
        }
        let top = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let total: f32 = x.iter().map(|z| (z - top).exp()).sum();
        let leave = 1.0 - (x[0] - top).exp() / total;
        let best = (1..x.len()).max_by(|&a, &b| x[a].total_cmp(&x[b]))?;
        (leave > self.threshold).then_some(best - 1)
    }
}

impl Policy for Distilled {
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]) {
        let (guards, obs_dim) = (envs.guards(), envs.obs_dim());
        let per_env = guards * envs.act_dim();
        for (e, (world, out)) in envs.worlds().iter().zip(actions.chunks_exact_mut(per_env)).enumerate() {
            let mut team = shield_movements(world);
            if envs.is_active(e) {
                for (guard, movement) in team.iter_mut().enumerate() {
                    let at = (e * guards + guard) * obs_dim;
                    self.decisions += 1;
                    if let Some(k) = self.choice(&envs.observations()[at..at + obs_dim]) {
                        *movement = CANDIDATES[k];
                        self.departures += 1;
                    }
                }
            }
            write_team(&team, envs.act_dim(), out);
        }
    }
}

/// Plays the network at each threshold on validation episodes, and the threshold that scores
/// best there on the evaluation's episodes (seed 1000 unless `eval_seed` says otherwise);
/// prints each against `shield`, paired by episode.
pub fn eval(
    config: &Config,
    net: &Path,
    thresholds: &[f32],
    episodes: Option<u64>,
    eval_seed: Option<u64>,
) -> anyhow::Result<()> {
    anyhow::ensure!(!thresholds.is_empty(), "--threshold: give at least one");
    anyhow::ensure!(
        thresholds.iter().all(|t| (0.0..1.0).contains(t)),
        "--threshold must be in [0, 1), not {thresholds:?}"
    );
    let episodes = episodes.unwrap_or(EVAL_EPISODES);
    anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
    let obs_dim = config.scenario.obs_dim();
    // Read once, before any episode is played; each play sets its threshold and counts afresh.
    let mut policy = Distilled::load(net, obs_dim, 0.0)?;
    let mut play = |threshold: f32, seed: u64, base: &[EpisodeStats], what: &str| -> anyhow::Result<f64> {
        (policy.threshold, policy.decisions, policy.departures) = (threshold, 0, 0);
        let clock = std::time::Instant::now();
        let now = actor::eval::play_built(config, &mut policy, episodes, seed)?;
        println!(
            "{what}, threshold {threshold}: leaves shield on {:.2}% of decisions; {} against shield ({:.0} episodes/s)",
            100.0 * policy.departures as f64 / policy.decisions.max(1) as f64,
            paired(&now, base),
            episodes as f64 / clock.elapsed().as_secs_f64().max(1e-9)
        );
        Ok(now.iter().map(|e| e.return_mean).sum::<f64>() / now.len() as f64)
    };
    let shield_on =
        |seed| actor::eval::play_built(config, PolicySpec::Shield.build(config, 0)?.as_mut(), episodes, seed);
    let validation = shield_on(VALIDATION_SEED)?;
    let mut best = (f64::NEG_INFINITY, thresholds[0]);
    for &threshold in thresholds {
        let score = play(threshold, VALIDATION_SEED, &validation, "validation (seed 77,000)")?;
        if score > best.0 {
            best = (score, threshold);
        }
    }
    let eval_seed = eval_seed.unwrap_or(EVAL_SEED);
    play(best.1, eval_seed, &shield_on(eval_seed)?, &format!("evaluation (seed {eval_seed})"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::critic_check::write_safetensors;
    use std::sync::Arc;

    /// A one-layer network with these output biases and no weights: the same logits everywhere.
    fn constant_network(name: &str, obs_dim: usize, biases: Vec<f32>) -> std::path::PathBuf {
        let path =
            std::env::temp_dir().join(format!("bodyguard-distil-{name}-{}.safetensors", std::process::id()));
        let outputs = biases.len();
        let columns = vec![
            ("mean", vec![0.0; obs_dim], vec![obs_dim]),
            ("std", vec![1.0; obs_dim], vec![obs_dim]),
            ("l0.weight", vec![0.0; outputs * obs_dim], vec![outputs, obs_dim]),
            ("l0.bias", biases, vec![outputs]),
        ];
        write_safetensors(&path, &columns, "test").unwrap();
        path
    }

    #[test]
    fn a_network_that_keeps_shields_movement_plays_shield() {
        let config = Config::parse("").unwrap();
        let obs_dim = config.scenario.obs_dim();
        let mut biases = vec![0.0; 1 + CANDIDATES.len()];
        biases[0] = 5.0; // leaving gets 9 / (e⁵ + 9) ≈ 0.06
        let path = constant_network("keep", obs_dim, biases);
        let mut policy = Distilled::load(&path, obs_dim, 0.5).unwrap();
        let played = actor::eval::play_built(&config, &mut policy, 5, 7).unwrap();
        let shield =
            actor::eval::play_built(&config, PolicySpec::Shield.build(&config, 0).unwrap().as_mut(), 5, 7);
        for (a, b) in played.iter().zip(&shield.unwrap()) {
            assert_eq!((a.return_mean, a.residual_threat), (b.return_mean, b.residual_threat));
        }
        assert_eq!(policy.departures, 0);
        assert!(policy.decisions > 0);
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn a_network_sure_of_a_candidate_takes_it_everywhere() {
        let config = Config::parse("").unwrap();
        let obs_dim = config.scenario.obs_dim();
        let mut biases = vec![0.0; 1 + CANDIDATES.len()];
        biases[1 + 3] = 5.0;
        let path = constant_network("leave", obs_dim, biases);
        let mut policy = Distilled::load(&path, obs_dim, 0.5).unwrap();
        let envs = VecEnv::new(Arc::new(config.scenario.clone()), 2, 3, true);
        let mut actions = vec![0.0; 2 * envs.guards() * envs.act_dim()];
        policy.act(&envs, &mut actions);
        let mut expected = vec![0.0; envs.guards() * envs.act_dim()];
        write_team(&vec![CANDIDATES[3]; envs.guards()], envs.act_dim(), &mut expected);
        assert_eq!(actions, [expected.clone(), expected].concat());
        assert_eq!((policy.decisions, policy.departures), (6, 6));
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn a_network_for_another_observation_is_refused() {
        let config = Config::parse("").unwrap();
        let obs_dim = config.scenario.obs_dim();
        let path = constant_network("other", obs_dim + 1, vec![0.0; 1 + CANDIDATES.len()]);
        let error = Distilled::load(&path, obs_dim, 0.5).err().unwrap().to_string();
        assert!(error.contains("the scenario's have"), "{error}");
        let wrong_outputs = constant_network("outputs", obs_dim, vec![0.0; 3]);
        let error = Distilled::load(&wrong_outputs, obs_dim, 0.5).err().unwrap().to_string();
        assert!(error.contains("outputs, expected"), "{error}");
        for p in [path, wrong_outputs] {
            std::fs::remove_file(p).unwrap();
        }
    }
}
