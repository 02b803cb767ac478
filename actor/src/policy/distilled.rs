//! `distilled:NET[@THRESHOLD]`: a network that imitates the planner's decisions, acting on each
//! bodyguard's own observation (docs/results/notes.md, hypothesis 23).
//!
//! `learner/analysis/planner_distil.py` fits it, from `learner planner-dump`'s states, as a
//! classifier over "keep shield's movement" and the planner's candidates. Each bodyguard keeps
//! shield's movement unless the network puts more than the threshold on leaving it, and then
//! takes the candidate it rates highest. The network is read from the script's safetensors file
//! (`mean`, `std`, then layers `l0`, `l1`, … with ReLU between) and applied in plain Rust, one
//! bodyguard at a time, so actors run it without libtorch.

use super::planner::{shield_movements, write_team, CANDIDATES};
use super::shield::movement_of;
use super::Policy;
use crate::tensor_file::floats;
use crate::vec_env::VecEnv;
use anyhow::Context as _;
use safetensors::SafeTensors;
use std::path::Path;

/// The threshold that validation chose for every network fitted so far (hypothesis 23).
pub const DEFAULT_THRESHOLD: f32 = 0.8;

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
                let z = flush(b + dot(row, input));
                if relu {
                    z.max(0.0)
                } else {
                    z
                }
            })
            .collect()
    }
}

/// `x`, or 0 where it is subnormal. Weight decay leaves thousands of a fitted network's weights
/// below `f32::MIN_POSITIVE`, and arithmetic on subnormals is some hundred times slower on x86;
/// they are worth nothing to a logit.
fn flush(x: f32) -> f32 {
    if x.is_subnormal() {
        0.0
    } else {
        x
    }
}

/// `Σ aᵢbᵢ` in eight running sums: a single sum is a chain of dependent additions that the
/// compiler may not reorder into vector lanes (eight sums halved the network's time).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    const LANES: usize = 8;
    let (a8, b8) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = a8.remainder().iter().zip(b8.remainder()).map(|(x, y)| x * y).sum();
    let mut sums = [0f32; LANES];
    for (x, y) in a8.zip(b8) {
        for lane in 0..LANES {
            sums[lane] += x[lane] * y[lane];
        }
    }
    sums.iter().sum::<f32>() + tail
}

/// The fitted classifier: standardisation, then ReLU layers; logit 0 is "keep shield's
/// movement", logit `1 + k` is `CANDIDATES[k]`.
pub struct Distilled {
    mean: Vec<f32>,
    std: Vec<f32>,
    layers: Vec<Dense>,
    pub threshold: f32,
    /// Bodyguard-steps of episodes still playing, and those where it left shield's movement.
    pub decisions: u64,
    pub departures: u64,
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
            let read = |key: String, shape: &[usize]| -> anyhow::Result<Vec<f32>> {
                Ok(floats(&file, &key, shape).with_context(layer)?.iter().map(|&v| flush(v)).collect())
            };
            let bias = read(format!("{name}.bias"), &[outputs])?;
            let weight = read(format!("{name}.weight"), &[outputs, inputs])?;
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

    /// The share of decisions so far that left shield's movement.
    pub fn departure_share(&self) -> f64 {
        self.departures as f64 / self.decisions.max(1) as f64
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
            // A world that observes shield's advice has planned this state already.
            let mut team = match world.shield_plan() {
                Some(plan) => plan.forces.iter().map(|&f| movement_of(f, world.scenario())).collect(),
                None => shield_movements(world),
            };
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

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::policy::PolicySpec;
    use crate::tensor_file::write_columns;
    use proto::config::Config;
    use std::sync::Arc;

    /// A one-layer network with these output biases and no weights: the same logits everywhere.
    pub(crate) fn constant_network(name: &str, obs_dim: usize, biases: Vec<f32>) -> std::path::PathBuf {
        let path =
            std::env::temp_dir().join(format!("bodyguard-distil-{name}-{}.safetensors", std::process::id()));
        let outputs = biases.len();
        let columns = vec![
            ("mean", vec![0.0; obs_dim], vec![obs_dim]),
            ("std", vec![1.0; obs_dim], vec![obs_dim]),
            ("l0.weight", vec![0.0; outputs * obs_dim], vec![outputs, obs_dim]),
            ("l0.bias", biases, vec![outputs]),
        ];
        write_columns(&path, &columns, "test").unwrap();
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
        let played = crate::eval::play_built(&config, &mut policy, 5, 7).unwrap();
        let shield =
            crate::eval::play_built(&config, PolicySpec::Shield.build(&config, 0).unwrap().as_mut(), 5, 7);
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
        assert_eq!(policy.departure_share(), 1.0);
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn the_dot_product_of_any_length_is_exact_on_small_integers() {
        for n in [0, 1, 7, 8, 9, 71, 256] {
            let a: Vec<f32> = (0..n).map(|i| (i % 5) as f32 - 2.0).collect();
            let b: Vec<f32> = (0..n).map(|i| (i % 3) as f32).collect();
            assert_eq!(dot(&a, &b), a.iter().zip(&b).map(|(x, y)| x * y).sum::<f32>(), "length {n}");
        }
    }

    #[test]
    fn subnormal_values_are_flushed_and_normal_ones_kept() {
        assert_eq!(flush(1e-42), 0.0);
        assert_eq!(flush(-1e-42), 0.0);
        assert_eq!(flush(f32::MIN_POSITIVE), f32::MIN_POSITIVE);
        assert_eq!(flush(-0.5), -0.5);
    }

    #[test]
    fn the_spec_names_a_network_and_an_optional_threshold() {
        let config = Config::parse("").unwrap();
        let path = constant_network("spec", config.scenario.obs_dim(), vec![0.0; 1 + CANDIDATES.len()]);
        let shown = path.display().to_string();
        let spec = PolicySpec::parse(&format!("distilled:{shown}")).unwrap();
        assert_eq!(spec, PolicySpec::Distilled { net: path.clone(), threshold: DEFAULT_THRESHOLD });
        assert_eq!(spec.name(), format!("distilled:{shown}@0.8"));
        let spec = PolicySpec::parse(&format!("distilled:{shown}@0.5")).unwrap();
        assert_eq!(spec, PolicySpec::Distilled { net: path.clone(), threshold: 0.5 });
        assert!(spec.build(&config, 0).is_ok());
        let at_sign = constant_network("at@sign", config.scenario.obs_dim(), vec![0.0; 1 + CANDIDATES.len()]);
        let spec = PolicySpec::parse(&format!("distilled:{}", at_sign.display())).unwrap();
        assert_eq!(spec, PolicySpec::Distilled { net: at_sign.clone(), threshold: DEFAULT_THRESHOLD });
        std::fs::remove_file(at_sign).unwrap();
        for (bad, says) in [
            (format!("distilled:{shown}@1.5"), "in [0, 1)"),
            (format!("distilled:{shown}@high"), "not a number"),
            ("distilled:/no/such/net.safetensors".to_string(), "no network file"),
        ] {
            let error = PolicySpec::parse(&bad).unwrap_err();
            assert!(error.contains(says), "{bad}: {error}");
        }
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
