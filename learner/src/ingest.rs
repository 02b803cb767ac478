//! Receiving transitions over Zenoh. Every message on `tx/*` is decoded and checked on
//! Zenoh's receive thread: whatever does not decode, has another protocol version or
//! fingerprint, has the wrong dimensions or names another actor than its key is counted by
//! reason, logged once per reason, and dropped; so is a batch bound to another learner's
//! incarnation, or one the roster does not admit (another session, a replay, beyond credit).
//! Only checked batches reach the trainer.

use crate::roster::Roster;
use proto::envelope::{self, WireError};
use proto::keys::Keys;
use proto::wire::TransitionBatch;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use zenoh::Wait;

/// Batches waiting for the trainer. Credit keeps honest actors far below this; past it the
/// receive thread blocks, which pushes back on the senders through Zenoh's `Block` QoS.
const QUEUE_BATCHES: usize = 4096;

/// The dimensions a batch must have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    pub agents: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
}

/// What arrived on `tx/*`, for the metrics.
#[derive(Debug, Default)]
pub struct IngestCounters {
    pub messages: AtomicU64,
    pub transitions_received: AtomicU64,
    rejected: Mutex<BTreeMap<String, u64>>,
}

impl IngestCounters {
    /// Rejected messages by reason.
    pub fn rejected(&self) -> BTreeMap<String, u64> {
        self.rejected.lock().expect("counter lock").clone()
    }

    pub fn rejected_total(&self) -> u64 {
        self.rejected().values().sum()
    }

    /// Counts a message refused for `reason` elsewhere than on `tx/*` (a `hello`); the caller
    /// logs it.
    pub fn count_rejected(&self, reason: &str) {
        *self.rejected.lock().expect("counter lock").entry(reason.to_string()).or_insert(0) += 1;
    }

    /// Counts a rejection; logs the first of each reason.
    pub fn reject(&self, reason: &str, key: &str, detail: &dyn std::fmt::Display) {
        let mut counts = self.rejected.lock().expect("counter lock");
        let count = counts.entry(reason.to_string()).or_insert(0);
        if *count == 0 {
            tracing::warn!(
                reason,
                key,
                "dropped a message: {detail} (further {reason} messages are counted, not logged)"
            );
        }
        *count += 1;
    }
}

/// What a batch must fit besides its bytes: the run's keys, fingerprint and dimensions, and
/// the incarnation of the learner receiving it.
#[derive(Debug, Clone)]
pub struct Expect {
    pub keys: Keys,
    pub fingerprint: u64,
    pub dims: Dims,
    pub incarnation: u64,
}

/// Checks one message from `key` on its own (everything but the roster's admission); on
/// success the batch, else why not.
pub fn check(bytes: &[u8], key: &str, expect: &Expect) -> Result<TransitionBatch, (&'static str, String)> {
    let batch: TransitionBatch =
        envelope::decode(bytes, expect.fingerprint).map_err(|e: WireError| (e.label(), e.to_string()))?;
    let Dims { agents, obs_dim, act_dim } = expect.dims;
    batch.validate(agents, obs_dim, act_dim).map_err(|e| ("dimensions", e.to_string()))?;
    if expect.keys.actor_of(key) != Some(batch.actor.as_str()) {
        return Err(("wrong_actor", format!("batch from {:?} published on {key}", batch.actor)));
    }
    if batch.incarnation != expect.incarnation {
        return Err((
            "foreign_incarnation",
            format!(
                "batch for learner {:016x}, this learner is {:016x}: another learner of this run, or a forgery",
                batch.incarnation, expect.incarnation
            ),
        ));
    }
    Ok(batch)
}

/// The subscription and the queue it fills.
pub struct Ingest {
    pub batches: Receiver<TransitionBatch>,
    pub counters: Arc<IngestCounters>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

/// Subscribes to every actor's transitions; `roster` admits them.
pub fn subscribe(
    session: &zenoh::Session,
    expect: Expect,
    roster: Arc<Mutex<Roster>>,
) -> anyhow::Result<Ingest> {
    let (tx, rx): (SyncSender<TransitionBatch>, _) = std::sync::mpsc::sync_channel(QUEUE_BATCHES);
    let counters = Arc::new(IngestCounters::default());
    let all = expect.keys.all_transitions();
    let subscriber = {
        let counters = Arc::clone(&counters);
        session
            .declare_subscriber(&all)
            .callback(move |sample| {
                counters.messages.fetch_add(1, Ordering::Relaxed);
                let key = sample.key_expr().as_str();
                let admitted = check(&sample.payload().to_bytes(), key, &expect).and_then(|batch| {
                    roster.lock().expect("roster lock").admit(&batch)?;
                    Ok(batch)
                });
                match admitted {
                    Ok(batch) => {
                        counters.transitions_received.fetch_add(batch.len() as u64, Ordering::Relaxed);
                        if let Err(TrySendError::Full(batch)) = tx.try_send(batch) {
                            let _ = tx.send(batch);
                        }
                    }
                    Err((reason, detail)) => counters.reject(reason, key, &detail),
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot subscribe to {all}: {e}"))?
    };
    Ok(Ingest { batches: rx, counters, _subscriber: subscriber })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::wire::F32s;

    fn batch(actor: &str) -> TransitionBatch {
        TransitionBatch {
            actor: actor.into(),
            incarnation: 5,
            sent: 1,
            agents: 1,
            obs_dim: 2,
            act_dim: 1,
            observations: F32s(vec![0.0, 1.0, 2.0, 3.0]),
            obs_row: vec![0],
            next_obs_row: vec![1],
            actions: F32s(vec![0.5]),
            rewards: F32s(vec![-1.0]),
            terminal: vec![false],
            env: vec![0],
            episode: vec![0],
            policy_version: vec![0],
            ..Default::default()
        }
    }

    const DIMS: Dims = Dims { agents: 1, obs_dim: 2, act_dim: 1 };

    #[test]
    fn every_kind_of_bad_message_is_refused_with_its_reason() {
        let keys = Keys::new("r");
        let key = keys.transitions("a");
        let expect = Expect { keys: keys.clone(), fingerprint: 7, dims: DIMS, incarnation: 5 };
        let good = envelope::encode(&batch("a"), 7);
        let reason = |bytes: &[u8], key: &str, expect: &Expect| check(bytes, key, expect).unwrap_err().0;
        assert!(check(&good, &key, &expect).is_ok());
        assert_eq!(reason(&good, &key, &Expect { fingerprint: 8, ..expect.clone() }), "fingerprint");
        assert_eq!(reason(&good[..10], &key, &expect), "truncated");
        assert_eq!(reason(&good[..good.len() - 3], &key, &expect), "undecodable");
        assert_eq!(reason(b"random bytes here!", &key, &expect), "bad_magic");
        let mut old = good.clone();
        old[2] = 0;
        assert_eq!(reason(&old, &key, &expect), "version");
        assert_eq!(
            reason(&good, &key, &Expect { dims: Dims { obs_dim: 3, ..DIMS }, ..expect.clone() }),
            "dimensions"
        );
        assert_eq!(reason(&good, &keys.transitions("b"), &expect), "wrong_actor");
        assert_eq!(reason(&good, &key, &Expect { incarnation: 6, ..expect.clone() }), "foreign_incarnation");
    }
}
