//! Turning rollout steps into `TransitionBatch`es: what an actor publishes, and what the
//! in-process trainer inserts, through the same code.

use crate::rollout::Rollout;
use crate::world::EpisodeStats;
use proto::wire::{EpisodeSummary, TransitionBatch};

/// Collects the steps of a rollout into one batch. Consecutive steps of an env share the
/// observation row between them, so a batch of `S` steps of `E` envs holds about `E·(S + 1)`
/// observation rows, not `2·E·S`.
pub struct BatchBuilder {
    batch: TransitionBatch,
    /// Per env: the row holding its current observation, if this batch has one.
    current_row: Vec<Option<u32>>,
}

impl From<&EpisodeStats> for EpisodeSummary {
    fn from(s: &EpisodeStats) -> EpisodeSummary {
        EpisodeSummary {
            steps: s.steps,
            residual_threat: s.residual_threat,
            total_threat: s.total_threat,
            return_mean: s.return_mean,
            ring_violations: s.ring_violations,
            contacts: s.contacts,
            goal_reached: s.goal_reached,
        }
    }
}

impl BatchBuilder {
    pub fn new(actor: &str, rollout: &Rollout) -> BatchBuilder {
        let envs = rollout.envs();
        let batch = TransitionBatch {
            actor: actor.into(),
            agents: envs.guards() as u32,
            obs_dim: envs.obs_dim() as u32,
            act_dim: envs.act_dim() as u32,
            ..TransitionBatch::default()
        };
        BatchBuilder { batch, current_row: vec![None; envs.len()] }
    }

    fn push_row(&mut self, obs: &[f32]) -> u32 {
        let row = (self.batch.observations.len() / obs.len()) as u32;
        self.batch.observations.0.extend_from_slice(obs);
        row
    }

    /// Records the last step of every env that was active in it, acted on by weights
    /// `policy_version`.
    pub fn record(&mut self, rollout: &Rollout, policy_version: u64) {
        let envs = rollout.envs();
        for e in 0..envs.len() {
            if !envs.is_active(e) && !envs.finished().iter().any(|f| f.env == e) {
                continue;
            }
            let obs_row = match self.current_row[e] {
                Some(row) => row,
                None => self.push_row(envs.prev_obs(e)),
            };
            let next_row = self.push_row(envs.next_obs(e));
            let report = envs.report(e);
            self.current_row[e] = (!report.ended()).then_some(next_row);
            let b = &mut self.batch;
            b.obs_row.push(obs_row);
            b.next_obs_row.push(next_row);
            b.actions.0.extend_from_slice(rollout.actions_of(e));
            b.rewards.0.extend_from_slice(envs.rewards(e));
            b.terminal.push(report.terminal);
            b.env.push(e as u32);
            b.episode.push(envs.stepped_episode(e));
            b.policy_version.push(policy_version);
        }
        self.batch.episodes.extend(envs.finished().iter().map(|f| EpisodeSummary::from(&f.stats)));
    }

    /// Transitions recorded so far.
    pub fn len(&self) -> usize {
        self.batch.len()
    }

    pub fn is_empty(&self) -> bool {
        self.batch.is_empty()
    }

    /// Hands over the batch (numbered `seq`, `sent` transitions sent in all once it is) and
    /// starts an empty one.
    pub fn take(&mut self, seq: u64, sent: u64) -> TransitionBatch {
        self.current_row.fill(None);
        let empty = TransitionBatch {
            actor: self.batch.actor.clone(),
            agents: self.batch.agents,
            obs_dim: self.batch.obs_dim,
            act_dim: self.batch.act_dim,
            ..TransitionBatch::default()
        };
        let mut batch = std::mem::replace(&mut self.batch, empty);
        batch.seq = seq;
        batch.sent = sent;
        batch
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::scripted::Random;
    use crate::vec_env::VecEnv;
    use proto::config::Config;
    use std::sync::Arc;

    /// Every transition's rows hold exactly the observations the env produced, across episode
    /// boundaries, and rows are shared between consecutive steps.
    #[test]
    fn batches_hold_the_rollout_exactly_and_share_rows() {
        let config = Config::parse("").unwrap();
        let mut rollout = Rollout::new(VecEnv::new(Arc::new(config.scenario.clone()), 3, 9, true));
        let mut policy = Random::new(1);
        let mut builder = BatchBuilder::new("a", &rollout);
        let mut expected = Vec::new();
        for _ in 0..30 {
            rollout.step(&mut policy);
            for e in 0..3 {
                let envs = rollout.envs();
                expected.push((envs.prev_obs(e).to_vec(), envs.next_obs(e).to_vec(), envs.report(e).ended()));
            }
            builder.record(&rollout, 4);
        }
        let batch = builder.take(0, 90);
        batch.validate(3, 60, 9).unwrap();
        assert_eq!(batch.len(), 90);
        for (t, (obs, next, _)) in expected.iter().enumerate() {
            assert_eq!(batch.observation(batch.obs_row[t]), &obs[..], "transition {t}");
            assert_eq!(batch.observation(batch.next_obs_row[t]), &next[..], "transition {t}");
        }
        let rows = batch.observations.len() / 180;
        let episodes_ended = expected.iter().filter(|x| x.2).count();
        assert_eq!(rows, 3 * 31 + episodes_ended, "one row per step per env, plus one per reset");
        assert_eq!(batch.episodes.len(), episodes_ended);
        assert!(builder.is_empty());
    }
}
