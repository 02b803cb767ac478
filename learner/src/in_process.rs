//! `learner train --in-process`: the learner steps its own worlds, through the same rollout,
//! batching and insertion code an actor and the distributed learner use, and trains on the
//! reference schedule exactly: after every environment step, the rounds that became due run,
//! and the next step acts with the updated policy. Deterministic for a seed: the debugging
//! mode, and the way to check the algorithm apart from the transport.

use crate::trainer::Trainer;
use actor::experience::{BatchBuilder, Labeller};
use actor::policy::mlp::{Exploration, MlpPolicy};
use actor::progress::Progress;
use actor::rng::{mix, Rng};
use actor::rollout::Rollout;
use actor::vec_env::VecEnv;
use rand::SeedableRng;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// How a training run shows its progress.
#[derive(Clone, Copy)]
pub enum Report<'a> {
    /// Not at all (tests).
    Quiet,
    /// Its own bar on a terminal, or a periodic line with rate and ETA.
    Own,
    /// Adds the episodes it finishes to a count that its caller reports: `learner experiment`
    /// trains several runs at once, and one line over all of them reads better than several
    /// bars fighting over the terminal.
    Into(&'a AtomicU64),
}

/// Trains until the configured number of episodes has finished, or `stop` is raised.
pub fn train(trainer: &mut Trainer, report: Report, stop: &AtomicBool) -> anyhow::Result<()> {
    // Episodes of a resumed run were reported by the run that played them; the demonstrations
    // of a fresh one are episodes of its budget, so they count.
    let mut reported = trainer.episodes();
    trainer.play_demonstrations()?;
    let config = trainer.config.clone();
    let scenario = Arc::new(config.scenario.clone());
    // Streams distinct from the learner's own, and from any remote actor's.
    let seed = mix(config.run.seed, 0x1f_0c_a1);
    let envs = VecEnv::new(Arc::clone(&scenario), config.actor.envs, mix(seed, trainer.episodes()), true);
    let mut rollout = Rollout::new(envs);
    let rng = Rng::seed_from_u64(mix(seed, 1 + trainer.rounds()));
    let exploration = Exploration::Gumbel { rng, scale: config.actor.exploration_noise };
    let mut policy = MlpPolicy::new(&trainer.export(), &scenario, &config.policy, exploration)?;
    let mut builder = BatchBuilder::new("in-process", &rollout);
    let mut labeller = Labeller::from_config(&config, rollout.envs(), mix(seed, 0x1a_be1))?;
    let target = config.run.episodes;
    let mut progress = matches!(report, Report::Own)
        .then(|| Progress::new("train (in-process)", target, "episodes").resumed_at(trainer.episodes()));
    let mut seq = 0u64;
    while !trainer.done() && !stop.load(Ordering::SeqCst) {
        if let Some(labeller) = labeller.as_mut() {
            labeller.label(rollout.envs());
        }
        rollout.step(&mut policy);
        builder.record(&rollout, policy.version(), labeller.as_ref().map(Labeller::labels));
        let sent = trainer.inserted() + builder.len() as u64;
        trainer.ingest(&builder.take(seq, sent))?;
        seq += 1;
        if trainer.train_due(u64::MAX)? > 0 {
            policy.set_weights(&trainer.export(), &scenario)?;
        }
        if let Some(p) = progress.as_mut() {
            p.set(trainer.episodes(), || status(trainer));
        }
        if let Report::Into(count) = report {
            // The last step can finish more episodes than the budget has left (several envs
            // can end an episode on the same step); the count is of the budget.
            let now = trainer.episodes().min(target);
            count.fetch_add(now.saturating_sub(reported), Ordering::Relaxed);
            reported = reported.max(now);
        }
    }
    if let Some(p) = progress.as_mut() {
        p.finish(trainer.episodes(), &status(trainer));
    }
    Ok(())
}

/// The progress line's tail: rounds, the latest losses and, where a schedule moves it, this
/// round's trained threat weight.
pub fn status(trainer: &Trainer) -> String {
    let (critic, actor) = trainer.losses();
    let loss = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    let mut line = format!("rounds {} critic {} actor {}", trainer.rounds(), loss(critic), loss(actor));
    if trainer.maddpg.config().train_threat_weight_initial.is_some() {
        line += &format!(" threat x{:.2}", trainer.maddpg.train_threat_weight());
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::settings::LearnerSettings;
    use proto::config::Config;

    /// A run reporting into a shared count adds exactly its budget, demonstrations included,
    /// although its last step finishes more episodes than the budget has left.
    #[test]
    fn a_run_reports_its_budget_of_episodes_into_a_shared_count() {
        let toml = "[run]\nepisodes = 10\n[actor]\nenvs = 4\n[learner]\ndemonstration_episodes = 4\n\
            [maddpg]\nwarmup_transitions = 100\nbatch_size = 32\nenv_steps_per_round = 10\n";
        let config = Config::parse(toml).unwrap();
        let settings = LearnerSettings::from_config(&config).unwrap();
        let dir = std::env::temp_dir().join(format!("bodyguard-in-process-report-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut trainer = Trainer::new(config, settings, &dir).unwrap();
        let count = AtomicU64::new(5);
        train(&mut trainer, Report::Into(&count), &AtomicBool::new(false)).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        let played = trainer.episodes();
        assert!(played > 10, "4 envs end more than the budget: {played}");
        assert_eq!(count.load(Ordering::Relaxed), 5 + 10);
    }

    /// A user watching a scheduled run sees the weight it trains on now, not only the rounds.
    #[test]
    fn the_progress_line_shows_a_scheduled_threat_weight() {
        let line = |maddpg: &str| {
            let config = Config::parse(&format!("[run]\nepisodes = 10\n[maddpg]\n{maddpg}")).unwrap();
            let settings = LearnerSettings::from_config(&config).unwrap();
            let dir = std::env::temp_dir().join(format!(
                "bodyguard-status-{}-{}",
                maddpg.len(),
                std::process::id()
            ));
            let _ = std::fs::remove_dir_all(&dir);
            let line = status(&Trainer::new(config, settings, &dir).unwrap());
            let _ = std::fs::remove_dir_all(&dir);
            line
        };
        let scheduled = line("train_threat_weight_initial = 6.0\ntrain_threat_schedule_rounds = 100\n");
        assert_eq!(scheduled, "rounds 0 critic - actor - threat x6.00");
        assert_eq!(line("train_threat_weight = 2.0\n"), "rounds 0 critic - actor -");
    }
}
