//! What an actor accepts from the network, judged on Zenoh's callback threads.
//!
//! The actor works for one learner at a time: the one that welcomed it, for as long as that
//! learner's liveliness token lives. Weights and credit count only when they carry that
//! learner's run incarnation (and credit only this actor's own session); weights must fit the
//! run's networks and claim no more training than the learner could have done since it last
//! told this actor its version (in the welcome and in every credit); credit must not run
//! further ahead of what this actor has sent than a learner ever grants. Everything else is
//! dropped, counted by reason and logged once per reason.

use proto::envelope::{self, WireError};
use proto::wire::{Credit, WeightsUpdate, CREDIT_BATCHES_AHEAD};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// Update rounds a learner could run per second, at the very most (a round samples a batch
/// and steps two networks per agent: far more than 100 µs), and the rounds it may run while
/// its word travels.
const MAX_ROUNDS_PER_SEC: f64 = 10_000.0;
const VERSION_SLACK: u64 = 1_000;

/// The learner this actor works for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Binding {
    /// The public id of its liveliness token.
    pub learner: u64,
    pub incarnation: u64,
    pub session: u64,
    /// The newest weights version it has told this actor of (welcome, credit), and when.
    pub told_version: u64,
    pub told_at: Instant,
}

impl Binding {
    /// The highest weights version this learner could have reached by now.
    fn version_bound(&self) -> u64 {
        let trained = (self.told_at.elapsed().as_secs_f64() * MAX_ROUNDS_PER_SEC) as u64;
        self.told_version.saturating_add(VERSION_SLACK).saturating_add(trained)
    }
}

/// What the network shapes a message must fit.
#[derive(Debug, Clone)]
pub struct Shapes {
    pub actor: String,
    pub fingerprint: u64,
    pub agents: usize,
    pub obs_dim: usize,
    pub hidden: Vec<usize>,
    pub act_dim: usize,
    /// Transitions per batch this actor publishes.
    pub per_batch: u64,
}

/// Why a message was dropped: a stable label and the detail.
type Dropped = (&'static str, String);

/// What the subscriptions have delivered, shared with Zenoh's callback threads.
#[derive(Debug)]
pub struct Inbox {
    pub shapes: Shapes,
    /// Learners whose `alive/learner/<id>` token is alive.
    learners: Mutex<BTreeSet<u64>>,
    binding: Mutex<Option<Binding>>,
    pub granted: AtomicU64,
    pub finished: AtomicBool,
    /// Transitions this actor has sent (kept by the rollout loop), to judge credit by.
    pub sent: AtomicU64,
    /// The newest weights offered by the bound learner, for the rollout loop to pick up.
    weights: Mutex<Option<WeightsUpdate>>,
    rejected: Mutex<BTreeMap<&'static str, u64>>,
    /// Rung whenever credit grows, the run finishes or the learner goes, so that an actor out
    /// of credit sleeps until then instead of polling (64 polling actors cost a core).
    news: (Mutex<()>, Condvar),
}

impl Inbox {
    pub fn new(shapes: Shapes) -> Inbox {
        Inbox {
            shapes,
            learners: Mutex::default(),
            binding: Mutex::default(),
            granted: AtomicU64::new(0),
            finished: AtomicBool::new(false),
            sent: AtomicU64::new(0),
            weights: Mutex::default(),
            rejected: Mutex::default(),
            news: (Mutex::new(()), Condvar::new()),
        }
    }

    /// Blocks until the credit reaches `needed` transitions, the run is finished or the learner
    /// is gone, or `timeout` passes; true if the credit is there.
    pub fn wait_for_credit(&self, needed: u64, timeout: Duration) -> bool {
        let (lock, rung) = &self.news;
        let guard = lock.lock().expect("news lock");
        let idle = |_: &mut ()| {
            self.granted.load(Ordering::SeqCst) < needed
                && !self.finished.load(Ordering::SeqCst)
                && self.binding().is_some()
        };
        let _ = rung.wait_timeout_while(guard, timeout, idle).expect("news lock");
        self.granted.load(Ordering::SeqCst) >= needed
    }

    /// Wakes `wait_for_credit`. Taking the lock orders this after a waiter's last look at the
    /// credit, so no wake-up falls between its look and its sleep.
    fn ring(&self) {
        let (lock, rung) = &self.news;
        drop(lock.lock().expect("news lock"));
        rung.notify_all();
    }

    /// A learner's token appeared or went. When the bound learner's goes, the actor is free.
    pub fn learner_alive(&self, learner: u64, alive: bool) {
        let mut learners = self.learners.lock().expect("learners lock");
        if alive {
            learners.insert(learner);
        } else {
            learners.remove(&learner);
            let mut binding = self.binding.lock().expect("binding lock");
            if binding.is_some_and(|b| b.learner == learner) {
                *binding = None;
                drop(binding);
                self.ring();
            }
        }
    }

    /// The learners alive now, in a stable order.
    pub fn learners(&self) -> Vec<u64> {
        self.learners.lock().expect("learners lock").iter().copied().collect()
    }

    pub fn binding(&self) -> Option<Binding> {
        *self.binding.lock().expect("binding lock")
    }

    /// Works for `binding`'s learner from now on, with the credit its welcome granted; weights
    /// offered by any other learner are forgotten. False if that learner's token is gone.
    pub fn bind(&self, binding: Binding, granted: u64) -> bool {
        let learners = self.learners.lock().expect("learners lock");
        if !learners.contains(&binding.learner) {
            return false;
        }
        *self.binding.lock().expect("binding lock") = Some(binding);
        // Not `fetch_max`: credit an earlier learner granted is no credit with this one.
        self.granted.store(granted, Ordering::SeqCst);
        let mut slot = self.weights.lock().expect("weights lock");
        if slot.as_ref().is_some_and(|w| w.incarnation != binding.incarnation) {
            *slot = None;
        }
        true
    }

    /// A message on `credit/<id>`. Between learners (no binding) whatever arrives is ignored
    /// uncounted: the last words of a learner that is gone, or a new one's grant that overtook
    /// its welcome (it grants again).
    pub fn on_credit(&self, bytes: &[u8]) {
        if self.binding().is_none() {
            return;
        }
        match self.judge_credit(bytes) {
            Ok(credit) => {
                let mut binding = self.binding.lock().expect("binding lock");
                if let Some(b) = binding.as_mut().filter(|b| b.incarnation == credit.incarnation) {
                    if credit.weights_version >= b.told_version {
                        (b.told_version, b.told_at) = (credit.weights_version, Instant::now());
                    }
                }
                drop(binding);
                self.granted.fetch_max(credit.granted, Ordering::SeqCst);
                self.finished.fetch_or(credit.finished, Ordering::SeqCst);
                self.ring();
            }
            Err((reason, detail)) => self.reject("credit", reason, &detail),
        }
    }

    fn judge_credit(&self, bytes: &[u8]) -> Result<Credit, Dropped> {
        let credit: Credit = envelope::decode(bytes, self.shapes.fingerprint).map_err(wire)?;
        let bound = self.bound_to(credit.incarnation, "credit")?;
        if credit.actor != self.shapes.actor {
            return Err(("wrong_actor", format!("credit for {:?} on this actor's key", credit.actor)));
        }
        if credit.session != bound.session {
            return Err((
                "stale_session",
                format!(
                    "credit for session {:016x}, this actor's is {:016x} (another process may have joined under this id)",
                    credit.session, bound.session
                ),
            ));
        }
        let ceiling = self.sent.load(Ordering::SeqCst) + CREDIT_BATCHES_AHEAD * self.shapes.per_batch;
        if credit.granted > ceiling {
            return Err((
                "impossible_credit",
                format!(
                    "credit up to {} transitions; a learner grants at most {ceiling} now",
                    credit.granted
                ),
            ));
        }
        if credit.weights_version > bound.version_bound() {
            return Err((
                "impossible_version",
                format!("credit telling of weights version {}", credit.weights_version),
            ));
        }
        Ok(credit)
    }

    /// Weights on `weights`, or the answer of `weights/latest` (ignored between learners, as
    /// credit is: the welcome is followed by a fetch of the newest).
    pub fn on_weights(&self, bytes: &[u8]) {
        if self.binding().is_none() {
            return;
        }
        match self.judge_weights(bytes) {
            Ok(update) => self.offer(update),
            Err((reason, detail)) => self.reject("weights", reason, &detail),
        }
    }

    fn judge_weights(&self, bytes: &[u8]) -> Result<WeightsUpdate, Dropped> {
        let update: WeightsUpdate = envelope::decode(bytes, self.shapes.fingerprint).map_err(wire)?;
        let bound = self.bound_to(update.incarnation, "weights")?;
        let s = &self.shapes;
        update
            .weights
            .validate(s.agents, s.obs_dim, &s.hidden, s.act_dim)
            .map_err(|e| ("dimensions", e.0))?;
        let bound_version = bound.version_bound();
        if update.weights.version > bound_version {
            return Err((
                "impossible_version",
                format!(
                    "weights version {}, but the learner was at {} when it last said and could have reached {bound_version} at most",
                    update.weights.version, bound.told_version
                ),
            ));
        }
        Ok(update)
    }

    fn bound_to(&self, incarnation: u64, what: &str) -> Result<Binding, Dropped> {
        match self.binding() {
            Some(b) if b.incarnation == incarnation => Ok(b),
            Some(b) => Err((
                "foreign_incarnation",
                format!(
                    "{what} from learner {incarnation:016x}, this actor works for {:016x}",
                    b.incarnation
                ),
            )),
            None => Err((
                "foreign_incarnation",
                format!("{what} from learner {incarnation:016x} before any welcome"),
            )),
        }
    }

    /// Keeps the newest weights of the bound learner; older or equal versions change nothing
    /// (a duplicate, or overtaken on the way).
    fn offer(&self, update: WeightsUpdate) {
        let mut slot = self.weights.lock().expect("weights lock");
        let newer = slot.as_ref().is_none_or(|w| {
            w.incarnation != update.incarnation || update.weights.version > w.weights.version
        });
        if newer {
            *slot = Some(update);
        }
    }

    /// The weights waiting to be adopted, if they are still the bound learner's.
    pub fn take_weights(&self) -> Option<WeightsUpdate> {
        let update = self.weights.lock().expect("weights lock").take()?;
        (self.binding()?.incarnation == update.incarnation).then_some(update)
    }

    fn reject(&self, topic: &str, reason: &'static str, detail: &str) {
        let mut counts = self.rejected.lock().expect("rejected lock");
        let count = counts.entry(reason).or_insert(0);
        if *count == 0 {
            tracing::warn!(
                actor = %self.shapes.actor,
                "dropped a {topic} message that does not fit: {detail} (further {reason} messages are counted, not logged)"
            );
        }
        *count += 1;
    }

    /// Dropped messages by reason.
    pub fn rejected(&self) -> BTreeMap<String, u64> {
        self.rejected.lock().expect("rejected lock").iter().map(|(k, v)| (k.to_string(), *v)).collect()
    }
}

fn wire(e: WireError) -> Dropped {
    (e.label(), e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::envelope::encode;
    use proto::wire::{Layer, MlpWeights, PolicyWeights};

    const FP: u64 = 42;

    fn inbox() -> Inbox {
        Inbox::new(Shapes {
            actor: "a".into(),
            fingerprint: FP,
            agents: 1,
            obs_dim: 2,
            hidden: vec![3],
            act_dim: 1,
            per_batch: 10,
        })
    }

    fn weights(incarnation: u64, version: u64) -> Vec<u8> {
        let layer = |i: u32, o: u32| Layer {
            inputs: i,
            outputs: o,
            weight: vec![0.1; (i * o) as usize].into(),
            bias: vec![0.0; o as usize].into(),
        };
        let weights =
            PolicyWeights { version, agents: vec![MlpWeights { layers: vec![layer(2, 3), layer(3, 1)] }] };
        encode(&WeightsUpdate { incarnation, weights }, FP)
    }

    fn credit(incarnation: u64, session: u64, granted: u64, finished: bool) -> Vec<u8> {
        encode(&Credit { incarnation, session, actor: "a".into(), granted, weights_version: 0, finished }, FP)
    }

    fn binding(learner: u64, incarnation: u64, session: u64, version: u64) -> Binding {
        Binding { learner, incarnation, session, told_version: version, told_at: Instant::now() }
    }

    /// Bound to learner 1 of incarnation 7, session 70, at weights version `at_version`.
    fn bound(at_version: u64) -> Inbox {
        let inbox = inbox();
        inbox.learner_alive(1, true);
        assert!(inbox.bind(binding(1, 7, 70, at_version), 0));
        inbox
    }

    #[test]
    fn only_the_bound_learners_plausible_weights_are_taken() {
        let inbox = bound(5);
        inbox.on_weights(&weights(8, 6));
        inbox.on_weights(&weights(7, 1 << 62));
        assert!(inbox.take_weights().is_none());
        inbox.on_weights(&weights(7, 5 + VERSION_SLACK + 100));
        inbox.on_weights(&weights(7, 9));
        inbox.on_weights(&weights(7, 8));
        assert_eq!(inbox.take_weights().unwrap().weights.version, 9);
        let rejected = inbox.rejected();
        assert_eq!(rejected.get("foreign_incarnation"), Some(&1));
        assert_eq!(rejected.get("impossible_version"), Some(&2));
        assert_eq!(rejected.len(), 2, "{rejected:?}");
        // Credit telling of newer weights moves the bound along.
        let told = Credit {
            incarnation: 7,
            session: 70,
            actor: "a".into(),
            granted: 0,
            weights_version: 900,
            finished: false,
        };
        inbox.on_credit(&encode(&told, FP));
        inbox.on_weights(&weights(7, 5 + VERSION_SLACK + 100));
        assert!(inbox.take_weights().is_some());
    }

    #[test]
    fn only_the_own_sessions_plausible_credit_counts() {
        let inbox = bound(0);
        inbox.on_credit(&credit(8, 70, 20, true));
        inbox.on_credit(&credit(7, 71, 20, true));
        inbox.on_credit(&credit(7, 70, 1 << 40, true));
        assert!(!inbox.finished.load(Ordering::SeqCst));
        assert_eq!(inbox.granted.load(Ordering::SeqCst), 0);
        inbox.on_credit(&credit(7, 70, 20, false));
        assert_eq!(inbox.granted.load(Ordering::SeqCst), 20);
        inbox.sent.store(20, Ordering::SeqCst);
        inbox.on_credit(&credit(7, 70, 0, true));
        assert!(inbox.finished.load(Ordering::SeqCst));
        let reasons: Vec<String> = inbox.rejected().into_keys().collect();
        assert_eq!(reasons, ["foreign_incarnation", "impossible_credit", "stale_session"]);
    }

    #[test]
    fn an_actor_waiting_for_credit_wakes_when_it_is_granted_or_the_learner_goes() {
        let inbox = bound(0);
        assert!(!inbox.wait_for_credit(10, Duration::ZERO), "no credit yet");
        // A timeout far longer than any test: the wait returns because it was woken.
        let long = Duration::from_secs(600);
        std::thread::scope(|s| {
            let waiter = s.spawn(|| inbox.wait_for_credit(10, long));
            inbox.on_credit(&credit(7, 70, 10, false));
            assert!(waiter.join().unwrap());
            let waiter = s.spawn(|| inbox.wait_for_credit(20, long));
            inbox.learner_alive(1, false);
            assert!(!waiter.join().unwrap(), "the learner went; no credit came");
        });
    }

    #[test]
    fn losing_the_learner_ends_the_binding_and_a_new_one_resets_credit_and_weights() {
        let inbox = bound(0);
        inbox.on_credit(&credit(7, 70, 20, false));
        inbox.on_weights(&weights(7, 3));
        inbox.learner_alive(1, false);
        assert_eq!(inbox.binding(), None);
        assert!(inbox.take_weights().is_none(), "weights of a learner that is gone");
        inbox.on_weights(&weights(7, 4));
        assert!(inbox.rejected().is_empty(), "strays between learners are not counted");
        // A learner whose token is not alive cannot be bound to.
        assert!(!inbox.bind(binding(1, 7, 71, 0), 0));
        // A resumed learner: credit starts from its welcome, and its weights are taken even
        // though their version is below the last one.
        inbox.learner_alive(2, true);
        assert!(inbox.bind(binding(2, 9, 90, 1), 5));
        assert_eq!(inbox.granted.load(Ordering::SeqCst), 5);
        inbox.on_weights(&weights(9, 1));
        assert_eq!(inbox.take_weights().unwrap().weights.version, 1);
    }
}
