//! Forged weights and credit, from a peer that went as far as joining the run itself (so it
//! knows the learner's incarnation, though not the actors' sessions): weights of another
//! incarnation, or claiming version 2^62, and `finished` credit of another incarnation or for
//! a session that is not the actor's. The actors drop all of it, count it by reason, log each
//! reason once, keep taking the real learner's weights and run to the end. `weights/latest`
//! answers the welcomed peer and no one else.

use crate::{LocalPair, Setup, RUN, SHORT};
use bodyguard_tests::*;
use proto::envelope::encode;
use proto::wire::{Credit, Hello, WeightsRequest, WeightsUpdate};
use std::collections::BTreeMap;
use std::time::Instant;

/// Copies of each forgery.
const COPIES: u64 = 3;

#[test]
fn forged_weights_and_credit_change_nothing_and_actors_follow_their_learner() {
    let run = "t-forgery";
    let setup = Setup::new("forgery", &small_config(run, 3000));
    let ep = &setup.ep;
    let LocalPair { mut learner, watcher, ids, fingerprint: fp, keys } =
        setup.start_learner_with_local_pair(run);
    for id in &ids {
        watcher.wait_actor(id, &format!("{id} to act with trained weights"), SHORT, |s| {
            working(&s.report) && s.report.policy_version > 0
        });
    }

    // The peer reads the learner's public id from its token and joins as "spy".
    let peer = open(client_config(ep, None, None)).expect("the peer's session");
    let learners = learner_ids(&peer, run);
    assert_eq!(learners.len(), 1, "{learners:?}");
    let learner_hex = format!("{:016x}", learners[0]);
    assert_eq!(watcher.last_learner().expect("a report").learner, learner_hex);
    let hello = Hello { learner: learners[0], instance: 1, actor: "spy".into(), sent: 0, envs: 1, batch: 8 };
    let welcome = say_hello(&peer, run, fp, &hello).expect("the spy's welcome");
    // weights/latest answers a welcomed session, with weights bound to the run's incarnation,
    // and no one else.
    let request = WeightsRequest { actor: "spy".into(), session: welcome.session };
    let real = fetch_weights(&peer, run, fp, &request).expect("weights for a welcomed session");
    assert_eq!(real.incarnation, welcome.incarnation);
    let guessed = WeightsRequest { session: welcome.session ^ 1, ..request };
    let refusal = fetch_weights(&peer, run, fp, &guessed).expect_err("weights for a guessed session");
    assert!(refusal.contains("welcomed sessions only"), "{refusal}");

    // The forgeries, each sent COPIES times.
    let version_before = watcher.last_learner().expect("a report").weights_version;
    let mut far_ahead = real.weights.clone();
    far_ahead.version = 1 << 62;
    let foreign = welcome.incarnation ^ 0x8000_0000_0000_0001;
    let mut expected: BTreeMap<String, u64> = BTreeMap::new();
    let mut count = |reason: &str, n: u64| *expected.entry(reason.to_string()).or_insert(0) += n;
    for _ in 0..COPIES {
        let stray = WeightsUpdate { incarnation: foreign, weights: far_ahead.clone() };
        deliver(&peer, keys.weights(), encode(&stray, fp));
        let impossible = WeightsUpdate { incarnation: welcome.incarnation, weights: far_ahead.clone() };
        deliver(&peer, keys.weights(), encode(&impossible, fp));
        for id in &ids {
            let stop = |incarnation, session| Credit {
                incarnation,
                session,
                actor: id.clone(),
                granted: 1 << 40,
                weights_version: 0,
                finished: true,
            };
            for credit in [
                stop(foreign, 0),
                stop(welcome.incarnation, welcome.session),
                stop(welcome.incarnation, welcome.session.wrapping_mul(0x9e37_79b9_7f4a_7c15)),
            ] {
                deliver(&peer, keys.credit(id), encode(&credit, fp));
            }
        }
    }
    count("foreign_incarnation", 2 * COPIES);
    count("impossible_version", COPIES);
    count("stale_session", 2 * COPIES);
    let forged_at = Instant::now();

    // Every actor counts them, and takes newer real weights after them.
    for id in &ids {
        watcher.wait_actor(id, &format!("{id} to count the forgeries"), SHORT, |s| {
            s.report.rejected == expected
        });
        watcher.wait_actor(id, &format!("{id} to follow the learner's weights"), SHORT, |s| {
            s.at > forged_at && working(&s.report) && s.report.policy_version > version_before
        });
    }

    let status = learner.wait_exit(RUN);
    assert!(status.success(), "learner: {status}\n{}", learner.tail(30));
    let last = watcher.wait_learner("the final learner report", SHORT, |m| m.state == "done");
    // The learner's one rejection: the guessed weights/latest request.
    assert_eq!(last.rejected, [("stale_session".to_string(), 1)].into(), "{:?}", last.rejected);
    let log = learner.lines();
    for id in &ids {
        let reports = watcher.actor(id);
        let done = reports.last().expect("the actor reported");
        assert_eq!(done.report.state, "done", "{id} did not run to the end: {:?}", done.report);
        assert!(reports[..reports.len() - 1].iter().all(|s| s.report.state != "done"), "{id} stopped early");
        assert!(reports.iter().all(|s| s.report.policy_version <= last.rounds), "{id} took forged weights");
        assert!(reports.iter().all(|s| s.report.credit_granted < 1 << 40), "{id} took forged credit");
        assert_eq!(done.report.rejected, expected, "{id}");
        assert_eq!(done.report.learner.as_deref(), Some(learner_hex.as_str()));
        for reason in expected.keys() {
            let lines = logged_reason(&log, reason, id);
            assert_eq!(lines, 1, "{id} logged {reason} {lines} times:\n{}", learner.tail(40));
        }
    }
}
