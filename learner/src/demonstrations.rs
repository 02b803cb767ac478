//! What the actors' cloning term imitates (`[maddpg] cloning_weight`), in one buffer of
//! `(observation, action)` pairs beside the replay buffer:
//! - demonstrations: episodes a scripted team (`[learner] demonstration_policy`, `shield` by
//!   default) plays in the learner's own worlds before training starts, through the same
//!   rollout and batching code as actors; they also go into the replay buffer like any
//!   experience, as the run's first episodes;
//! - labels: the states actors visit, labelled by their `[actor] label_policy` with what it
//!   would have done there (DAgger), which arrive with the transitions (`Trainer::ingest`).
//!
//! A resumed run plays its demonstrations again (the same seed gives the same episodes) to
//! refill this buffer only; labels refill it as actors send them.

use crate::settings::LearnerSettings;
use crate::trainer::Trainer;
use actor::experience::BatchBuilder;
use actor::policy::{Policy, PolicySpec};
use actor::rng::mix;
use actor::rollout::Rollout;
use actor::vec_env::VecEnv;
use proto::config::Config;
use proto::wire::TransitionBatch;
use std::sync::Arc;

/// The team `[learner] demonstration_policy` names, built for `config`.
pub(crate) fn demonstrating_team(
    config: &Config,
    settings: &LearnerSettings,
    seed: u64,
) -> anyhow::Result<Box<dyn Policy>> {
    let name = &settings.demonstration_policy;
    let spec = PolicySpec::parse(name).map_err(|e| anyhow::anyhow!("[learner] demonstration_policy: {e}"))?;
    anyhow::ensure!(
        spec.guards_present(),
        "[learner] demonstration_policy must be a team of bodyguards, got {name:?}"
    );
    spec.build(config, seed)
}

/// Plays `demonstration_episodes` with the demonstrating team, into the trainer's
/// demonstrations (`[learner] demonstration_capacity`, which labels share). On a fresh run
/// they are also ingested.
pub fn play(trainer: &mut Trainer) -> anyhow::Result<()> {
    let episodes = trainer.settings.demonstration_episodes;
    if episodes == 0 {
        return Ok(());
    }
    let config = trainer.config.clone();
    let seed = mix(config.run.seed, 0xde_70);
    let mut team = demonstrating_team(&config, &trainer.settings, seed)?;
    let mut rollout =
        Rollout::new(VecEnv::new(Arc::new(config.scenario.clone()), config.actor.envs, seed, true));
    let mut builder = BatchBuilder::new("demonstrations", &rollout);
    let mut demonstrations = trainer.new_demonstrations()?;
    let fresh = trainer.episodes() == 0 && trainer.inserted() == 0;
    let (mut played, mut seq) = (0u64, 0u64);
    while played < episodes {
        rollout.step(team.as_mut());
        builder.record(&rollout, 0, None);
        let batch = builder.take(seq, demonstrations.inserted() + builder.len() as u64);
        seq += 1;
        played += batch.episodes.len() as u64;
        demonstrations.insert_batch(&batch)?;
        if fresh {
            trainer.ingest(&batch)?;
        }
    }
    tracing::info!(episodes = played, transitions = demonstrations.len(), team = %trainer.settings.demonstration_policy, "demonstrations played");
    trainer.demonstrations = Some(demonstrations);
    Ok(())
}

/// `batch`'s transitions with their labels (`[actor] label_policy`) as the actions.
pub fn labelled(batch: &TransitionBatch) -> TransitionBatch {
    let mut labelled = batch.clone();
    labelled.actions = std::mem::take(&mut labelled.labels);
    labelled
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::settings::LearnerSettings;
    use proto::config::Config;

    fn played(name: &str, learner: &str) -> usize {
        let toml = format!(
            "[run]\nepisodes = 10\n[actor]\nenvs = 4\n[learner]\ndemonstration_episodes = 4\n{learner}"
        );
        let config = Config::parse(&toml).unwrap();
        let settings = LearnerSettings::from_config(&config).unwrap();
        let dir =
            std::env::temp_dir().join(format!("bodyguard-demonstrations-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut trainer = Trainer::new(config, settings, &dir).unwrap();
        play(&mut trainer).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        trainer.demonstrations.as_ref().map_or(0, |d| d.len())
    }

    #[test]
    fn the_cloning_buffer_keeps_at_most_its_capacity() {
        // 4 episodes of 25 steps: 100 transitions, all kept by default, the newest 30 with a cap.
        assert_eq!(played("all", ""), 100);
        assert_eq!(played("capped", "demonstration_capacity = 30\n"), 30);
    }
}
