//! `learner train` over Zenoh: actors anywhere feed the learner's replay buffer; the learner
//! trains on the schedule, grants credit so actors never run ahead of it, broadcasts weights,
//! answers late joiners, tracks who is alive, publishes metrics and checkpoints.
//!
//! Everything Zenoh delivers is handled on Zenoh's threads only as far as decoding and
//! checking (`ingest`, and `network`: the queryables, liveliness); the training loop on this
//! thread owns the trainer and is the only writer of the replay buffer.

use crate::ingest::{self, Dims};
use crate::network::{self, Identity, Network};
use crate::roster::Roster;
use crate::supervisor::{sibling_actor_binary, Supervisor};
use crate::trainer::Trainer;
use actor::progress::Progress;
use proto::envelope;
use proto::keys::Keys;
use proto::metrics::{EpisodeMeans, LearnerMetrics, Spread};
use proto::session::ConnectArgs;
use proto::wire::{Credit, WeightsUpdate};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

/// How the distributed learner runs, besides its config.
#[derive(Debug, Clone, Default)]
pub struct Options {
    pub connect: ConnectArgs,
    /// Actor processes to start and supervise on this machine.
    pub local_actors: usize,
    /// The config file local actors are started with (the learner's own).
    pub config_path: PathBuf,
    pub show_progress: bool,
}

/// Rounds run between two looks at the network, so ingest and credit keep flowing.
const ROUNDS_PER_TURN: u64 = 4;

/// Trains until the configured episodes have finished, or `stop` is raised (Ctrl-C).
pub fn train(
    trainer: &mut Trainer,
    options: &Options,
    network: Network,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<()> {
    // Before any actor is granted credit: the demonstrations are the run's first episodes.
    trainer.play_demonstrations()?;
    let config = trainer.config.clone();
    let keys = Keys::new(&config.run.name);
    let fingerprint = config.fingerprint();
    let s = &config.scenario;
    let dims = Dims { agents: s.bodyguards, obs_dim: s.obs_dim(), act_dim: s.act_dim() };
    // New ones for every learner process, resumed or not: whatever was bound to an earlier
    // learner of this run is dropped by this one, and the other way round. The id is public
    // (in the liveliness token); the incarnation is told only to the actors welcomed.
    let (learner_id, incarnation) = (network::draw_token(), network::draw_token());
    let session = network.session;
    let zerr = |e: zenoh::Error| anyhow::anyhow!("zenoh: {e}");

    let roster = Arc::new(Mutex::new(Roster::default()));
    let expect = ingest::Expect { keys: keys.clone(), fingerprint, dims, incarnation };
    let ingest = ingest::subscribe(&session, expect, Arc::clone(&roster))?;
    let update = |trainer: &Trainer| WeightsUpdate { incarnation, weights: trainer.export() };
    let latest = Arc::new(Mutex::new(envelope::encode(&update(trainer), fingerprint)));
    // Droppable, like the credit and the metrics (Zenoh's default for a put): a blocking put
    // towards an actor whose link is cut stalls this loop until Zenoh gives that link up.
    // Nothing is lost by a drop: the next broadcast supersedes these weights, an actor that
    // joins fetches the newest, and credit is cumulative and re-sent with every report.
    let weights_pub = session
        .declare_publisher(keys.weights())
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::DataHigh)
        .wait()
        .map_err(zerr)?;
    let weights_version = Arc::new(std::sync::atomic::AtomicU64::new(trainer.rounds()));
    let me = Identity { learner_id, incarnation, fingerprint };
    let counters = &ingest.counters;
    let _latest_queryable =
        network::answer_weight_requests(&session, &keys, &roster, counters, &latest, fingerprint)?;
    let _hello_queryable = network::answer_hellos(&session, &keys, me, &roster, counters, &weights_version)?;
    let _alive_sub = network::watch_actors(&session, &keys, &roster)?;
    let (_learners_sub, other_learners) =
        network::watch_other_learners(&session, &keys, me, &config.run.name)?;
    let metrics_pub = session.declare_publisher(keys.learner_metrics()).wait().map_err(zerr)?;
    // Declared last: actors that see the learner alive find everything above ready.
    let _alive = session.liveliness().declare_token(keys.learner_alive(learner_id)).wait().map_err(zerr)?;
    // Where it can be reached: the endpoints it listens on, and the router it connected to (a
    // learner behind a router listens on nothing).
    let listening = options.connect.listen_endpoints(proto::session::Role::Learner);
    let connected = if session.info().routers_zid().wait().next().is_some() {
        options.connect.connect_endpoints(proto::session::Role::Learner)
    } else {
        "[]".into()
    };
    tracing::info!(run = %config.run.name, learner = %format!("{learner_id:016x}"), listen = ?listening, connected = %connected, "learner ready");

    let mut supervisor = start_local_actors(options, &config.run.name)?;
    let mut progress = options
        .show_progress
        .then(|| Progress::new("train", config.run.episodes, "episodes").resumed_at(trainer.episodes()));
    let mut report = Report::new(trainer, learner_id);
    let others = || other_learners.lock().expect("learners lock").len() as u64;
    let started = Instant::now();
    let mut last_broadcast = trainer.rounds();
    let mut last_checkpoint = trainer.rounds();
    let broadcast = |trainer: &Trainer| -> anyhow::Result<()> {
        let bytes = envelope::encode(&update(trainer), fingerprint);
        *latest.lock().expect("weights lock") = bytes.clone();
        weights_version.store(trainer.rounds(), Ordering::SeqCst);
        weights_pub.put(bytes).wait().map_err(|e| anyhow::anyhow!("zenoh: cannot publish weights: {e}"))
    };
    let send_credit = |actor: &str, session_token: u64, granted: u64, finished: bool| {
        let weights_version = weights_version.load(Ordering::SeqCst);
        let credit = Credit {
            incarnation,
            session: session_token,
            actor: actor.into(),
            granted,
            weights_version,
            finished,
        };
        session.put(keys.credit(actor), envelope::encode(&credit, fingerprint)).wait().map_err(zerr)
    };
    while !trainer.done() && !stop.load(Ordering::SeqCst) {
        let mut busy = false;
        while let Ok(batch) = ingest.batches.try_recv() {
            roster.lock().expect("roster lock").received(&batch.actor, batch.session, batch.len() as u64);
            report
                .lags
                .extend(batch.policy_version.iter().map(|&v| trainer.rounds().saturating_sub(v) as f64));
            report.episodes.extend(batch.episodes.iter().copied());
            trainer.ingest(&batch)?;
            busy = true;
            if trainer.done() {
                break;
            }
        }
        if trainer.train_due(ROUNDS_PER_TURN)? > 0 {
            busy = true;
            if trainer.rounds() - last_broadcast >= trainer.settings.weights_every_rounds {
                broadcast(trainer)?;
                last_broadcast = trainer.rounds();
            }
            if trainer.rounds() - last_checkpoint >= trainer.settings.checkpoint_every_rounds {
                trainer.checkpoint()?;
                last_checkpoint = trainer.rounds();
            }
        }
        let grants =
            roster.lock().expect("roster lock").grant(trainer.insert_allowance(), trainer.inserted());
        for (actor, session_token, granted) in grants {
            send_credit(&actor, session_token, granted, false)?;
        }
        if report.due(trainer) {
            for (actor, session_token, granted) in roster.lock().expect("roster lock").standing() {
                send_credit(&actor, session_token, granted, false)?;
            }
            let restarts = supervisor.as_ref().map_or(0, Supervisor::restarts);
            let state = if trainer.rounds() > 0 { "training" } else { "warming-up" };
            let m = report.close(
                trainer,
                &ingest,
                &roster.lock().expect("roster lock"),
                state,
                (restarts, others()),
                started,
            );
            let _ = metrics_pub.put(serde_json::to_vec(&m)?).wait();
            if let Some(p) = progress.as_mut() {
                p.set(trainer.episodes(), || crate::in_process::status(trainer));
            } else {
                tracing::info!("{} episodes, {}", trainer.episodes(), crate::in_process::status(trainer));
            }
        }
        if !busy {
            if let Ok(batch) = ingest.batches.recv_timeout(Duration::from_millis(2)) {
                roster.lock().expect("roster lock").received(&batch.actor, batch.session, batch.len() as u64);
                report.episodes.extend(batch.episodes.iter().copied());
                trainer.ingest(&batch)?;
            }
        }
    }

    // The end: the checkpoint and the exported policy first (they need no network, and a
    // stopped learner has only a few seconds), then the final weights and every actor told.
    trainer.checkpoint()?;
    let policy = trainer.write_policy(stop.load(Ordering::SeqCst))?;
    broadcast(trainer)?;
    let finished = !stop.load(Ordering::SeqCst);
    if finished {
        for (actor, session_token) in roster.lock().expect("roster lock").sessions() {
            let _ = send_credit(&actor, session_token, 0, true);
        }
        // Let the actors hear it and their last batches arrive (counted, not trained on), so
        // the final figures account for every transition sent.
        let deadline = Instant::now() + Duration::from_secs(3);
        while roster.lock().expect("roster lock").alive() > 0 && Instant::now() < deadline {
            while let Ok(batch) = ingest.batches.try_recv() {
                roster.lock().expect("roster lock").received(&batch.actor, batch.session, batch.len() as u64);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    let restarts = supervisor.as_ref().map_or(0, Supervisor::restarts);
    let state = if finished { "done" } else { "stopped" };
    let roster_now = roster.lock().expect("roster lock");
    let m = report.close(trainer, &ingest, &roster_now, state, (restarts, others()), started);
    drop(roster_now);
    let _ = metrics_pub.put(serde_json::to_vec(&m)?).wait();
    if let Some(p) = progress.as_mut() {
        p.finish(trainer.episodes(), &crate::in_process::status(trainer));
    }
    if let Some(s) = supervisor.as_mut() {
        s.shutdown();
    }
    // Give the last report time to leave before the session closes.
    std::thread::sleep(Duration::from_millis(200));
    tracing::info!(rounds = trainer.rounds(), episodes = trainer.episodes(), policy = %policy.display(), "learner {state}");
    Ok(())
}

fn start_local_actors(options: &Options, run: &str) -> anyhow::Result<Option<Supervisor>> {
    if options.local_actors == 0 {
        return Ok(None);
    }
    let binary = sibling_actor_binary()?;
    let connect = local_endpoint(&options.connect);
    let config = options.config_path.display().to_string();
    let ids: Vec<String> = (0..options.local_actors).map(|i| format!("{run}-local-{i}")).collect();
    let supervisor = Supervisor::start(&binary, ids, move |id, starts| {
        let seed = proto::config::fnv1a64(id.as_bytes()) ^ starts as u64;
        ["run", "--config", &config, "--id", id, "--seed", &seed.to_string(), "--connect", &connect]
            .iter()
            .map(|s| s.to_string())
            .collect()
    })?;
    Ok(Some(supervisor))
}

/// Where actors on this machine reach a learner listening on `connect.listen`.
fn local_endpoint(connect: &ConnectArgs) -> String {
    let listen = connect.listen.first().map(String::as_str).unwrap_or(proto::session::DEFAULT_LISTEN);
    listen.replace("0.0.0.0", "127.0.0.1").replace("[::]", "127.0.0.1")
}

/// The figures gathered between two metrics reports.
struct Report {
    learner_id: u64,
    every: Duration,
    at: Instant,
    rounds: u64,
    accepted: u64,
    /// The run's transitions when this process started: received and accepted count this
    /// process's traffic only, so they stay comparable after a resume.
    accepted_before_start: u64,
    lags: Vec<f64>,
    episodes: Vec<proto::wire::EpisodeSummary>,
}

impl Report {
    fn new(trainer: &Trainer, learner_id: u64) -> Report {
        Report {
            learner_id,
            every: Duration::from_secs_f64(trainer.settings.metrics_every_secs),
            at: Instant::now(),
            rounds: trainer.rounds(),
            accepted: trainer.inserted(),
            accepted_before_start: trainer.inserted(),
            lags: Vec::new(),
            episodes: Vec::new(),
        }
    }

    fn due(&self, _trainer: &Trainer) -> bool {
        self.at.elapsed() >= self.every
    }

    fn close(
        &mut self,
        trainer: &Trainer,
        ingest: &ingest::Ingest,
        roster: &Roster,
        state: &str,
        (restarts, other_learners): (u64, u64),
        started: Instant,
    ) -> LearnerMetrics {
        let secs = self.at.elapsed().as_secs_f64().max(1e-9);
        let (critic_loss, actor_loss) = trainer.losses();
        let n = self.episodes.len() as f64;
        let mean = |f: fn(&proto::wire::EpisodeSummary) -> f64| {
            self.episodes.iter().map(f).sum::<f64>() / n.max(1.0)
        };
        let m = LearnerMetrics {
            run: trainer.config.run.name.clone(),
            learner: format!("{:016x}", self.learner_id),
            elapsed_s: started.elapsed().as_secs_f64(),
            state: state.into(),
            rounds: trainer.rounds(),
            rounds_per_sec: (trainer.rounds() - self.rounds) as f64 / secs,
            weights_version: trainer.rounds(),
            episodes: trainer.episodes(),
            episodes_target: trainer.config.run.episodes,
            env_steps: trainer.inserted(),
            transitions_received: ingest.counters.transitions_received.load(Ordering::Relaxed),
            transitions_accepted: trainer.inserted() - self.accepted_before_start,
            transitions_per_sec: (trainer.inserted() - self.accepted) as f64 / secs,
            rejected: ingest.counters.rejected(),
            buffer_len: trainer.replay.len() as u64,
            buffer_capacity: trainer.replay.capacity() as u64,
            demonstrations: trainer.demonstrations.as_ref().map_or(0, |d| d.inserted()),
            replay_ratio: trainer.replay_ratio(),
            replay_ratio_target: trainer.schedule.target_ratio(),
            policy_lag: Spread::of(self.lags.iter().copied()),
            critic_loss,
            actor_loss,
            actors_alive: roster.alive() as u64,
            actor_joins: roster.joins,
            actor_leaves: roster.leaves,
            actor_restarts: restarts,
            other_learners,
            recent: EpisodeMeans {
                count: self.episodes.len() as u64,
                return_mean: mean(|e| e.return_mean),
                residual_threat: mean(|e| e.residual_threat),
                total_threat: mean(|e| e.total_threat),
                ring_violations: mean(|e| e.ring_violations as f64),
                goal_reached: mean(|e| e.goal_reached as u8 as f64),
            },
        };
        *self = Report {
            at: Instant::now(),
            rounds: trainer.rounds(),
            accepted: trainer.inserted(),
            lags: Vec::new(),
            episodes: Vec::new(),
            ..*self
        };
        m
    }
}
