//! The learner's side of the protocol around training: joining the network (refused beyond
//! loopback without authentication, or when another learner of the run is there), answering
//! hellos and `weights/latest`, and watching who is alive — actors, and other learners.
//!
//! Everything here runs on Zenoh's callback threads and touches the trainer not at all: it
//! shares the roster (sessions, credit) and the newest encoded weights with the training loop.

use crate::ingest::IngestCounters;
use crate::roster::Roster;
use proto::envelope;
use proto::keys::Keys;
use proto::session::{ConnectArgs, Role};
use proto::wire::{Hello, WeightsRequest, Welcome};
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::pubsub::Subscriber;
use zenoh::query::Queryable;
use zenoh::sample::SampleKind;
use zenoh::Wait;

/// A random, non-zero 64-bit value (a learner id, a run incarnation, a session) from the
/// OS-seeded generator: a peer that does not see the run's traffic cannot guess one.
pub fn draw_token() -> u64 {
    loop {
        let token: u64 = rand::random();
        if token != 0 {
            return token;
        }
    }
}

/// Who this learner process is: the public id of its liveliness token, the run incarnation it
/// tells the actors it welcomes, and the fingerprint of its run.
#[derive(Debug, Clone, Copy)]
pub struct Identity {
    pub learner_id: u64,
    pub incarnation: u64,
    pub fingerprint: u64,
}

/// The learner's Zenoh session, opened (and checked for another learner of the run) before
/// anything is written to the run directory, so a learner that must not run harms nothing.
pub struct Network {
    pub session: zenoh::Session,
}

/// Joins the network as the learner of `run`: refuses to listen beyond loopback without
/// authentication (unless allowed), and refuses when another learner of `run` is there.
pub fn join(connect: &ConnectArgs, run: &str) -> anyhow::Result<Network> {
    let session = connect.open(Role::Learner)?;
    refuse_if_another_learner(&session, &Keys::new(run), connect)?;
    Ok(Network { session })
}

/// How long a learner that connects to others waits for its first connection before it looks
/// for another learner of its run, and how long it waits for their tokens.
const CONNECT_WAIT: Duration = Duration::from_secs(5);
const TOKEN_WAIT: Duration = Duration::from_secs(2);

/// Stops before anything is declared when another learner of this run is already on the
/// network (two learners with one run name would split its actors between them).
fn refuse_if_another_learner(
    session: &zenoh::Session,
    keys: &Keys,
    connect: &ConnectArgs,
) -> anyhow::Result<()> {
    let connects =
        connect.zenoh_config(Role::Learner)?.get_json("connect/endpoints").is_ok_and(|e| e.contains('/'));
    if connects {
        let deadline = Instant::now() + CONNECT_WAIT;
        let connected = || {
            session.info().routers_zid().wait().next().is_some()
                || session.info().peers_zid().wait().next().is_some()
        };
        while !connected() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        // The tokens of what it just reached follow the connection closely.
        std::thread::sleep(Duration::from_millis(200));
    }
    let replies =
        session.liveliness().get(keys.all_learners_alive()).timeout(TOKEN_WAIT).wait().map_err(zerr)?;
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            let token = sample.key_expr().as_str();
            if let Some(other) = keys.learner_of(token) {
                anyhow::bail!(
                    "another learner of this run is already on this Zenoh network (learner {other:016x}, token {token}); stop it first (then --resume its run directory to go on), or give this run another run.name"
                );
            }
        }
    }
    Ok(())
}

/// `weights/latest`: the newest weights (`latest`, encoded), for a welcomed session only.
/// Anything else gets an error reply and is counted by reason.
pub fn answer_weight_requests(
    session: &zenoh::Session,
    keys: &Keys,
    roster: &Arc<Mutex<Roster>>,
    counters: &Arc<IngestCounters>,
    latest: &Arc<Mutex<Vec<u8>>>,
    fingerprint: u64,
) -> anyhow::Result<Queryable<()>> {
    let (latest, roster, counters, key) =
        (Arc::clone(latest), Arc::clone(roster), Arc::clone(counters), keys.latest_weights());
    session
        .declare_queryable(keys.latest_weights())
        .callback(move |query| {
            let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let asker = envelope::decode::<WeightsRequest>(&bytes, fingerprint)
                .map_err(|e| (e.label(), e.to_string()))
                .and_then(|request| {
                    if roster.lock().expect("roster lock").welcomed(&request.actor, request.session) {
                        Ok(request)
                    } else {
                        Err((
                            "stale_session",
                            format!("{:?} asked for weights without a session", request.actor),
                        ))
                    }
                });
            let answer = match asker {
                Ok(_) => query.reply(&key, latest.lock().expect("weights lock").clone()).wait(),
                Err((reason, detail)) => {
                    counters.reject(reason, &key, &detail);
                    query.reply_err(format!("weights go to welcomed sessions only: {detail}")).wait()
                }
            };
            if let Err(e) = answer {
                tracing::warn!("cannot answer a weights query: {e}");
            }
        })
        .wait()
        .map_err(zerr)
}

/// `hello`: welcomes an actor that fits with a new session (the roster's), refuses one that
/// does not (saying why), and leaves unanswered a hello meant for another learner or under an
/// id another process works under. `version` is the newest weights' version.
pub fn answer_hellos(
    session: &zenoh::Session,
    keys: &Keys,
    me: Identity,
    roster: &Arc<Mutex<Roster>>,
    counters: &Arc<IngestCounters>,
    version: &Arc<AtomicU64>,
) -> anyhow::Result<Queryable<()>> {
    let (roster, key, version, counters) =
        (Arc::clone(roster), keys.hello(), Arc::clone(version), Arc::clone(counters));
    // Refusals are counted with the rejected transitions, by reason, and the first of each
    // reason is logged: a peer that keeps knocking cannot flood the log.
    let logged = Mutex::new(BTreeSet::new());
    session
        .declare_queryable(keys.hello())
        .callback(move |query| {
            let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let answer = match envelope::decode::<Hello>(&bytes, me.fingerprint) {
                // Unanswered, so the actor tries again (or another learner).
                Ok(hello) if hello.learner != me.learner_id => {
                    let detail = format!("a hello for learner {:016x} from {:?}", hello.learner, hello.actor);
                    return counters.reject("other_learner", &key, &detail);
                }
                Ok(hello) => {
                    let session = draw_token();
                    let Some(granted) = roster.lock().expect("roster lock").introduce(&hello, session) else {
                        let detail = format!(
                            "another process works as {:?}; its hello waits until that one is gone",
                            hello.actor
                        );
                        return counters.reject("id_in_use", &key, &detail);
                    };
                    let weights_version = version.load(Ordering::SeqCst);
                    let (learner, incarnation) = (me.learner_id, me.incarnation);
                    let welcome = Welcome { learner, incarnation, session, granted, weights_version };
                    tracing::info!(actor = %hello.actor, envs = hello.envs, "actor joined");
                    query.reply(&key, envelope::encode(&welcome, me.fingerprint)).wait()
                }
                Err(e) => {
                    let reason = refusal(&e);
                    counters.count_rejected(e.label());
                    let who = query
                        .parameters()
                        .get("actor")
                        .filter(|id| proto::keys::valid_id(id))
                        .map_or_else(|| "an actor".to_string(), |id| format!("actor {id:?}"));
                    if logged.lock().expect("refusals lock").insert(e.label()) {
                        tracing::warn!(
                            "refused {who}: {reason} (further {} refusals are counted, not logged)",
                            e.label()
                        );
                    }
                    query.reply_err(reason).wait()
                }
            };
            if let Err(e) = answer {
                tracing::warn!("cannot answer a hello: {e}");
            }
        })
        .wait()
        .map_err(zerr)
}

/// The refusal an actor reads when its hello does not fit this learner.
fn refusal(e: &envelope::WireError) -> String {
    match e {
        envelope::WireError::Fingerprint { got, expected } => format!(
            "its scenario or network shape (fingerprint {got:016x}) differs from the learner's ({expected:016x}); start it with the learner's config"
        ),
        other => format!("its hello does not fit: {other}"),
    }
}

/// Keeps the roster's liveliness up to date from the actors' tokens.
pub fn watch_actors(
    session: &zenoh::Session,
    keys: &Keys,
    roster: &Arc<Mutex<Roster>>,
) -> anyhow::Result<Subscriber<()>> {
    let (roster, keys) = (Arc::clone(roster), keys.clone());
    session
        .liveliness()
        .declare_subscriber(keys.all_actors_alive())
        .history(true)
        .callback(move |sample| {
            if let Some(id) = keys.actor_of(sample.key_expr().as_str()) {
                let mut roster = roster.lock().expect("roster lock");
                match sample.kind() {
                    SampleKind::Put => roster.seen_alive(id),
                    SampleKind::Delete => {
                        // Only one that joined "leaves" (a refused one never did).
                        if roster.gone(id) {
                            tracing::info!(actor = %id, "actor left");
                        }
                    }
                }
            }
        })
        .wait()
        .map_err(zerr)
}

/// The ids of the other learners of the run whose tokens are alive now.
pub type OtherLearners = Arc<Mutex<BTreeSet<u64>>>;

/// Watches for other learners of `run` on the network (one that slipped past `join`'s check,
/// or joined this network later): each is logged once; the set holds those alive now.
pub fn watch_other_learners(
    session: &zenoh::Session,
    keys: &Keys,
    me: Identity,
    run: &str,
) -> anyhow::Result<(Subscriber<()>, OtherLearners)> {
    let others = OtherLearners::default();
    let (seen, keys, run) = (Arc::clone(&others), keys.clone(), run.to_string());
    let subscriber = session
        .liveliness()
        .declare_subscriber(keys.all_learners_alive())
        .history(true)
        .callback(move |sample| {
            let Some(other) = keys.learner_of(sample.key_expr().as_str()).filter(|&i| i != me.learner_id) else {
                return;
            };
            let mut seen = seen.lock().expect("learners lock");
            match sample.kind() {
                SampleKind::Put if seen.insert(other) => tracing::warn!(
                    "another learner of run {run:?} ({other:016x}) joined this Zenoh network; this learner's actors stay with it and whatever the other sends is dropped, but stop one of them"
                ),
                SampleKind::Put => {}
                SampleKind::Delete => {
                    seen.remove(&other);
                }
            }
        })
        .wait()
        .map_err(zerr)?;
    Ok((subscriber, others))
}

fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}
