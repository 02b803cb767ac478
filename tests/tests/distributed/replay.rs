//! A real batch, captured as it passes the router, republished thousands of times under its
//! own actor's key and under the other actor's: the learner admits none of it (each copy is
//! counted as `replayed` or `wrong_actor`, each reason logged once), so the buffer, the
//! episode count and the replay ratio are what the two honest actors alone make of them.

use crate::{LocalPair, Setup, RUN, SHORT};
use bodyguard_tests::*;
use proto::wire::TransitionBatch;
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::Wait as _;

/// Copies of the captured batch published under each key.
const REPLAYS: u64 = 3000;

/// A batch as it went by: its bytes, and what they say.
type Capture = Option<(Vec<u8>, TransitionBatch)>;

#[test]
fn a_captured_batch_replayed_under_any_key_adds_nothing() {
    let run = "t-replay";
    let setup = Setup::new("replay", &small_config(run, 3000));
    let ep = &setup.ep;
    let LocalPair { mut learner, watcher, ids, fingerprint: fp, keys } =
        setup.start_learner_with_local_pair(run);

    // Listen to actor 0's batches as any peer of the network can, and keep one that closes an
    // episode (so that a replay accepted would show in the episode count too).
    let peer = open(client_config(ep, None, None)).expect("the peer's session");
    let captured: Arc<Mutex<Capture>> = Arc::default();
    let subscriber = {
        let captured = Arc::clone(&captured);
        peer.declare_subscriber(keys.transitions(&ids[0]))
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes().into_owned();
                let mut slot = captured.lock().unwrap();
                if slot.is_none() {
                    let batch: TransitionBatch = proto::envelope::decode(&bytes, fp).expect("a real batch");
                    if !batch.episodes.is_empty() {
                        *slot = Some((bytes, batch));
                    }
                }
            })
            .wait()
            .unwrap()
    };
    watcher.wait_learner("training to start", SHORT, |m| m.rounds >= 20);
    let deadline = Instant::now() + SHORT;
    let (bytes, batch) = loop {
        if let Some(found) = captured.lock().unwrap().clone() {
            break found;
        }
        assert!(Instant::now() < deadline, "no batch of {} closed an episode", ids[0]);
        std::thread::sleep(Duration::from_millis(20));
    };
    drop(subscriber);
    // The original has been admitted by the time the learner reports again.
    let captured_at = Instant::now();
    watcher.wait_learner_after(captured_at, "a report after the capture", SHORT, |_| true);

    for key in [keys.transitions(&ids[0]), keys.transitions(&ids[1])] {
        let publisher =
            peer.declare_publisher(key).congestion_control(CongestionControl::Block).wait().unwrap();
        for _ in 0..REPLAYS {
            publisher.put(bytes.clone()).wait().unwrap();
        }
    }
    let expected: BTreeMap<String, u64> =
        [("replayed".to_string(), REPLAYS), ("wrong_actor".to_string(), REPLAYS)].into();
    let sent_at = Instant::now();
    watcher.wait_learner_after(sent_at, "every copy to be counted", SHORT, |m| m.rejected == expected);

    let status = learner.wait_exit(RUN);
    assert!(status.success(), "learner: {status}\n{}", learner.tail(30));
    let last = watcher.wait_learner("the final learner report", SHORT, |m| m.state == "done");
    assert_eq!(last.rejected, expected, "{last:?}");

    // The learner holds what the actors sent and nothing more: every transition received was
    // sent once, and no more episodes were counted than the actors played (each accepted
    // copy would have added {} episodes).
    let (mut sent, mut played) = (0, 0);
    for id in &ids {
        let done =
            watcher.wait_actor(id, &format!("{id}'s final report"), SHORT, |s| s.report.state == "done");
        sent += done.report.transitions_sent;
        played += done.report.episodes;
    }
    assert_eq!(last.transitions_received, sent, "received {} ≠ sent {sent}", last.transitions_received);
    assert!(last.transitions_accepted <= sent && last.buffer_len <= last.transitions_accepted, "{last:?}");
    assert!(
        last.episodes <= played,
        "the learner counted {} episodes, the actors played {played} (a copy carries {})",
        last.episodes,
        batch.episodes.len()
    );
    // The replay ratio held its target throughout.
    let within = |ratio: f64, target: f64| (ratio / target - 1.0).abs() <= 0.05;
    for seen in watcher.learner().iter().filter(|s| s.report.rounds >= 200) {
        let m = &seen.report;
        assert!(within(m.replay_ratio, m.replay_ratio_target), "replay ratio {m:?}");
    }
    assert!(within(last.replay_ratio, last.replay_ratio_target), "final replay ratio {last:?}");

    // Each reason logged once.
    let log = learner.lines();
    for reason in ["replayed", "wrong_actor"] {
        assert_eq!(logged_reason(&log, reason, "dropped a message"), 1, "{reason}:\n{}", learner.tail(40));
    }
}
