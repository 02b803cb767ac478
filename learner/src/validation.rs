//! Choosing the policy a run delivers by validation (`[learner] validation_episodes`): every
//! `validate_every_rounds` rounds the learner plays the policy it would deliver on a fixed set
//! of validation episodes and keeps the one with the best return under the paper's reward
//! (`[scenario.reward]`, the judge). A round moves the actor by one minibatch's gradient and a
//! run can drift away from its best team late; a policy chosen on these episodes is judged on
//! others (`actor eval`'s seed is not the validation seed), so the choice does not flatter it.
//!
//! The policy training starts from is scored before the first round: after pretraining on a
//! teacher's demonstrations that is the teacher's team, so a run delivers its training's result
//! only where that beat the team it started as.
//!
//! The best policy so far lives in the run directory (`validated-policy.bin` and
//! `validated.json`), so a resumed run keeps choosing among every policy the run has made,
//! including one scored after the checkpoint it resumed from, before the run stopped.

use crate::trainer::RunDir;
use actor::eval::{play_built, MetricSummary};
use actor::policy::mlp::{Exploration, MlpPolicy};
use anyhow::Context as _;
use proto::config::Config;
use proto::wire::PolicyWeights;
use serde::{Deserialize, Serialize};

/// A policy's figures on the validation episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Score {
    /// Update rounds the policy had.
    pub rounds: u64,
    /// Mean return under `[scenario.reward]`, the figure the choice is made on.
    pub return_mean: f64,
    pub residual_threat: f64,
    /// Validation episodes played: a score on another number of them is not comparable.
    pub episodes: u64,
}

/// The validation episodes, and the best policy scored on them so far.
pub struct Validation {
    episodes: u64,
    every_rounds: u64,
    seed: u64,
    best: Option<(Score, PolicyWeights)>,
    /// Every score of this process, in order.
    history: Vec<Score>,
}

impl Validation {
    /// From `[learner]`; `None` when `validation_episodes` is 0. Picks up the best policy a
    /// resumed run already chose in `run_dir`.
    pub fn open(
        config: &Config,
        episodes: u64,
        every_rounds: u64,
        run_dir: &RunDir,
    ) -> anyhow::Result<Option<Self>> {
        if episodes == 0 {
            return Ok(None);
        }
        let seed = actor::rng::mix_str(config.run.seed, "learner/validation");
        let mut validation = Validation { episodes, every_rounds, seed, best: None, history: Vec::new() };
        let (score_path, policy_path) = (run_dir.validated_score(), run_dir.validated_policy());
        if score_path.is_file() && policy_path.is_file() {
            let text = std::fs::read_to_string(&score_path)
                .with_context(|| format!("cannot read {}", score_path.display()))?;
            let score: Score = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a validation score", score_path.display()))?;
            let weights = actor::policy::mlp::load_weights(&policy_path, config)?;
            anyhow::ensure!(
                weights.version == score.rounds,
                "{} scores round {} but {} holds round {}: remove both to choose afresh",
                score_path.display(),
                score.rounds,
                policy_path.display(),
                weights.version
            );
            if score.episodes == episodes {
                validation.best = Some((score, weights));
            } else {
                tracing::warn!(
                    "{} was scored on {} validation episodes, not {episodes}: choosing afresh",
                    score_path.display(),
                    score.episodes
                );
            }
        }
        Ok(Some(validation))
    }

    /// Whether the policy after `rounds` rounds is due a validation.
    pub fn due(&self, rounds: u64) -> bool {
        rounds > 0 && rounds.is_multiple_of(self.every_rounds) && !self.scored(rounds)
    }

    /// Whether the policy after `rounds` rounds has been scored.
    pub fn scored(&self, rounds: u64) -> bool {
        self.history.last().is_some_and(|s| s.rounds == rounds)
    }

    /// Every score of this process, in order (a resumed run's earlier ones are not here).
    pub fn history(&self) -> &[Score] {
        &self.history
    }

    /// Plays `weights` (greedy, as evaluation does) on the validation episodes; keeps it, in
    /// memory and in `run_dir`, if it beats the best so far. Returns its score.
    pub fn score(
        &mut self,
        config: &Config,
        weights: &PolicyWeights,
        run_dir: &RunDir,
    ) -> anyhow::Result<Score> {
        let mut policy = MlpPolicy::new(weights, &config.scenario, &config.policy, Exploration::Greedy)?;
        let played = play_built(config, &mut policy, self.episodes, self.seed)?;
        let mean = |f: fn(&actor::world::EpisodeStats) -> f64| {
            MetricSummary::of(&played.iter().map(f).collect::<Vec<_>>()).mean
        };
        let score = Score {
            rounds: weights.version,
            return_mean: mean(|e| e.return_mean),
            residual_threat: mean(|e| e.residual_threat),
            episodes: self.episodes,
        };
        self.history.push(score);
        let best = self.best.as_ref().is_none_or(|(b, _)| score.return_mean > b.return_mean);
        if best {
            // Each file whole or not at all; `open` refuses a policy and a score that disagree.
            let bytes = proto::envelope::encode(weights, config.fingerprint());
            write_whole(&run_dir.validated_policy(), &bytes)?;
            write_whole(&run_dir.validated_score(), serde_json::to_string(&score)?.as_bytes())?;
            self.best = Some((score, weights.clone()));
        }
        let chosen = self.best.as_ref().map(|(b, _)| b.rounds).unwrap_or(score.rounds);
        tracing::info!(
            rounds = score.rounds,
            r#return = format!("{:.4}", score.return_mean),
            residual_threat = format!("{:.4}", score.residual_threat),
            chosen,
            "validation on {} episodes",
            self.episodes
        );
        Ok(score)
    }

    /// The best policy scored so far, and its score.
    pub fn best(&self) -> Option<&(Score, PolicyWeights)> {
        self.best.as_ref()
    }
}

/// Writes `bytes` to a sibling temporary file, then renames it over `path`.
pub(crate) fn write_whole(path: &std::path::Path, bytes: &[u8]) -> anyhow::Result<()> {
    let partial = path.with_extension("partial");
    std::fs::write(&partial, bytes).with_context(|| format!("cannot write {}", partial.display()))?;
    std::fs::rename(&partial, path).with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::maddpg::Maddpg;
    use crate::settings::LearnerSettings;
    use crate::trainer::Trainer;
    use std::sync::atomic::AtomicBool;

    fn scratch(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("bodyguard-validation-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// Of two policies the better on the validation episodes is kept, whatever the order, and
    /// a resumed run finds it again.
    #[test]
    fn the_better_policy_is_kept_and_survives_a_resume() {
        let config = Config::parse("").unwrap();
        let dir = RunDir(scratch("kept"));
        let policies: Vec<PolicyWeights> = (1..=2)
            .map(|seed| Maddpg::new(&Default::default(), &config.scenario, seed, tch::Device::Cpu).unwrap())
            .map(|learner| learner.export_trained(7))
            .collect();
        let mut validation = Validation::open(&config, 6, 10, &dir).unwrap().expect("on");
        let scores: Vec<Score> =
            policies.iter().map(|p| validation.score(&config, p, &dir).unwrap()).collect();
        assert_ne!(scores[0].return_mean, scores[1].return_mean, "two different policies scored the same");
        let better = if scores[0].return_mean > scores[1].return_mean { 0 } else { 1 };
        let (score, weights) = validation.best().expect("a best");
        assert_eq!((score, weights), (&scores[better], &policies[better]));
        let resumed = Validation::open(&config, 6, 10, &dir).unwrap().expect("on");
        assert_eq!(resumed.best(), validation.best());
        assert!(Validation::open(&config, 0, 10, &dir).unwrap().is_none(), "0 episodes is off");
        let other = Validation::open(&config, 5, 10, &dir).unwrap().expect("on");
        assert!(other.best().is_none(), "a score on 6 episodes carried over to 5");
        // A score that does not belong to the policy beside it is a one-line error.
        let mut torn = *score;
        torn.rounds += 1;
        std::fs::write(dir.validated_score(), serde_json::to_string(&torn).unwrap()).unwrap();
        let err = Validation::open(&config, 6, 10, &dir).err().expect("refused").to_string();
        assert!(err.contains("remove both"), "{err}");
        let _ = std::fs::remove_dir_all(&dir.0);
    }

    /// A run with validation scores the first, every `validate_every_rounds`-th and the last
    /// policy, and delivers the best of them.
    #[test]
    fn a_validated_run_delivers_the_chosen_policy() {
        let toml = "[run]\nepisodes = 12\n[actor]\nenvs = 4\n\
            [maddpg]\nwarmup_transitions = 100\nbatch_size = 32\nenv_steps_per_round = 10\n\
            [learner]\nvalidation_episodes = 4\nvalidate_every_rounds = 6\n";
        let config = Config::parse(toml).unwrap();
        let settings = LearnerSettings::from_config(&config).unwrap();
        let dir = scratch("run");
        let mut trainer = Trainer::new(config, settings, &dir).unwrap();
        crate::in_process::train(&mut trainer, crate::in_process::Report::Quiet, &AtomicBool::new(false))
            .unwrap();
        let delivered = trainer.write_policy(false).unwrap();
        let run = RunDir(dir.clone());
        assert_eq!(std::fs::read(&delivered).unwrap(), std::fs::read(run.validated_policy()).unwrap());
        let score: Score =
            serde_json::from_str(&std::fs::read_to_string(run.validated_score()).unwrap()).unwrap();
        let history = trainer.validation_history();
        let rounds: Vec<u64> = history.iter().map(|s| s.rounds).collect();
        let mut expected: Vec<u64> = (0..=trainer.rounds()).step_by(6).collect();
        if !trainer.rounds().is_multiple_of(6) {
            expected.push(trainer.rounds());
        }
        assert_eq!(rounds, expected, "the first, every sixth and the last round are scored");
        let top = history.iter().map(|s| s.return_mean).fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(score.return_mean, top, "the delivered policy is not the best scored");
        assert!(history.contains(&score));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
