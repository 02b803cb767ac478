//! A peer that publishes garbage on every topic of a run, and asks garbage questions of its
//! queryables, while two local actors train: the learner drops it all, counts it by reason,
//! logs each reason once, stores none of it, and trains on; so do the actors, which count
//! what they dropped by reason too.

use crate::{Setup, RUN, SHORT};
use bodyguard_tests::*;
use proto::envelope::{encode, HEADER_LEN};
use proto::keys::Keys;
use proto::wire::{
    Credit, Hello, Layer, MlpWeights, PolicyWeights, TransitionBatch, WeightsRequest, WeightsUpdate, Welcome,
};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use zenoh::Wait as _;

/// Messages of each kind the peer sends per topic.
const EACH: u64 = 5;

/// A batch that fits the run in every respect (one transition), from `actor`.
fn valid_batch(actor: &str, obs_dim: usize, act_dim: usize) -> TransitionBatch {
    TransitionBatch {
        actor: actor.into(),
        incarnation: 0,
        session: 0,
        seq: 0,
        sent: 1,
        agents: 1,
        obs_dim: obs_dim as u32,
        act_dim: act_dim as u32,
        observations: vec![0.0; 2 * obs_dim].into(),
        obs_row: vec![0],
        next_obs_row: vec![1],
        actions: vec![0.0; act_dim].into(),
        rewards: vec![0.0].into(),
        terminal: vec![false],
        env: vec![0],
        episode: vec![0],
        policy_version: vec![0],
        labels: Default::default(),
        episodes: vec![],
    }
}

/// Pseudo-random bytes (never starting with the magic "BG").
fn noise(seed: u64, len: usize) -> Vec<u8> {
    let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut bytes: Vec<u8> = (0..len)
        .map(|_| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 56) as u8
        })
        .collect();
    if bytes.len() >= 2 && bytes[0] == b'B' {
        bytes[0] = b'X';
    }
    bytes
}

/// `bytes` with another protocol version in its header.
fn other_version(mut bytes: Vec<u8>) -> Vec<u8> {
    bytes[2] = bytes[2].wrapping_add(98);
    bytes
}

/// A valid header followed by a body that does not decode.
fn garbage_body(bytes: &[u8]) -> Vec<u8> {
    let mut out = bytes[..HEADER_LEN].to_vec();
    out.extend_from_slice(&[0xff; 40]);
    out
}

/// The garbage for one message type: (reason the learner gives, bytes), `EACH` of each.
fn garbage(valid: &[u8], wrong_fingerprint: Vec<u8>, wrong_kind: Vec<u8>) -> Vec<(&'static str, Vec<u8>)> {
    let mut all = Vec::new();
    for i in 0..EACH {
        all.push(("truncated", valid[..(i as usize * 3) % HEADER_LEN].to_vec()));
        all.push(("bad_magic", noise(i, 16 + 100 * i as usize)));
        all.push(("version", other_version(valid.to_vec())));
        all.push(("kind", wrong_kind.clone()));
        all.push(("fingerprint", wrong_fingerprint.clone()));
        all.push(("undecodable", garbage_body(valid)));
        all.push(("undecodable", valid[..valid.len() - 1 - i as usize].to_vec()));
    }
    all
}

/// Credit that would stop an actor and flood it with credit, were it believed.
fn forged_credit(actor: &str) -> Credit {
    Credit {
        incarnation: 0,
        session: 0,
        actor: actor.into(),
        granted: 1 << 40,
        weights_version: 0,
        finished: true,
    }
}

fn count(expected: &mut BTreeMap<String, u64>, reason: &str) {
    *expected.entry(reason.to_string()).or_insert(0) += 1;
}

#[test]
fn garbage_on_every_topic_is_dropped_counted_logged_once_and_never_stored() {
    let run = "t-hostile";
    let toml = small_config(run, 3000);
    let setup = Setup::new("hostile-peer", &toml);
    let parsed = proto::config::Config::parse(&toml).expect("the test config parses");
    let (fp, obs_dim, act_dim) = (parsed.fingerprint(), parsed.scenario.obs_dim(), parsed.scenario.act_dim());
    let ep = &setup.ep;
    let mut learner = setup.start_learner(&["--local-actors", "2"]);
    let watcher = Watcher::new(run, ep);
    let ids = [format!("{run}-local-0"), format!("{run}-local-1")];
    let training = watcher.wait_learner("training to start", SHORT, |m| m.rounds >= 20);

    let peer = open(client_config(ep, None, None)).expect("the hostile peer's session");
    let keys = Keys::new(run);
    let mut expected: BTreeMap<String, u64> = BTreeMap::new();

    // On tx/<id>: everything the envelope refuses, plus well-formed batches that do not fit.
    let batch = valid_batch("intruder", obs_dim, act_dim);
    let valid = encode(&batch, fp);
    let credit = forged_credit("intruder");
    let mut tx = garbage(&valid, encode(&batch, fp ^ 1), encode(&credit, fp));
    for _ in 0..EACH {
        let wide = TransitionBatch { obs_dim: obs_dim as u32 + 1, ..batch.clone() };
        tx.push(("dimensions", encode(&wide, fp)));
        let mut holed = batch.clone();
        holed.rewards.0.clear();
        tx.push(("dimensions", encode(&holed, fp)));
        let mut nan = batch.clone();
        nan.actions.0[0] = f32::NAN;
        tx.push(("dimensions", encode(&nan, fp)));
    }
    for (reason, bytes) in &tx {
        deliver(&peer, keys.transitions("intruder"), bytes.clone());
        count(&mut expected, reason);
    }
    for _ in 0..EACH {
        // A batch that fits, but on another actor's key; and on its own key, but bound to no
        // learner the peer could know of.
        deliver(&peer, keys.transitions("impostor"), valid.clone());
        count(&mut expected, "wrong_actor");
        deliver(&peer, keys.transitions("intruder"), valid.clone());
        count(&mut expected, "foreign_incarnation");
    }

    // On weights and credit/<id> (the actors' inputs): garbage, and messages of another
    // scenario that would stop the actors or flood them with credit if they were believed.
    let policy = PolicyWeights {
        version: 1 << 40,
        agents: vec![MlpWeights {
            layers: vec![Layer {
                inputs: obs_dim as u32,
                outputs: act_dim as u32,
                weight: vec![0.0; obs_dim * act_dim].into(),
                bias: vec![0.0; act_dim].into(),
            }],
        }],
    };
    let weights = WeightsUpdate { incarnation: 0, weights: policy };
    let valid_weights = encode(&weights, fp);
    // What each actor should count: the weights garbage reaches both, the credit garbage each.
    let mut actor_expected: BTreeMap<String, u64> = BTreeMap::new();
    for (reason, bytes) in garbage(&valid_weights, encode(&weights, fp ^ 1), encode(&batch, fp)) {
        deliver(&peer, keys.weights(), bytes);
        count(&mut actor_expected, reason);
    }
    // Well-formed weights and credit, but of no learner the peer could know of.
    deliver(&peer, keys.weights(), valid_weights.clone());
    count(&mut actor_expected, "foreign_incarnation");
    for id in &ids {
        let credit = forged_credit(id);
        let valid_credit = encode(&credit, fp);
        deliver(&peer, keys.credit(id), valid_credit.clone());
        if id == &ids[0] {
            count(&mut actor_expected, "foreign_incarnation");
        }
        for (reason, bytes) in garbage(&valid_credit, encode(&credit, fp ^ 1), encode(&batch, fp)) {
            deliver(&peer, keys.credit(id), bytes);
            if id == &ids[0] {
                count(&mut actor_expected, reason);
            }
        }
    }

    // Queries on hello: every one is refused, with a reason, and counted.
    let hello = Hello { learner: 0, instance: 1, actor: "intruder".into(), sent: 0, envs: 1, batch: 8 };
    let welcome = Welcome { learner: 0, incarnation: 0, session: 0, granted: 1 << 40, weights_version: 0 };
    let valid_hello = encode(&hello, fp);
    let hellos = garbage(&valid_hello, encode(&hello, fp ^ 1), encode(&welcome, fp));
    for (reason, bytes) in &hellos {
        let replies =
            peer.get(keys.hello()).payload(bytes.clone()).timeout(Duration::from_secs(5)).wait().unwrap();
        let reply = replies.recv().unwrap_or_else(|_| panic!("no answer to a {reason} hello"));
        let refusal = reply.result().expect_err("a garbage hello was welcomed");
        let text = String::from_utf8_lossy(&refusal.payload().to_bytes()).into_owned();
        assert!(!text.is_empty(), "a refusal without a reason");
        count(&mut expected, reason);
    }
    // Queries on weights/latest: garbage, and a well-formed request from a session never
    // welcomed. Each is refused, with a reason, counted, and hands over no weights.
    let request = WeightsRequest { actor: ids[0].clone(), session: 0x5eed };
    let valid_request = encode(&request, fp);
    let mut requests = garbage(&valid_request, encode(&request, fp ^ 1), encode(&hello, fp));
    requests.extend((0..EACH).map(|_| ("stale_session", valid_request.clone())));
    for (reason, bytes) in requests {
        let replies =
            peer.get(keys.latest_weights()).payload(bytes).timeout(Duration::from_secs(5)).wait().unwrap();
        let reply = replies.recv().expect("no answer to a weights/latest query");
        let refusal = reply.result().expect_err("weights/latest handed weights to a stranger");
        let text = String::from_utf8_lossy(&refusal.payload().to_bytes()).into_owned();
        assert!(text.contains("welcomed sessions only"), "{text}");
        count(&mut expected, reason);
    }
    let sent_at = Instant::now();

    // Counted by reason, exactly.
    let counted = watcher
        .wait_learner_after(sent_at, "the learner to count every rejected message", SHORT, |m| {
            m.rejected == expected
        })
        .report;
    // And training goes on after it, fed by both actors: neither was stopped by the peer's
    // "finished" credit, nor ran ahead on its credit.
    let later = watcher.wait_learner("rounds to keep rising", SHORT, |m| m.rounds >= counted.rounds + 200);
    assert!(later.rounds > training.rounds);
    for id in &ids {
        let sent_then = watcher.actor(id).last().map_or(0, |s| s.report.transitions_sent);
        watcher.wait_actor(id, &format!("{id} to work on after the garbage"), SHORT, |s| {
            s.at > sent_at && working(&s.report) && s.report.transitions_sent > sent_then
        });
    }

    let status = learner.wait_exit(RUN);
    assert!(status.success(), "learner: {status}");
    let last = watcher.wait_learner("the final learner report", SHORT, |m| m.state == "done");
    assert_eq!(last.rejected, expected, "rejections counted after the burst changed");

    // Logged once per reason: one line for each reason on tx, one for each on hello.
    let log = learner.lines();
    let mut dropped: BTreeMap<String, u64> = BTreeMap::new();
    let mut refused: BTreeMap<String, u64> = BTreeMap::new();
    for line in &log {
        let reason = line
            .split("(further ")
            .nth(1)
            .and_then(|rest| rest.split_whitespace().next())
            .unwrap_or("?")
            .to_string();
        if line.contains("dropped a message:") {
            *dropped.entry(reason).or_insert(0) += 1;
        } else if line.contains("refused an actor:") {
            *refused.entry(reason).or_insert(0) += 1;
        }
    }
    let once =
        |reasons: &[&str]| -> BTreeMap<String, u64> { reasons.iter().map(|r| (r.to_string(), 1)).collect() };
    let all = ["bad_magic", "fingerprint", "kind", "truncated", "undecodable", "version"];
    let tx_reasons: Vec<&str> = all
        .iter()
        .copied()
        .chain(["dimensions", "wrong_actor", "foreign_incarnation", "stale_session"])
        .collect();
    assert_eq!(dropped, once(&tx_reasons), "tx and weights/latest rejections are not logged once per reason");
    assert_eq!(refused, once(&all), "hello refusals are not logged once per reason");
    // Each actor logged the first dropped weights or credit message of each reason, and no more.
    for id in &ids {
        let mut logged: BTreeMap<String, u64> = BTreeMap::new();
        for line in log.iter().filter(|l| l.contains("message that does not fit") && l.contains(id.as_str()))
        {
            let reason =
                line.split("(further ").nth(1).and_then(|r| r.split_whitespace().next()).unwrap_or("?");
            *logged.entry(reason.to_string()).or_insert(0) += 1;
        }
        let actor_reasons: Vec<&str> = all.iter().copied().chain(["foreign_incarnation"]).collect();
        assert_eq!(logged, once(&actor_reasons), "{id}'s dropped-message lines:\n{}", learner.tail(40));
    }

    // None of it was stored, and the actors were neither stopped nor flooded with credit: the
    // learner received exactly what the two actors sent, and they ran to the end.
    let mut sent = 0;
    for id in &ids {
        let reports = watcher.actor(id);
        let done = reports.last().expect("the actor reported");
        assert_eq!(done.report.state, "done", "{id} did not run to the end: {:?}", done.report);
        assert!(reports[..reports.len() - 1].iter().all(|s| s.report.state != "done"), "{id} stopped early");
        assert!(done.report.policy_version < 1 << 40, "{id} took the peer's weights");
        assert!(done.report.credit_granted < 1 << 40, "{id} took the peer's credit");
        assert_eq!(done.report.rejected, actor_expected, "{id}'s dropped messages by reason");
        sent += done.report.transitions_sent;
    }
    assert_eq!(last.transitions_received, sent, "received {} ≠ sent {sent}", last.transitions_received);
    assert!(last.transitions_accepted <= sent);
    assert_eq!(last.actor_restarts, 0, "a local actor crashed");
    assert!(watcher.actor_ids().iter().all(|id| ids.contains(id)), "{:?}", watcher.actor_ids());
}
