//! `learner episode-search`: can a trained team improve by random search over its weights,
//! judged by the returns of whole episodes?
//!
//! The critic's action slope is noise (docs/results/notes.md, hypothesis 15), and so is the
//! world's own per-step slope once one asks a smooth function to generalise it (hypotheses 17
//! and 18): the paper's reward is a step function of the bodyguards' positions. A change of
//! the weights, though, moves the team in every state at once, and the mean return of many
//! whole episodes is a smooth function of it even where each episode's is a step. This is
//! augmented random search (Mania et al. 2018, "V1-t"): each iteration draws `directions`
//! Gaussian directions δ over the chosen layers, plays the weights `θ ± σδ` on the same
//! `episodes` fresh episodes (common random numbers: the difference of a pair is then the
//! policy's, not the crowd's), and steps θ by `step / (b·σ_R) · Σ (R₊ − R₋) δ` over the `b`
//! directions whose better side scored best, where σ_R is the spread of those returns.
//! Every return is the paper's (`[scenario.reward]`), the judge's. Progress is scored on
//! validation episodes (seed 77,000); the result is scored once, at the end, on the
//! evaluation's 1,000 episodes (seed 1000), paired against where it started and against
//! `shield`.

use crate::closed_loop::{paired, EVAL_EPISODES, EVAL_SEED, VALIDATION_SEED};
use crate::critic_slope::{correlation, std};
use crate::slope_follow::score;
use actor::policy::mlp::{load_weights, Exploration, MlpPolicy};
use actor::policy::PolicySpec;
use actor::rng::{mix, Rng};
use actor::world::EpisodeStats;
use proto::config::Config;
use proto::wire::PolicyWeights;
use rand::{Rng as _, SeedableRng as _};
use std::path::Path;

/// Which weights the search moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Layers {
    /// Every bodyguard's output layer: the logits' readout of what the hidden layers compute.
    Last,
    /// Every weight and bias of every bodyguard's network.
    All,
}

/// What `episode-search` does, beside the run it starts from.
#[derive(Debug, Clone, clap::Args)]
pub struct Options {
    #[arg(long, default_value_t = 100)]
    pub iterations: u64,
    /// Directions drawn per iteration; each is played on both sides.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..))]
    pub directions: u64,
    /// How many of the best directions the step uses (0: all of them).
    #[arg(long, default_value_t = 0)]
    pub top: u64,
    /// Episodes each side of each direction is played on (the same ones for all).
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// The perturbation's size σ, in weight units.
    #[arg(long, default_value_t = 0.01)]
    pub sigma: f32,
    /// The step's size α, in weight units per unit of normalised return difference.
    #[arg(long, default_value_t = 0.005)]
    pub step: f32,
    #[arg(long, value_enum, default_value = "last")]
    pub layers: Layers,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Score on the validation episodes every this many iterations (0: never).
    #[arg(long, default_value_t = 20)]
    pub validate_every: u64,
    /// Also play every candidate on a second set of episodes, and report how well the two
    /// sets agree on each direction's difference (R₊ − R₋): the share of it that is the
    /// policy's and not the episodes'. Doubles the cost; the step uses the first set only.
    #[arg(long)]
    pub replicate: bool,
    /// Worker threads playing the candidates.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub threads: u64,
}

/// Episodes the progress is scored on (`closed_loop::VALIDATION_SEED`'s).
const VALIDATION_EPISODES: u64 = 1000;

/// Searches from the run in `run_dir` (its `config.toml` and `policy.bin`); writes the found
/// `policy.bin` to `out`.
pub fn search(run_dir: &Path, out: &Path, opt: &Options) -> anyhow::Result<()> {
    anyhow::ensure!(opt.sigma > 0.0 && opt.sigma.is_finite(), "--sigma must be positive, not {}", opt.sigma);
    anyhow::ensure!(opt.step > 0.0 && opt.step.is_finite(), "--step must be positive, not {}", opt.step);
    anyhow::ensure!(opt.top <= opt.directions, "--top must be at most --directions ({})", opt.directions);
    let config = actor::cli::load_config(&run_dir.join("config.toml"))?;
    let start = load_weights(&run_dir.join("policy.bin"), &config)?;
    std::fs::create_dir_all(out)?;
    let player = Player { config: &config, threads: opt.threads as usize };
    let mut theta = Searched::of(&start, opt.layers);
    let validation_start = player.mean_return(&start, VALIDATION_EPISODES, VALIDATION_SEED)?;
    eprintln!(
        "episode-search: {} weights searched; validation return at the start {validation_start:.4}",
        theta.values.len()
    );
    let clock = std::time::Instant::now();
    let mut agreement = (Vec::new(), Vec::new());
    for iteration in 0..opt.iterations {
        let mut rng = Rng::seed_from_u64(mix(opt.seed, iteration));
        let directions: Vec<Vec<f32>> =
            (0..opt.directions).map(|_| gaussian(&mut rng, theta.values.len())).collect();
        let candidates: Vec<PolicyWeights> = directions
            .iter()
            .flat_map(|d| [1.0f32, -1.0].map(|sign| theta.moved(d, sign * opt.sigma)))
            .collect();
        let seed = mix(opt.seed, (1 << 32) + iteration);
        let returns = player.mean_returns(&candidates, opt.episodes, seed)?;
        let pairs: Vec<(f64, f64)> = returns.chunks(2).map(|p| (p[0], p[1])).collect();
        if opt.replicate {
            let again =
                player.mean_returns(&candidates, opt.episodes, mix(opt.seed, (2 << 32) + iteration))?;
            agreement.0.extend(returns.chunks(2).map(|p| p[0] - p[1]));
            agreement.1.extend(again.chunks(2).map(|p| p[0] - p[1]));
        }
        let top = if opt.top == 0 { opt.directions } else { opt.top } as usize;
        let spread = theta.step(&directions, &pairs, top, opt.step);
        let elapsed = clock.elapsed().as_secs_f64();
        let eta = elapsed / (iteration + 1) as f64 * (opt.iterations - iteration - 1) as f64;
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        let sets = if opt.replicate { 2 } else { 1 };
        let episodes_played = (iteration + 1) * opt.directions * 2 * opt.episodes * sets;
        let mut line = format!(
            "episode-search: iteration {}/{}, candidates' return {mean:.4} (spread {spread:.4}); {:.0} episodes/s, ETA {eta:.0} s",
            iteration + 1,
            opt.iterations,
            episodes_played as f64 / elapsed.max(1e-9),
        );
        if opt.replicate {
            line += &format!(
                "; two episode sets agree on the differences: r = {:.3}",
                correlation(&agreement.0, &agreement.1)
            );
        }
        let last = iteration + 1 == opt.iterations;
        if last || (opt.validate_every > 0 && (iteration + 1) % opt.validate_every == 0) {
            let now = player.mean_return(&theta.weights, VALIDATION_EPISODES, VALIDATION_SEED)?;
            line += &format!("; validation return {now:.4} ({:+.4} on the start)", now - validation_start);
        }
        eprintln!("{line}");
    }
    let found = theta.weights.clone();
    let bytes = proto::envelope::encode(&found, config.fingerprint());
    std::fs::write(out.join("policy.bin"), bytes)?;
    let (now, before) = (score(&config, &found)?, score(&config, &start)?);
    let shield = actor::eval::play_episodes(&config, &PolicySpec::Shield, EVAL_EPISODES, EVAL_SEED, false)?;
    eprintln!("episode-search: on the evaluation's episodes, against the start: {}", paired(&now, &before));
    eprintln!("episode-search: on the evaluation's episodes, against shield: {}", paired(&now, &shield));
    Ok(())
}

/// The weights the search moves, as one vector, inside the whole policy they belong to.
struct Searched {
    weights: PolicyWeights,
    /// (agent, layer) of every array searched, in the order `values` holds them.
    arrays: Vec<(usize, usize)>,
    values: Vec<f32>,
}

impl Searched {
    fn of(weights: &PolicyWeights, layers: Layers) -> Searched {
        let mut arrays = Vec::new();
        for (agent, mlp) in weights.agents.iter().enumerate() {
            let first = match layers {
                Layers::Last => mlp.layers.len() - 1,
                Layers::All => 0,
            };
            arrays.extend((first..mlp.layers.len()).map(|layer| (agent, layer)));
        }
        let mut searched = Searched { weights: weights.clone(), arrays, values: Vec::new() };
        searched.values = searched.read(&searched.weights);
        searched
    }

    fn read(&self, weights: &PolicyWeights) -> Vec<f32> {
        let mut values = Vec::new();
        for &(agent, layer) in &self.arrays {
            let l = &weights.agents[agent].layers[layer];
            values.extend_from_slice(&l.weight);
            values.extend_from_slice(&l.bias);
        }
        values
    }

    /// The policy with the searched weights at `values`.
    fn with(&self, values: &[f32]) -> PolicyWeights {
        let mut weights = self.weights.clone();
        let mut at = 0;
        for &(agent, layer) in &self.arrays {
            let l = &mut weights.agents[agent].layers[layer];
            for array in [&mut l.weight.0, &mut l.bias.0] {
                let len = array.len();
                array.copy_from_slice(&values[at..at + len]);
                at += len;
            }
        }
        weights
    }

    /// The policy at θ + scale·direction.
    fn moved(&self, direction: &[f32], scale: f32) -> PolicyWeights {
        let values: Vec<f32> = self.values.iter().zip(direction).map(|(v, d)| v + scale * d).collect();
        self.with(&values)
    }

    /// One step of augmented random search from each direction's pair of mean returns
    /// (`+σ` side, `−σ` side); returns σ_R, the spread the step was normalised by.
    fn step(&mut self, directions: &[Vec<f32>], pairs: &[(f64, f64)], top: usize, size: f32) -> f64 {
        let mut order: Vec<usize> = (0..pairs.len()).collect();
        order.sort_by(|&a, &b| {
            let best = |i: usize| pairs[i].0.max(pairs[i].1);
            best(b).total_cmp(&best(a))
        });
        let used = &order[..top.min(order.len())];
        let returns: Vec<f64> = used.iter().flat_map(|&i| [pairs[i].0, pairs[i].1]).collect();
        let spread = std(&returns).max(1e-9);
        let scale = size as f64 / (used.len() as f64 * spread);
        for &i in used {
            let weight = ((pairs[i].0 - pairs[i].1) * scale) as f32;
            self.values.iter_mut().zip(&directions[i]).for_each(|(v, d)| *v += weight * d);
        }
        self.weights = self.with(&self.values);
        spread
    }
}

/// `n` draws of a standard normal.
fn gaussian(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.sample(rand_distr::StandardNormal)).collect()
}

/// Plays policies greedily on fixed episodes, spread over threads.
struct Player<'a> {
    config: &'a Config,
    threads: usize,
}

impl Player<'_> {
    fn episodes(
        &self,
        weights: &PolicyWeights,
        episodes: u64,
        seed: u64,
    ) -> anyhow::Result<Vec<EpisodeStats>> {
        let c = self.config;
        let mut policy = MlpPolicy::new(weights, &c.scenario, &c.policy, Exploration::Greedy)?;
        actor::eval::play_built(c, &mut policy, episodes, seed)
    }

    fn mean_return(&self, weights: &PolicyWeights, episodes: u64, seed: u64) -> anyhow::Result<f64> {
        let played = self.episodes(weights, episodes, seed)?;
        Ok(played.iter().map(|e| e.return_mean).sum::<f64>() / played.len() as f64)
    }

    /// Each candidate's mean return on the same episodes.
    fn mean_returns(
        &self,
        candidates: &[PolicyWeights],
        episodes: u64,
        seed: u64,
    ) -> anyhow::Result<Vec<f64>> {
        let chunk = candidates.len().div_ceil(self.threads);
        std::thread::scope(|scope| {
            let workers: Vec<_> = candidates
                .chunks(chunk)
                .map(|share| {
                    scope.spawn(move || {
                        share
                            .iter()
                            .map(|w| self.mean_return(w, episodes, seed))
                            .collect::<anyhow::Result<Vec<f64>>>()
                    })
                })
                .collect();
            let mut returns = Vec::with_capacity(candidates.len());
            for worker in workers {
                returns.extend(worker.join().expect("a search worker panicked")?);
            }
            Ok(returns)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::wire::{Layer, MlpWeights};

    fn weights(widths: &[usize]) -> PolicyWeights {
        let layer = |w: &[usize]| Layer {
            inputs: w[0] as u32,
            outputs: w[1] as u32,
            weight: vec![0.5; w[0] * w[1]].into(),
            bias: vec![0.25; w[1]].into(),
        };
        let mlp = || MlpWeights { layers: widths.windows(2).map(layer).collect() };
        PolicyWeights { version: 3, agents: vec![mlp(), mlp()] }
    }

    #[test]
    fn the_last_layers_are_searched_and_the_rest_kept() {
        let start = weights(&[4, 3, 2]);
        let searched = Searched::of(&start, Layers::Last);
        assert_eq!(searched.values.len(), 2 * (3 * 2 + 2));
        let moved = searched.with(&vec![-1.0; searched.values.len()]);
        for (a, b) in moved.agents.iter().zip(&start.agents) {
            assert_eq!(a.layers[0], b.layers[0], "a hidden layer moved");
            assert!(a.layers[1].weight.iter().chain(a.layers[1].bias.iter()).all(|&v| v == -1.0));
        }
        assert_eq!(Searched::of(&start, Layers::All).values.len(), 2 * (4 * 3 + 3 + 3 * 2 + 2));
        assert_eq!(searched.with(&searched.values), start, "reading and writing back is exact");
    }

    #[test]
    fn steps_climb_a_known_objective() {
        // The mean return's stand-in: −|θ − 1|², measured exactly on both sides of each pair.
        let objective = |v: &[f32]| -v.iter().map(|&x| (x as f64 - 1.0).powi(2)).sum::<f64>();
        let mut searched = Searched::of(&weights(&[3, 2]), Layers::All);
        let distance = |s: &Searched| -objective(&s.values);
        let before = distance(&searched);
        let mut rng = Rng::seed_from_u64(5);
        let sigma = 0.05;
        for _ in 0..200 {
            let directions: Vec<Vec<f32>> =
                (0..8).map(|_| gaussian(&mut rng, searched.values.len())).collect();
            let side = |d: &[f32], s: f32| -> f64 {
                objective(&searched.values.iter().zip(d).map(|(v, x)| v + s * x).collect::<Vec<_>>())
            };
            let pairs: Vec<(f64, f64)> =
                directions.iter().map(|d| (side(d, sigma), side(d, -sigma))).collect();
            searched.step(&directions, &pairs, 4, 0.02);
        }
        assert!(distance(&searched) < 0.05 * before, "{before} → {}", distance(&searched));
        assert_eq!(searched.weights, searched.with(&searched.values), "the policy follows the values");
    }
}
