//! `actor run`: roll out for a learner over Zenoh.
//!
//! The actor introduces itself (`hello`), fetches the newest weights, then loops: roll out a
//! batch, publish it on `tx/<id>`, within the credit the learner grants. Weights and credit
//! arrive by subscription at any time. When the learner's liveliness token disappears the actor
//! pauses; when one appears again it introduces itself anew and carries on.

use crate::experience::BatchBuilder;
use crate::policy::mlp::{Exploration, MlpPolicy};
use crate::rng::{mix_str, Rng};
use crate::rollout::Rollout;
use crate::vec_env::VecEnv;
use anyhow::bail;
use proto::config::Config;
use proto::envelope::{self, WireError};
use proto::keys::{self, Keys};
use proto::metrics::ActorMetrics;
use proto::session::{ConnectArgs, Role};
use proto::wire::{Credit, Hello, PolicyWeights, Welcome};
use rand::SeedableRng;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;
use zenoh::Wait;

/// How an actor process runs.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub id: String,
    /// Worlds stepped side by side (default: the config's `actor.envs`).
    pub envs: usize,
    /// Mixed with the run seed and the id into every random stream of this actor.
    pub seed: u64,
    pub connect: ConnectArgs,
}

const METRICS_EVERY: Duration = Duration::from_secs(1);
const QUERY_TIMEOUT: Duration = Duration::from_secs(5);

/// What the subscriptions have delivered, shared with Zenoh's callback threads.
#[derive(Default)]
struct Inbox {
    learner_alive: AtomicBool,
    /// Bumped whenever a learner (re)appears, so the actor knows to introduce itself again.
    learner_epoch: AtomicU64,
    granted: AtomicU64,
    finished: AtomicBool,
    weights: Mutex<Option<PolicyWeights>>,
    rejected: AtomicU64,
}

/// Runs until the learner says training is finished (or the process is killed).
pub fn run(config: &Config, options: &RunOptions) -> anyhow::Result<()> {
    anyhow::ensure!(
        keys::valid_id(&options.id),
        "actor id {:?} must be one key chunk (no / * $ # ? or spaces)",
        options.id
    );
    anyhow::ensure!(options.envs > 0, "--envs must be at least 1");
    let keys = Keys::new(&config.run.name);
    let fingerprint = config.fingerprint();
    let session = options.connect.open(Role::Actor)?;
    let inbox = Arc::new(Inbox::default());

    let _token = session.liveliness().declare_token(keys.actor_alive(&options.id)).wait().map_err(zerr)?;
    let _learner_watch = {
        let inbox = Arc::clone(&inbox);
        session
            .liveliness()
            .declare_subscriber(keys.learner_alive())
            .history(true)
            .callback(move |sample| {
                let alive = sample.kind() == SampleKind::Put;
                if alive {
                    inbox.learner_epoch.fetch_add(1, Ordering::SeqCst);
                }
                inbox.learner_alive.store(alive, Ordering::SeqCst);
            })
            .wait()
            .map_err(zerr)?
    };
    let _credit_sub = {
        let inbox = Arc::clone(&inbox);
        session
            .declare_subscriber(keys.credit(&options.id))
            .callback(move |sample| {
                match envelope::decode::<Credit>(&sample.payload().to_bytes(), fingerprint) {
                    Ok(credit) => {
                        inbox.granted.fetch_max(credit.granted, Ordering::SeqCst);
                        inbox.finished.fetch_or(credit.finished, Ordering::SeqCst);
                    }
                    Err(e) => note_rejected(&inbox, "credit", &e),
                }
            })
            .wait()
            .map_err(zerr)?
    };
    let _weights_sub = {
        let inbox = Arc::clone(&inbox);
        session
            .declare_subscriber(keys.weights())
            .callback(move |sample| {
                match envelope::decode::<PolicyWeights>(&sample.payload().to_bytes(), fingerprint) {
                    Ok(w) => offer_weights(&inbox, w),
                    Err(e) => note_rejected(&inbox, "weights", &e),
                }
            })
            .wait()
            .map_err(zerr)?
    };
    let transitions = session
        .declare_publisher(keys.transitions(&options.id))
        .congestion_control(CongestionControl::Block)
        .priority(Priority::Data)
        .wait()
        .map_err(zerr)?;
    let metrics_pub = session.declare_publisher(keys.actor_metrics(&options.id)).wait().map_err(zerr)?;

    let seed = mix_str(config.run.seed ^ options.seed, &options.id);
    let scenario = Arc::new(config.scenario.clone());
    let mut rollout = Rollout::new(VecEnv::new(Arc::clone(&scenario), options.envs, seed, true));
    let mut builder = BatchBuilder::new(&options.id, &rollout);
    let mut policy: Option<MlpPolicy> = None;
    let mut exploration_seed = Some(Rng::seed_from_u64(seed ^ 0x5eed));
    let per_batch = (options.envs * config.actor.batch_steps) as u64;

    let mut totals = Totals { start: Instant::now(), env_steps: 0, episodes: 0, sent: 0 };
    let mut seq = 0u64;
    let mut introduced_epoch = 0u64;
    let mut window = Window::new();
    let mut state = "waiting-for-learner";
    tracing::info!(actor = %options.id, envs = options.envs, "actor started; looking for the learner of run {:?}", config.run.name);
    loop {
        if window.started.elapsed() >= METRICS_EVERY {
            let version = policy.as_ref().map_or(0, MlpPolicy::version);
            let report =
                window.close(&options.id, state, &totals, inbox.granted.load(Ordering::SeqCst), version);
            let _ = metrics_pub.put(serde_json::to_vec(&report)?).wait();
        }
        if inbox.finished.load(Ordering::SeqCst) {
            let version = policy.as_ref().map_or(0, MlpPolicy::version);
            let report =
                window.close(&options.id, "done", &totals, inbox.granted.load(Ordering::SeqCst), version);
            let _ = metrics_pub.put(serde_json::to_vec(&report)?).wait();
            tracing::info!(actor = %options.id, sent = totals.sent, "the learner finished training; stopping");
            // Let the last report leave before the session closes.
            std::thread::sleep(Duration::from_millis(100));
            return Ok(());
        }
        if !inbox.learner_alive.load(Ordering::SeqCst) {
            if state != "waiting-for-learner" {
                tracing::warn!(actor = %options.id, "the learner is gone; pausing until one comes back");
            }
            state = "waiting-for-learner";
            std::thread::sleep(Duration::from_millis(50));
            continue;
        }
        let epoch = inbox.learner_epoch.load(Ordering::SeqCst);
        if epoch != introduced_epoch {
            let hello = Hello {
                actor: options.id.clone(),
                sent: totals.sent,
                envs: options.envs as u32,
                batch: per_batch as u32,
            };
            match introduce(&session, &keys, &hello, fingerprint)? {
                Some(welcome) => {
                    inbox.granted.fetch_max(welcome.granted, Ordering::SeqCst);
                    if let Some(w) = fetch_latest_weights(&session, &keys, fingerprint) {
                        offer_weights(&inbox, w);
                    }
                    introduced_epoch = epoch;
                    tracing::info!(actor = %options.id, granted = welcome.granted, weights = welcome.weights_version, "joined the learner");
                }
                None => continue,
            }
        }
        if let Some(w) = inbox.weights.lock().expect("weights lock").take() {
            if policy.as_ref().is_none_or(|p| w.version > p.version()) {
                match policy.as_mut() {
                    Some(p) => p.set_weights(&w, &scenario)?,
                    None => {
                        let rng = exploration_seed.take().expect("first weights");
                        policy = Some(MlpPolicy::new(&w, &scenario, Exploration::Gumbel(rng))?);
                    }
                }
            }
        }
        let Some(acting) = policy.as_mut() else {
            state = "waiting-for-weights";
            std::thread::sleep(Duration::from_millis(10));
            continue;
        };
        if totals.sent + per_batch > inbox.granted.load(Ordering::SeqCst) {
            state = "waiting-for-credit";
            std::thread::sleep(Duration::from_micros(500));
            continue;
        }
        state = "running";
        let version = acting.version();
        for _ in 0..config.actor.batch_steps {
            rollout.step(acting);
            builder.record(&rollout, version);
            totals.episodes += rollout.envs().finished().len() as u64;
            window.residual.extend(rollout.envs().finished().iter().map(|f| f.stats.residual_threat));
        }
        totals.env_steps += per_batch;
        totals.sent += builder.len() as u64;
        let batch = builder.take(seq, totals.sent);
        seq += 1;
        transitions.put(envelope::encode(&batch, fingerprint)).wait().map_err(zerr)?;
    }
}

/// Asks the learner to take this actor on. `Ok(None)` means no answer yet (try again);
/// a refusal is an error that stops the actor, with the learner's reason.
fn introduce(
    session: &zenoh::Session,
    keys: &Keys,
    hello: &Hello,
    fingerprint: u64,
) -> anyhow::Result<Option<Welcome>> {
    let replies = session
        .get(keys.hello())
        .payload(envelope::encode(hello, fingerprint))
        .timeout(QUERY_TIMEOUT)
        .wait()
        .map_err(zerr)?;
    while let Ok(reply) = replies.recv() {
        match reply.result() {
            Ok(sample) => match envelope::decode::<Welcome>(&sample.payload().to_bytes(), fingerprint) {
                Ok(welcome) => return Ok(Some(welcome)),
                Err(e) => tracing::warn!("the learner's welcome did not decode: {e}"),
            },
            Err(refusal) => {
                let reason = String::from_utf8_lossy(&refusal.payload().to_bytes()).into_owned();
                bail!("the learner refused this actor: {reason}");
            }
        }
    }
    Ok(None)
}

fn fetch_latest_weights(session: &zenoh::Session, keys: &Keys, fingerprint: u64) -> Option<PolicyWeights> {
    let replies = session.get(keys.latest_weights()).timeout(QUERY_TIMEOUT).wait().ok()?;
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            match envelope::decode::<PolicyWeights>(&sample.payload().to_bytes(), fingerprint) {
                Ok(w) => return Some(w),
                Err(e) => tracing::warn!("the latest weights did not decode: {e}"),
            }
        }
    }
    None
}

/// Keeps the newest weights offered, for the rollout loop to pick up between batches.
fn offer_weights(inbox: &Inbox, weights: PolicyWeights) {
    let mut slot = inbox.weights.lock().expect("weights lock");
    if slot.as_ref().is_none_or(|w| weights.version > w.version) {
        *slot = Some(weights);
    }
}

fn note_rejected(inbox: &Inbox, topic: &str, e: &WireError) {
    if inbox.rejected.fetch_add(1, Ordering::SeqCst) == 0 {
        tracing::warn!(
            "dropped a {topic} message that does not fit: {e} (further ones are counted, not logged)"
        );
    }
}

fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

/// What this actor has done since it started.
#[derive(Debug, Clone, Copy)]
struct Totals {
    start: Instant,
    env_steps: u64,
    episodes: u64,
    sent: u64,
}

/// The figures of one metrics report.
struct Window {
    started: Instant,
    env_steps: u64,
    residual: Vec<f64>,
}

impl Window {
    fn new() -> Window {
        Window { started: Instant::now(), env_steps: 0, residual: Vec::new() }
    }

    /// The report for the window now closing; a new window starts.
    fn close(&mut self, id: &str, state: &str, totals: &Totals, granted: u64, version: u64) -> ActorMetrics {
        let secs = self.started.elapsed().as_secs_f64();
        let report = ActorMetrics {
            actor: id.into(),
            elapsed_s: totals.start.elapsed().as_secs_f64(),
            state: state.into(),
            env_steps: totals.env_steps,
            env_steps_per_sec: (totals.env_steps - self.env_steps) as f64 / secs,
            episodes: totals.episodes,
            policy_version: version,
            transitions_sent: totals.sent,
            credit_granted: granted,
            residual_threat_mean: (!self.residual.is_empty())
                .then(|| self.residual.iter().sum::<f64>() / self.residual.len() as f64),
        };
        *self = Window { started: Instant::now(), env_steps: totals.env_steps, residual: Vec::new() };
        report
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_newer_weights_replace_older_ones() {
        let inbox = Inbox::default();
        let w = |version| PolicyWeights { version, agents: vec![] };
        offer_weights(&inbox, w(3));
        offer_weights(&inbox, w(2));
        assert_eq!(inbox.weights.lock().unwrap().as_ref().unwrap().version, 3);
        offer_weights(&inbox, w(5));
        assert_eq!(inbox.weights.lock().unwrap().as_ref().unwrap().version, 5);
    }
}
