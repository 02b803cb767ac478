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
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Trains until the configured number of episodes has finished, or `stop` is raised.
pub fn train(trainer: &mut Trainer, show_progress: bool, stop: &AtomicBool) -> anyhow::Result<()> {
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
    let mut progress = show_progress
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
    }
    if let Some(p) = progress.as_mut() {
        p.finish(trainer.episodes(), &status(trainer));
    }
    Ok(())
}

/// The progress line's tail: rounds and the latest losses.
pub fn status(trainer: &Trainer) -> String {
    let (critic, actor) = trainer.losses();
    let loss = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    format!("rounds {} critic {} actor {}", trainer.rounds(), loss(critic), loss(actor))
}
