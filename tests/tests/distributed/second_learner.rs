//! A second learner with the same run name, config and run directory, joining the first one's
//! Zenoh network: it refuses to start, says why, and writes nothing. And a stray learner
//! token of the run (what a second learner that slipped in would show) changes nothing for the
//! first learner's actors, which stay with the learner that welcomed them; the first learner
//! notices it, logs it once and counts it in its metrics.

use crate::{arg, LocalPair, Setup, RUN, SHORT};
use bodyguard_tests::*;
use proto::envelope::encode;
use proto::wire::{Credit, PolicyWeights, WeightsUpdate};
use std::time::{Duration, Instant};
use zenoh::Wait as _;

#[test]
fn a_second_learner_of_the_run_is_refused_and_the_first_ones_actors_stay() {
    let run = "t-second";
    // Long enough that the first learner is still training when the stray leaves: at 3,000
    // episodes (under 3 s idle) it once finished before, and the stray's exit went unseen.
    let setup = Setup::new("second-learner", &small_config(run, 15000));
    let ep = &setup.ep;
    let LocalPair { learner: mut first, watcher, ids, fingerprint: fp, keys } =
        setup.start_learner_with_local_pair(run);
    for id in &ids {
        watcher.wait_actor(id, &format!("{id} to work"), SHORT, |s| {
            working(&s.report) && s.report.transitions_sent > 0
        });
    }
    let first_id = watcher.last_learner().expect("a report").learner;
    let metrics = setup.run_dir.join("metrics.jsonl");
    let rows_before = std::fs::read_to_string(&metrics).expect("metrics.jsonl").lines().count();

    // The second learner: same config, same run directory, its own port, connected to the first.
    let second_ep = endpoint(free_port());
    let args = [
        "--config",
        arg(&setup.config),
        "--run-dir",
        arg(&setup.run_dir),
        "--listen",
        &second_ep,
        "--connect",
        ep,
        "--local-actors",
        "2",
    ];
    let mut second = learner("second learner", &args);
    let status = second.wait_exit(SHORT);
    assert_eq!(status.code(), Some(2), "the second learner: {status}\n{}", second.tail(20));
    let error = second.wait_for_line("learner: error: ", SHORT);
    assert!(
        error.contains("another learner of this run is already on this Zenoh network")
            && error.contains(&first_id),
        "{error}"
    );
    assert!(second.lines_with("panicked").is_empty() && second.lines_with("learner ready").is_empty());
    assert!(second.lines_with("started local actor").is_empty(), "{}", second.tail(20));

    // A stray learner token of the run, with weights and credit of another incarnation.
    let peer = open(client_config(ep, None, None)).expect("the peer's session");
    let stray_id = 0x0123_4567_89ab_cdef_u64;
    let stray = peer.liveliness().declare_token(keys.learner_alive(stray_id)).wait().unwrap();
    let joined_at = Instant::now();
    watcher.wait_learner_after(joined_at, "the first learner to see the stray", SHORT, |m| {
        m.other_learners == 1
    });
    for id in &ids {
        let credit = Credit {
            incarnation: 7,
            session: 7,
            actor: id.clone(),
            granted: 1 << 40,
            weights_version: 0,
            finished: true,
        };
        deliver(&peer, keys.credit(id), encode(&credit, fp));
    }
    // (Another incarnation is dropped before its weights are even looked at.)
    let weights = PolicyWeights { version: 1 << 62, agents: vec![] };
    deliver(&peer, keys.weights(), encode(&WeightsUpdate { incarnation: 7, weights }, fp));
    std::thread::sleep(Duration::from_millis(500));
    drop(stray);
    watcher.wait_learner_after(Instant::now(), "the stray to be gone", SHORT, |m| m.other_learners == 0);

    let status = first.wait_exit(RUN);
    assert!(status.success(), "first learner: {status}\n{}", first.tail(30));
    let last = watcher.wait_learner("the final learner report", SHORT, |m| m.state == "done");
    assert_eq!(last.learner, first_id);
    assert!(last.rejected.is_empty(), "{:?}", last.rejected);
    assert_eq!(first.lines_with(&format!("another learner of run {run:?} ({stray_id:016x})")).len(), 1);
    // Its run directory went on as its own: every row it had, and more.
    let rows_after = std::fs::read_to_string(&metrics).expect("metrics.jsonl").lines().count();
    assert!(rows_after > rows_before, "{rows_before} rows before, {rows_after} after");
    let (rounds, _) = checkpoint_counters(&setup.run_dir.join("checkpoint")).expect("the final checkpoint");
    assert_eq!(rounds, last.rounds);
    for id in &ids {
        let reports = watcher.actor(id);
        let done = reports.last().expect("the actor reported");
        assert_eq!(done.report.state, "done", "{id}: {:?}", done.report);
        assert!(reports[..reports.len() - 1].iter().all(|s| s.report.state != "done"), "{id} stopped early");
        let served: Vec<&Option<String>> = reports.iter().map(|s| &s.report.learner).collect();
        assert!(
            served.iter().all(|l| l.is_none() || l.as_deref() == Some(first_id.as_str())),
            "{id} worked for another learner: {served:?}"
        );
        assert_eq!(
            done.report.rejected.get("foreign_incarnation"),
            Some(&2),
            "{id}: {:?}",
            done.report.rejected
        );
    }
}
