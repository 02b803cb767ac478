//! The JSON metrics peers publish on `metrics/…` (one object per report, about once a second),
//! so that any Zenoh client in any language can watch a run. Field names are part of the
//! interface; the README lists them.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Minimum, mean and maximum of a quantity over a report window.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    pub min: f64,
    pub mean: f64,
    pub max: f64,
}

impl Spread {
    pub fn of(values: impl IntoIterator<Item = f64>) -> Option<Spread> {
        let (mut min, mut max, mut sum, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0.0, 0usize);
        for v in values {
            min = min.min(v);
            max = max.max(v);
            sum += v;
            n += 1;
        }
        (n > 0).then(|| Spread { min, mean: sum / n as f64, max })
    }
}

/// Means of the episodes that ended in a report window.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeans {
    pub count: u64,
    pub return_mean: f64,
    pub residual_threat: f64,
    pub total_threat: f64,
    pub ring_violations: f64,
    pub goal_reached: f64,
}

/// `metrics/learner`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerMetrics {
    pub run: String,
    /// This learner process's public id (16 hex digits), as in its liveliness token.
    #[serde(default)]
    pub learner: String,
    /// Seconds since training started.
    pub elapsed_s: f64,
    /// `starting`, `warming-up`, `training`, `waiting-for-actors`, `done`.
    pub state: String,
    pub rounds: u64,
    pub rounds_per_sec: f64,
    pub weights_version: u64,
    pub episodes: u64,
    pub episodes_target: u64,
    pub env_steps: u64,
    pub transitions_received: u64,
    pub transitions_accepted: u64,
    pub transitions_per_sec: f64,
    /// Rejected messages by reason (`version`, `fingerprint`, `undecodable`, `dimensions`,
    /// `replayed`, `foreign_incarnation`, …; the README lists them all).
    pub rejected: BTreeMap<String, u64>,
    pub buffer_len: u64,
    pub buffer_capacity: u64,
    /// Transitions this learner has put among the demonstrations the cloning term imitates:
    /// played demonstrations and states the actors labelled (`[actor] label_policy`).
    #[serde(default)]
    pub demonstrations: u64,
    /// Sampled transitions per inserted transition since training began, and its target.
    pub replay_ratio: f64,
    pub replay_ratio_target: f64,
    /// Rounds the newest transitions' policy was behind the learner when they arrived.
    pub policy_lag: Option<Spread>,
    pub critic_loss: Option<f64>,
    pub actor_loss: Option<f64>,
    pub actors_alive: u64,
    pub actor_joins: u64,
    pub actor_leaves: u64,
    pub actor_restarts: u64,
    /// Liveliness tokens of other learners of this run seen on the network now.
    #[serde(default)]
    pub other_learners: u64,
    /// The episodes that ended since the last report.
    pub recent: EpisodeMeans,
}

/// `metrics/actor/<actor>`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorMetrics {
    pub actor: String,
    pub elapsed_s: f64,
    /// `waiting-for-learner`, `waiting-for-weights`, `waiting-for-credit`, `running`, `done`.
    pub state: String,
    pub env_steps: u64,
    pub env_steps_per_sec: f64,
    pub episodes: u64,
    pub policy_version: u64,
    pub transitions_sent: u64,
    pub credit_granted: u64,
    /// Mean cumulative residual threat of the episodes that ended since the last report.
    pub residual_threat_mean: Option<f64>,
    /// The public id of the learner this actor works for (16 hex digits), if any.
    #[serde(default)]
    pub learner: Option<String>,
    /// Weights and credit messages dropped, by reason.
    #[serde(default)]
    pub rejected: BTreeMap<String, u64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_of_values() {
        assert_eq!(Spread::of([2.0, 4.0, 9.0]), Some(Spread { min: 2.0, mean: 5.0, max: 9.0 }));
        assert_eq!(Spread::of([]), None);
    }
}
