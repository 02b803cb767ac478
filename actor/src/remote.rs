//! `actor run`: roll out for a learner over Zenoh.
//!
//! The actor introduces itself (`hello`) to a learner whose liveliness token it sees, fetches
//! the newest weights, then loops: roll out a batch, publish it on `tx/<id>`, within the credit
//! the learner grants. Weights and credit arrive by subscription at any time, and count only
//! when they come from the learner that welcomed it (`inbox`). Every batch carries that
//! learner's incarnation, the session it gave this actor and a sequence number. When the
//! learner's token disappears the actor pauses; when one appears it introduces itself anew and
//! carries on.

mod inbox;

use crate::experience::{BatchBuilder, Labeller};
use crate::policy::mlp::{Exploration, MlpPolicy};
use crate::rng::{mix_str, Rng};
use crate::rollout::Rollout;
use crate::vec_env::VecEnv;
use anyhow::bail;
use inbox::{Binding, Inbox, Shapes};
use proto::config::Config;
use proto::envelope;
use proto::keys::{self, Keys};
use proto::metrics::ActorMetrics;
use proto::session::{ConnectArgs, Role};
use proto::wire::{Hello, WeightsRequest, Welcome};
use rand::SeedableRng;
use std::sync::atomic::Ordering;
use std::sync::Arc;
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

const QUERY_TIMEOUT: Duration = Duration::from_secs(5);
/// How often an actor without a learner says it is still waiting.
const STILL_WAITING_EVERY: Duration = Duration::from_secs(10);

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
    let per_batch = (options.envs * config.actor.batch_steps) as u64;
    let session = options.connect.open(Role::Actor)?;
    let inbox = Arc::new(Inbox::new(Shapes {
        actor: options.id.clone(),
        fingerprint,
        agents: config.scenario.bodyguards,
        obs_dim: config.scenario.obs_dim(),
        hidden: config.policy.hidden.clone(),
        act_dim: config.scenario.act_dim(),
        per_batch,
    }));

    let _token = session.liveliness().declare_token(keys.actor_alive(&options.id)).wait().map_err(zerr)?;
    let _learner_watch = {
        let (inbox, keys) = (Arc::clone(&inbox), keys.clone());
        session
            .liveliness()
            .declare_subscriber(keys.all_learners_alive())
            .history(true)
            .callback(move |sample| {
                if let Some(incarnation) = keys.learner_of(sample.key_expr().as_str()) {
                    inbox.learner_alive(incarnation, sample.kind() == SampleKind::Put);
                }
            })
            .wait()
            .map_err(zerr)?
    };
    let _old_learner_watch = {
        let (id, key) = (options.id.clone(), keys.v1_learner_alive());
        session
            .liveliness()
            .declare_subscriber(keys.v1_learner_alive())
            .history(true)
            .callback(move |sample| {
                if sample.kind() == SampleKind::Put {
                    tracing::warn!(actor = %id, "a learner of protocol version 1 holds {key}; this actor speaks version {} and cannot join it (run the same build on every host)", envelope::PROTOCOL_VERSION);
                }
            })
            .wait()
            .map_err(zerr)?
    };
    let _credit_sub = {
        let inbox = Arc::clone(&inbox);
        session
            .declare_subscriber(keys.credit(&options.id))
            .callback(move |sample| inbox.on_credit(&sample.payload().to_bytes()))
            .wait()
            .map_err(zerr)?
    };
    let _weights_sub = {
        let inbox = Arc::clone(&inbox);
        session
            .declare_subscriber(keys.weights())
            .callback(move |sample| inbox.on_weights(&sample.payload().to_bytes()))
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
    let mut labeller = Labeller::from_config(config, rollout.envs(), seed ^ 0x1abe1)?;
    let mut policy: Option<MlpPolicy> = None;
    // The learner whose weights the policy holds: a new learner's are taken whatever their
    // version (a resumed learner may be behind the one that died).
    let mut policy_from = None;
    let mut exploration_seed = Some(Rng::seed_from_u64(seed ^ 0x5eed));

    let mut totals = Totals { start: Instant::now(), env_steps: 0, episodes: 0, sent: 0 };
    let mut seq = 0u64;
    let mut attempts = 0usize;
    // Tells this process from another one under the same id (see `Hello::instance`).
    let instance: u64 = rand::random();
    let mut window = Window::new();
    let metrics_every = Duration::from_secs_f64(config.actor.metrics_every_secs);
    let mut state = "waiting-for-learner";
    // Since when no learner's token has been in sight, and when to say so next.
    let (mut no_learner_since, mut next_note) = (None::<Instant>, STILL_WAITING_EVERY);
    tracing::info!(actor = %options.id, envs = options.envs, "actor started; looking for the learner of run {:?}", config.run.name);
    loop {
        let version = policy.as_ref().map_or(0, MlpPolicy::version);
        if window.started.elapsed() >= metrics_every {
            let report = window.close(&options.id, state, &totals, &inbox, version);
            let _ = metrics_pub.put(serde_json::to_vec(&report)?).wait();
        }
        if inbox.finished.load(Ordering::SeqCst) {
            let report = window.close(&options.id, "done", &totals, &inbox, version);
            let _ = metrics_pub.put(serde_json::to_vec(&report)?).wait();
            tracing::info!(actor = %options.id, sent = totals.sent, "the learner finished training; stopping");
            // Let the last report leave before the session closes.
            std::thread::sleep(Duration::from_millis(100));
            return Ok(());
        }
        let Some(binding) = inbox.binding() else {
            let learners = inbox.learners();
            if learners.is_empty() {
                if state != "waiting-for-learner" {
                    tracing::warn!(actor = %options.id, "the learner is gone; pausing until one comes back");
                }
                let since = *no_learner_since.get_or_insert_with(Instant::now);
                if since.elapsed() >= next_note {
                    tracing::info!(actor = %options.id, "still waiting for a learner of run {:?}, {} s (connected, but none is there: is it started, with this config's run.name?)", config.run.name, next_note.as_secs());
                    next_note += STILL_WAITING_EVERY;
                }
                state = "waiting-for-learner";
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
            (no_learner_since, next_note) = (None, STILL_WAITING_EVERY);
            // One learner normally; with several, try each in turn until one welcomes.
            let learner = learners[attempts % learners.len()];
            attempts += 1;
            let hello = Hello {
                learner,
                instance,
                actor: options.id.clone(),
                sent: totals.sent,
                envs: options.envs as u32,
                batch: per_batch as u32,
            };
            state = "waiting-for-learner";
            let Some(welcome) = introduce(&session, &keys, &hello, fingerprint)? else {
                std::thread::sleep(Duration::from_millis(50));
                continue;
            };
            let binding = Binding {
                learner,
                incarnation: welcome.incarnation,
                session: welcome.session,
                told_version: welcome.weights_version,
                told_at: Instant::now(),
            };
            if !inbox.bind(binding, welcome.granted) {
                continue;
            }
            fetch_latest_weights(&session, &keys, &inbox, &options.id, welcome.session);
            tracing::info!(actor = %options.id, granted = welcome.granted, weights = welcome.weights_version, learner = %format!("{learner:016x}"), "joined the learner");
            continue;
        };
        if let Some(update) = inbox.take_weights() {
            let w = update.weights;
            if policy_from != Some(update.incarnation)
                || policy.as_ref().is_some_and(|p| w.version > p.version())
            {
                match policy.as_mut() {
                    Some(p) => p.set_weights(&w, &scenario)?,
                    None => {
                        let rng = exploration_seed.take().expect("first weights");
                        let exploration = Exploration::Gumbel { rng, scale: config.actor.exploration_noise };
                        policy = Some(MlpPolicy::new(&w, &scenario, &config.policy, exploration)?);
                    }
                }
                policy_from = Some(update.incarnation);
            }
        }
        let Some(acting) = policy.as_mut().filter(|_| policy_from == Some(binding.incarnation)) else {
            state = "waiting-for-weights";
            std::thread::sleep(Duration::from_millis(10));
            continue;
        };
        if totals.sent + per_batch > inbox.granted.load(Ordering::SeqCst) {
            state = "waiting-for-credit";
            // Woken by credit, the end of the run or a lost learner; bounded so that the
            // periodic metrics report still goes out while the learner holds this actor back.
            inbox.wait_for_credit(totals.sent + per_batch, Duration::from_millis(50));
            continue;
        }
        state = "running";
        let version = acting.version();
        for _ in 0..config.actor.batch_steps {
            if let Some(labeller) = labeller.as_mut() {
                labeller.label(rollout.envs());
            }
            rollout.step(acting);
            builder.record(&rollout, version, labeller.as_ref().map(Labeller::labels));
            totals.episodes += rollout.envs().finished().len() as u64;
            window.residual.extend(rollout.envs().finished().iter().map(|f| f.stats.residual_threat));
        }
        totals.env_steps += per_batch;
        totals.sent += builder.len() as u64;
        let mut batch = builder.take(seq, totals.sent);
        (batch.incarnation, batch.session) = (binding.incarnation, binding.session);
        seq += 1;
        inbox.sent.store(totals.sent, Ordering::SeqCst);
        transitions.put(envelope::encode(&batch, fingerprint)).wait().map_err(zerr)?;
    }
}

/// Asks the learner `hello.incarnation` to take this actor on. `Ok(None)` means no welcome
/// from it (try again); a refusal is an error that stops the actor, with the learner's reason.
fn introduce(
    session: &zenoh::Session,
    keys: &Keys,
    hello: &Hello,
    fingerprint: u64,
) -> anyhow::Result<Option<Welcome>> {
    // The id in the selector too, so that a learner that cannot read the hello (another
    // scenario, another protocol) can still say whom it refused.
    let replies = session
        .get(format!("{}?actor={}", keys.hello(), hello.actor))
        .payload(envelope::encode(hello, fingerprint))
        .timeout(QUERY_TIMEOUT)
        .wait()
        .map_err(zerr)?;
    while let Ok(reply) = replies.recv() {
        match reply.result() {
            Ok(sample) => match envelope::decode::<Welcome>(&sample.payload().to_bytes(), fingerprint) {
                Ok(welcome) if welcome.learner == hello.learner => return Ok(Some(welcome)),
                Ok(welcome) => tracing::warn!(
                    "a welcome from learner {:016x}, not the {:016x} addressed; ignored",
                    welcome.learner,
                    hello.learner
                ),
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

/// Asks the learner that welcomed this actor for its newest weights (they are judged like
/// the broadcast ones).
fn fetch_latest_weights(session: &zenoh::Session, keys: &Keys, inbox: &Inbox, actor: &str, token: u64) {
    let request = WeightsRequest { actor: actor.into(), session: token };
    let payload = envelope::encode(&request, inbox.shapes.fingerprint);
    let Ok(replies) = session.get(keys.latest_weights()).payload(payload).timeout(QUERY_TIMEOUT).wait()
    else {
        return;
    };
    while let Ok(reply) = replies.recv() {
        match reply.result() {
            Ok(sample) => inbox.on_weights(&sample.payload().to_bytes()),
            Err(e) => tracing::warn!(
                "the learner did not hand over its weights: {}",
                String::from_utf8_lossy(&e.payload().to_bytes())
            ),
        }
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
    fn close(&mut self, id: &str, state: &str, totals: &Totals, inbox: &Inbox, version: u64) -> ActorMetrics {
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
            credit_granted: inbox.granted.load(Ordering::SeqCst),
            residual_threat_mean: (!self.residual.is_empty())
                .then(|| self.residual.iter().sum::<f64>() / self.residual.len() as f64),
            learner: inbox.binding().map(|b| format!("{:016x}", b.learner)),
            rejected: inbox.rejected(),
        };
        *self = Window { started: Instant::now(), env_steps: totals.env_steps, residual: Vec::new() };
        report
    }
}
