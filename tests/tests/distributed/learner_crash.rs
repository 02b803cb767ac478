//! `kill -9` of the learner mid-run, then `learner train --resume` on the same port: the two
//! actors (started by the test, not by the learner) rejoin by themselves, and nothing that was
//! checkpointed is lost.

use crate::{arg, Setup, RUN, SHORT};
use bodyguard_tests::*;
use std::time::Instant;

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_and_its_actors_rejoin() {
    let run = "t-learner-crash";
    let setup = Setup::new("learner-crash", &small_config(run, 4000));
    let (config, ep, run_dir) = (&setup.config, &setup.ep, &setup.run_dir);
    let mut first = setup.start_learner(&[]);
    let watcher = Watcher::new(run, ep);
    let ids = [format!("{run}-a0"), format!("{run}-a1")];
    let mut actors: Vec<Proc> = ids.iter().map(|id| actor(id, config, ep, &[])).collect();

    for id in &ids {
        watcher.wait_actor(id, &format!("{id} to work"), SHORT, |s| {
            working(&s.report) && s.report.transitions_sent > 0
        });
    }
    let before = watcher.wait_learner("a few checkpoints' worth of rounds", SHORT, |m| m.rounds >= 300);
    assert!(before.actor_joins >= 2, "{before:?}");
    first.kill9();
    let killed_at = Instant::now();
    let last_before = watcher.last_learner().expect("a report");
    let checkpoint = run_dir.join("checkpoint");
    let (rounds, episodes) = checkpoint_counters(&checkpoint).expect("the checkpoint left behind");
    assert!(rounds >= 250, "the newest checkpoint holds {rounds} rounds (learner at {})", last_before.rounds);
    let log_before = std::fs::read_to_string(run_dir.join("metrics.jsonl")).expect("metrics.jsonl");
    assert!(log_before.lines().count() >= 3, "metrics.jsonl before the kill:\n{log_before}");
    // The actors outlive their learner, paused, waiting for the next one.
    std::thread::sleep(std::time::Duration::from_millis(500));
    for a in &mut actors {
        assert!(a.try_status().is_none(), "{} ended with its learner\n{}", a.name, a.tail(20));
    }

    let mut second = learner("resumed learner", &["--resume", arg(run_dir), "--listen", ep]);
    second.wait_for_line("learner ready", SHORT);
    let resumed = second.wait_for_line("resumed ", SHORT);
    assert!(resumed.contains(&format!("rounds={rounds}")), "{resumed}");

    // The resumed learner starts where the checkpoint stopped, never earlier.
    let first_report =
        watcher.wait_learner_after(killed_at, "the resumed learner's first report", SHORT, |_| true);
    assert!(
        first_report.report.rounds >= rounds && first_report.report.episodes >= episodes,
        "resumed at {} rounds, {} episodes; the checkpoint held {rounds}, {episodes}",
        first_report.report.rounds,
        first_report.report.episodes
    );
    // The actors rejoin by themselves: each says hello again, goes back to work (`running`, or
    // `waiting-for-credit`: see `working`) and sends more, and the new learner counts them.
    for (id, a) in ids.iter().zip(&actors) {
        a.wait_for_lines(&format!("joined the learner actor={id} "), 2, SHORT);
        let sent_before =
            watcher.actor(id).iter().filter(|s| s.at < killed_at).map(|s| s.report.transitions_sent).max();
        let sent_before = sent_before.unwrap_or_else(|| panic!("{id} never reported before the kill"));
        watcher.wait_actor(id, &format!("{id} to work for the resumed learner"), SHORT, |s| {
            s.at > killed_at && working(&s.report) && s.report.transitions_sent > sent_before
        });
    }
    watcher.wait_learner_after(killed_at, "the resumed learner to count both actors", SHORT, |m| {
        m.actor_joins >= 2 && m.actors_alive == 2
    });
    let trained = watcher.wait_learner_after(killed_at, "the resumed learner to train", SHORT, |m| {
        m.state == "training" && m.rounds > first_report.report.rounds + 100
    });
    assert!(trained.report.rounds > rounds);

    let status = second.wait_exit(RUN);
    assert!(status.success(), "resumed learner: {status}\n{}", second.tail(30));
    for a in &mut actors {
        let status = a.wait_exit(SHORT);
        assert!(status.success(), "{}: {status}\n{}", a.name, a.tail(20));
    }
    let last = watcher.wait_learner("the final report", SHORT, |m| m.state == "done");
    assert!(last.episodes >= 4000 && last.rounds > trained.report.rounds, "{last:?}");
    // metrics.jsonl still holds every row written before the kill, and more after them.
    let log_after = std::fs::read_to_string(run_dir.join("metrics.jsonl")).expect("metrics.jsonl");
    assert!(log_after.starts_with(&log_before), "rows written before the kill were lost");
    assert!(log_after.lines().count() > log_before.lines().count());
    for line in log_after.lines() {
        serde_json::from_str::<serde_json::Value>(line).unwrap_or_else(|e| panic!("{e}: {line}"));
    }
    let (final_rounds, _) = checkpoint_counters(&checkpoint).unwrap();
    assert_eq!(final_rounds, last.rounds, "the final checkpoint");
}
