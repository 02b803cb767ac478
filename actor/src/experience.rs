//! Turning rollout steps into `TransitionBatch`es: what an actor publishes, and what the
//! in-process trainer inserts, through the same code.

use crate::policy::{Policy, PolicySpec};
use crate::rollout::Rollout;
use crate::vec_env::VecEnv;
use crate::world::EpisodeStats;
use proto::config::Config;
use proto::wire::{EpisodeSummary, TransitionBatch};

/// `[actor] label_policy`: the team that labels the states a rollout visits with what it
/// would have done there (DAgger's expert). Call `label` on the state about to be acted on,
/// then pass `labels` to `BatchBuilder::record` after the step.
pub struct Labeller {
    team: Box<dyn Policy>,
    labels: Vec<f32>,
}

impl Labeller {
    /// The configured labeller, or none if `label_policy` is empty.
    pub fn from_config(config: &Config, envs: &VecEnv, seed: u64) -> anyhow::Result<Option<Labeller>> {
        let name = config.actor.label_policy.trim();
        if name.is_empty() {
            return Ok(None);
        }
        let spec = PolicySpec::parse(name).map_err(|e| anyhow::anyhow!("[actor] label_policy: {e}"))?;
        anyhow::ensure!(
            spec.guards_present(),
            "[actor] label_policy must be a team of bodyguards, got {name:?}"
        );
        let labels = vec![0.0; envs.len() * envs.guards() * envs.act_dim()];
        Ok(Some(Labeller { team: spec.build(config, seed)?, labels }))
    }

    /// Labels every env's current state.
    pub fn label(&mut self, envs: &VecEnv) {
        self.team.act(envs, &mut self.labels);
    }

    /// The last labels, `envs × guards × act_dim`, as a policy writes its actions.
    pub fn labels(&self) -> &[f32] {
        &self.labels
    }
}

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
    /// `policy_version`, with the `Labeller`'s labels of the state it acted in if given.
    pub fn record(&mut self, rollout: &Rollout, policy_version: u64, labels: Option<&[f32]>) {
        let envs = rollout.envs();
        let per_env = envs.guards() * envs.act_dim();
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
            if let Some(labels) = labels {
                b.labels.0.extend_from_slice(&labels[e * per_env..(e + 1) * per_env]);
            }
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
            builder.record(&rollout, 4, None);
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

    /// Labels line up with their transitions: a team labelling the states it acts in itself
    /// labels every transition with its own action, across episode ends and idle envs.
    #[test]
    fn labels_are_the_labelling_teams_actions_in_the_same_states() {
        let config = Config::parse("[actor]\nlabel_policy = \"circle\"\n").unwrap();
        let mut rollout = Rollout::new(VecEnv::new(Arc::new(config.scenario.clone()), 3, 5, true));
        let mut labeller = Labeller::from_config(&config, rollout.envs(), 1).unwrap().expect("configured");
        let mut builder = BatchBuilder::new("a", &rollout);
        let mut circle = PolicySpec::Circle.build(&config, 1).unwrap();
        for _ in 0..60 {
            labeller.label(rollout.envs());
            rollout.step(circle.as_mut());
            builder.record(&rollout, 0, Some(labeller.labels()));
        }
        let batch = builder.take(0, 180);
        batch.validate(3, 60, 9).unwrap();
        assert_eq!(batch.labels, batch.actions);
        // Another acting team: the labels are still circle's, not the actions taken.
        let mut random = Random::new(3);
        labeller.label(rollout.envs());
        rollout.step(&mut random);
        builder.record(&rollout, 0, Some(labeller.labels()));
        let batch = builder.take(1, 183);
        assert_eq!(batch.labels.len(), batch.actions.len());
        assert_ne!(batch.labels, batch.actions);
        let none = Config::parse("").unwrap();
        assert!(Labeller::from_config(&none, rollout.envs(), 1).unwrap().is_none());
        let bad = Config::parse("[actor]\nlabel_policy = \"nobody\"\n").unwrap();
        let err = Labeller::from_config(&bad, rollout.envs(), 1).err().expect("refused").to_string();
        assert!(err.contains("label_policy"), "{err}");
    }
}
