//! The binary messages peers exchange. Each travels inside the versioned envelope of
//! `envelope`; each has a `validate` that checks its internal consistency against the
//! dimensions the receiver expects, so nothing malformed reaches a replay buffer or a network.

use serde::{Deserialize, Serialize};

/// A run of f32 values, carried on the wire as little-endian bytes so that encoding and
/// decoding a batch is a copy, not a per-element loop.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct F32s(pub Vec<f32>);

impl std::ops::Deref for F32s {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

impl From<Vec<f32>> for F32s {
    fn from(v: Vec<f32>) -> F32s {
        F32s(v)
    }
}

impl Serialize for F32s {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        if cfg!(target_endian = "little") {
            serializer.serialize_bytes(bytemuck::cast_slice(&self.0))
        } else {
            let bytes: Vec<u8> = self.0.iter().flat_map(|v| v.to_le_bytes()).collect();
            serializer.serialize_bytes(&bytes)
        }
    }
}

impl<'de> Deserialize<'de> for F32s {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<F32s, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = F32s;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("little-endian f32 bytes")
            }
            fn visit_bytes<E: serde::de::Error>(self, bytes: &[u8]) -> Result<F32s, E> {
                if !bytes.len().is_multiple_of(4) {
                    return Err(E::custom(format!("{} bytes is not a whole number of f32s", bytes.len())));
                }
                Ok(F32s(
                    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
                ))
            }
            fn visit_byte_buf<E: serde::de::Error>(self, bytes: Vec<u8>) -> Result<F32s, E> {
                self.visit_bytes(&bytes)
            }
        }
        deserializer.deserialize_byte_buf(Visitor)
    }
}

/// A mismatch between a message and what the receiver expects.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct DimensionError(pub String);

fn check(ok: bool, what: impl FnOnce() -> String) -> Result<(), DimensionError> {
    if ok {
        Ok(())
    } else {
        Err(DimensionError(what()))
    }
}

/// Per-episode figures an actor reports with its transitions (SPEC §3.5).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    pub steps: u32,
    pub residual_threat: f64,
    pub total_threat: f64,
    pub return_mean: f64,
    pub ring_violations: u32,
    pub contacts: u32,
    pub goal_reached: bool,
}

/// Transitions from one actor: `len()` environment steps, each with every bodyguard's data.
///
/// Observations are stored once, as rows; a transition names its observation and next
/// observation by row, so consecutive steps of an env share a row and a batch carries about
/// half the floats that explicit `(obs, next_obs)` pairs would.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransitionBatch {
    /// The sending actor's id.
    pub actor: String,
    /// The run incarnation of the learner that welcomed the actor (its `Welcome::incarnation`):
    /// another learner of the same run drops the batch.
    pub incarnation: u64,
    /// The session that learner gave the actor: a batch of an earlier session of the same id
    /// (a restarted or duplicated actor) is dropped.
    pub session: u64,
    /// The actor's batch counter, from 0; the learner accepts each session's batches only in
    /// strictly increasing order, so a replayed batch is dropped.
    pub seq: u64,
    /// Transitions the actor has sent in all, this batch included (checked against credit).
    pub sent: u64,
    pub agents: u32,
    pub obs_dim: u32,
    pub act_dim: u32,
    /// `rows × agents × obs_dim`.
    pub observations: F32s,
    /// Per transition: the row of the observation acted on, and of the one it led to.
    pub obs_row: Vec<u32>,
    pub next_obs_row: Vec<u32>,
    /// Per transition: `agents × act_dim`.
    pub actions: F32s,
    /// Per transition: `agents`.
    pub rewards: F32s,
    /// Per transition: the VIP reached its goal (a true terminal; truncation at T is not).
    pub terminal: Vec<bool>,
    pub env: Vec<u32>,
    pub episode: Vec<u64>,
    /// Per transition: the version of the weights that chose the action.
    pub policy_version: Vec<u64>,
    /// Per transition, `agents × act_dim`: what the actor's labelling team (`[actor]
    /// label_policy`) would have done in the same state; empty when the actor labels nothing.
    pub labels: F32s,
    /// Episodes that ended within this batch.
    pub episodes: Vec<EpisodeSummary>,
}

impl TransitionBatch {
    pub fn len(&self) -> usize {
        self.obs_row.len()
    }

    pub fn is_empty(&self) -> bool {
        self.obs_row.is_empty()
    }

    /// Checks the batch against the receiver's dimensions and its own internal consistency.
    pub fn validate(&self, agents: usize, obs_dim: usize, act_dim: usize) -> Result<(), DimensionError> {
        let (a, o, u) = (self.agents as usize, self.obs_dim as usize, self.act_dim as usize);
        check((a, o, u) == (agents, obs_dim, act_dim), || {
            format!("batch has {a} agents × obs {o} × act {u}, expected {agents} × {obs_dim} × {act_dim}")
        })?;
        let n = self.len();
        check(n > 0, || "an empty batch".into())?;
        check(self.sent >= n as u64, || format!("{n} transitions but {} sent in all", self.sent))?;
        // Each episode summary closes an episode on one of this batch's transitions.
        check(self.episodes.len() <= n, || {
            format!("{} episodes ended within {n} transitions", self.episodes.len())
        })?;
        let row = agents * obs_dim;
        check(self.observations.len().is_multiple_of(row), || {
            format!("{} observation floats are not whole rows of {row}", self.observations.len())
        })?;
        let rows = self.observations.len() / row;
        check(self.next_obs_row.len() == n, || {
            format!("{} next rows for {n} transitions", self.next_obs_row.len())
        })?;
        check(self.actions.len() == n * agents * act_dim, || {
            format!("{} action floats for {n} transitions", self.actions.len())
        })?;
        check(self.labels.is_empty() || self.labels.len() == n * agents * act_dim, || {
            format!("{} label floats for {n} transitions", self.labels.len())
        })?;
        check(self.rewards.len() == n * agents, || {
            format!("{} rewards for {n} transitions", self.rewards.len())
        })?;
        check(
            self.terminal.len() == n
                && self.env.len() == n
                && self.episode.len() == n
                && self.policy_version.len() == n,
            || "per-transition columns have different lengths".into(),
        )?;
        check(self.obs_row.iter().chain(&self.next_obs_row).all(|&r| (r as usize) < rows), || {
            format!("a transition names an observation row beyond the {rows} rows sent")
        })?;
        check(
            self.observations
                .iter()
                .chain(self.actions.iter())
                .chain(self.labels.iter())
                .chain(self.rewards.iter())
                .all(|v| v.is_finite()),
            || "non-finite value in the batch".into(),
        )
    }

    /// Observation row `r`, all agents.
    pub fn observation(&self, r: u32) -> &[f32] {
        let len = (self.agents * self.obs_dim) as usize;
        &self.observations[r as usize * len..(r as usize + 1) * len]
    }

    pub fn action(&self, t: usize) -> &[f32] {
        let len = (self.agents * self.act_dim) as usize;
        &self.actions[t * len..(t + 1) * len]
    }

    pub fn reward(&self, t: usize) -> &[f32] {
        let len = self.agents as usize;
        &self.rewards[t * len..(t + 1) * len]
    }
}

/// One dense layer, `y = W·x + b`, with `W` stored row-major as `outputs × inputs` (the
/// PyTorch `nn.Linear` convention).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Layer {
    pub inputs: u32,
    pub outputs: u32,
    pub weight: F32s,
    pub bias: F32s,
}

/// One bodyguard's policy MLP: ReLU between layers, logits out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpWeights {
    pub layers: Vec<Layer>,
}

/// Every bodyguard's policy, as the learner broadcasts and exports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyWeights {
    /// Learner update rounds completed when these weights were taken.
    pub version: u64,
    pub agents: Vec<MlpWeights>,
}

impl PolicyWeights {
    /// Checks that every agent maps `obs_dim` through `hidden` to `act_dim` and that every
    /// array has the length its shape says.
    pub fn validate(
        &self,
        agents: usize,
        obs_dim: usize,
        hidden: &[usize],
        act_dim: usize,
    ) -> Result<(), DimensionError> {
        check(self.agents.len() == agents, || {
            format!("weights for {} agents, expected {agents}", self.agents.len())
        })?;
        let widths: Vec<usize> =
            std::iter::once(obs_dim).chain(hidden.iter().copied()).chain([act_dim]).collect();
        for (i, mlp) in self.agents.iter().enumerate() {
            let got: Vec<usize> = mlp
                .layers
                .first()
                .map(|l| l.inputs as usize)
                .into_iter()
                .chain(mlp.layers.iter().map(|l| l.outputs as usize))
                .collect();
            check(got == widths, || format!("agent {i}'s layers are {got:?}, expected {widths:?}"))?;
            for (j, layer) in mlp.layers.iter().enumerate() {
                let (inp, out) = (layer.inputs as usize, layer.outputs as usize);
                check(j == 0 || inp == mlp.layers[j - 1].outputs as usize, || {
                    format!("agent {i} layer {j} does not chain")
                })?;
                check(layer.weight.len() == inp * out && layer.bias.len() == out, || {
                    format!(
                        "agent {i} layer {j} has {} weights and {} biases for {inp}→{out}",
                        layer.weight.len(),
                        layer.bias.len()
                    )
                })?;
                check(layer.weight.iter().chain(layer.bias.iter()).all(|v| v.is_finite()), || {
                    format!("agent {i} layer {j} holds a non-finite value")
                })?;
            }
        }
        Ok(())
    }
}

/// How many batches of credit a learner grants an actor beyond what it has received from it.
/// An actor holding more credit than this beyond what it has sent knows the credit is not its
/// learner's.
pub const CREDIT_BATCHES_AHEAD: u64 = 2;

/// The weights the learner broadcasts on `weights` and answers `weights/latest` with: the
/// policy, and the run incarnation of the learner that trained it. An actor adopts only the
/// weights of the learner that welcomed it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WeightsUpdate {
    pub incarnation: u64,
    pub weights: PolicyWeights,
}

/// An actor asks `weights/latest` for the newest weights: only a session the learner
/// welcomed is answered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WeightsRequest {
    pub actor: String,
    pub session: u64,
}

/// An actor introduces itself to the learner (a query on `hello`). The envelope carries the
/// actor's fingerprint; a learner with another one refuses, saying why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// The learner addressed: the id in its liveliness token `alive/learner/<id>`. Any other
    /// learner of the run leaves the hello unanswered.
    pub learner: u64,
    /// Drawn at random when the actor process starts: while one process works under an id,
    /// another one's hello under that id waits (a duplicate, or a restart before the old
    /// process's token is gone).
    pub instance: u64,
    pub actor: String,
    /// Transitions this actor process has sent so far (it may be rejoining).
    pub sent: u64,
    pub envs: u32,
    /// Transitions per batch it publishes: the unit the learner grants credit in.
    pub batch: u32,
}

/// The learner's answer to a `Hello` it accepts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Welcome {
    /// The public id of the learner's liveliness token, as addressed.
    pub learner: u64,
    /// The learner's run incarnation, drawn at random when the learner process starts and
    /// told only to the actors it welcomes: its weights and credit carry it, and so must the
    /// actor's batches.
    pub incarnation: u64,
    /// The actor's session with this learner, drawn at random for each welcome and told to
    /// that actor alone: its credit carries it, and so must its batches.
    pub session: u64,
    /// The actor may have sent this many transitions in all (its first credit).
    pub granted: u64,
    /// The newest weights' version (the actor fetches them from `weights/latest`).
    pub weights_version: u64,
}

/// More credit for one actor: it may have sent `granted` transitions in all. `finished` tells
/// it training is over and it should stop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Credit {
    /// The learner's run incarnation and the actor's session, as in the `Welcome`.
    pub incarnation: u64,
    pub session: u64,
    pub actor: String,
    pub granted: u64,
    /// The newest weights' version when the credit was sent: weights claiming far more are
    /// not this learner's.
    pub weights_version: u64,
    pub finished: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn sample_batch() -> TransitionBatch {
        TransitionBatch {
            actor: "a0".into(),
            incarnation: 11,
            session: 12,
            seq: 3,
            sent: 2,
            agents: 1,
            obs_dim: 2,
            act_dim: 1,
            observations: vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0].into(),
            obs_row: vec![0, 1],
            next_obs_row: vec![1, 2],
            actions: vec![0.5, -0.5].into(),
            rewards: vec![-1.0, 0.0].into(),
            terminal: vec![false, true],
            env: vec![0, 0],
            episode: vec![7, 7],
            policy_version: vec![2, 2],
            labels: vec![0.25, 0.0].into(),
            episodes: vec![EpisodeSummary { steps: 2, goal_reached: true, ..Default::default() }],
        }
    }

    #[test]
    fn a_consistent_batch_validates_and_rows_resolve() {
        let b = sample_batch();
        b.validate(1, 2, 1).unwrap();
        assert_eq!(b.observation(b.next_obs_row[1]), &[4.0, 5.0]);
    }

    #[test]
    fn inconsistent_batches_are_refused() {
        assert!(sample_batch().validate(3, 60, 9).is_err());
        let mut b = sample_batch();
        b.next_obs_row[1] = 3;
        assert!(b.validate(1, 2, 1).unwrap_err().0.contains("beyond"));
        let mut b = sample_batch();
        b.rewards.0.pop();
        assert!(b.validate(1, 2, 1).is_err());
        let mut b = sample_batch();
        b.actions.0[0] = f32::NAN;
        assert!(b.validate(1, 2, 1).is_err());
        // Labels are all there or absent.
        let mut b = sample_batch();
        b.labels.0.pop();
        assert!(b.validate(1, 2, 1).unwrap_err().0.contains("label floats"));
        let mut b = sample_batch();
        b.labels.0[1] = f32::INFINITY;
        assert!(b.validate(1, 2, 1).unwrap_err().0.contains("non-finite"));
        let mut b = sample_batch();
        b.labels.0.clear();
        b.validate(1, 2, 1).unwrap();
    }

    #[test]
    fn batches_cannot_claim_more_than_they_carry() {
        let mut b = sample_batch();
        b.episodes = vec![EpisodeSummary::default(); 3];
        assert!(b.validate(1, 2, 1).unwrap_err().0.contains("episodes ended"));
        let mut b = sample_batch();
        b.sent = 1;
        assert!(b.validate(1, 2, 1).unwrap_err().0.contains("sent in all"));
        let empty = TransitionBatch { agents: 1, obs_dim: 2, act_dim: 1, ..Default::default() };
        assert!(empty.validate(1, 2, 1).unwrap_err().0.contains("empty"));
    }

    #[test]
    fn weights_validate_their_shapes() {
        let layer = |i: u32, o: u32| Layer {
            inputs: i,
            outputs: o,
            weight: vec![0.1; (i * o) as usize].into(),
            bias: vec![0.0; o as usize].into(),
        };
        let w =
            PolicyWeights { version: 1, agents: vec![MlpWeights { layers: vec![layer(4, 3), layer(3, 2)] }] };
        w.validate(1, 4, &[3], 2).unwrap();
        assert!(w.validate(1, 5, &[3], 2).is_err());
        assert!(w.validate(2, 4, &[3], 2).is_err());
        let mut bad = w.clone();
        bad.agents[0].layers[1].bias.0.push(0.0);
        assert!(bad.validate(1, 4, &[3], 2).is_err());
    }
}
