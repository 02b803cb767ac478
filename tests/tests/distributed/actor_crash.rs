//! `kill -9` of a local actor mid-run: the learner trains on, its supervisor restarts the
//! actor, and the new process rejoins with the latest weights.

use crate::{Setup, RUN, SHORT};
use bodyguard_tests::*;
use std::time::Instant;

#[test]
fn a_killed_local_actor_is_restarted_and_rejoins_with_the_latest_weights() {
    let run = "t-actor-crash";
    let setup = Setup::new("actor-crash", &small_config(run, 4000));
    let ep = &setup.ep;
    let mut learner = setup.start_learner(&["--local-actors", "2"]);
    let watcher = Watcher::new(run, ep);
    let victim = format!("{run}-local-0");
    let started = format!("started local actor actor={victim} ");
    let first_pid = pid_field(&learner.wait_for_line(&started, SHORT));
    watcher.wait_actor(&victim, "the actor to act with trained weights", SHORT, |s| {
        working(&s.report) && s.report.policy_version > 0
    });
    let before = watcher.wait_learner("a couple of hundred rounds", SHORT, |m| m.rounds >= 200);

    // The newest version the learner had reported when the actor died.
    let version_at_kill = watcher.last_learner().expect("a report").weights_version;
    let killed_at = Instant::now();
    signal(first_pid, 9);

    let starts = learner.wait_for_lines(&started, 2, SHORT);
    let second_pid = pid_field(&starts[1]);
    assert_ne!(first_pid, second_pid, "{starts:?}");
    watcher.wait_learner("the restart to be counted", SHORT, |m| m.actor_restarts >= 1);

    // The new process said hello, was welcomed with weights at least as new as those at the
    // kill, and acts with them: its first report (its clock started after the kill) shows it.
    let joined = learner.wait_for_lines(&format!("joined the learner actor={victim} "), 2, SHORT);
    let welcomed: u64 = joined[1]
        .split_whitespace()
        .find_map(|w| w.strip_prefix("weights="))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no weights= in {:?}", joined[1]));
    assert!(welcomed >= version_at_kill, "welcomed with version {welcomed} < {version_at_kill} at the kill");
    let first_report = watcher.wait_actor(&victim, "the restarted actor's first report", SHORT, |s| {
        s.at > killed_at && s.report.elapsed_s < (s.at - killed_at).as_secs_f64()
    });
    assert!(
        first_report.report.policy_version >= version_at_kill,
        "the restarted actor acts with version {} < {version_at_kill} at the kill",
        first_report.report.policy_version
    );
    watcher.wait_actor(&victim, "the restarted actor to run", SHORT, |s| {
        s.at > killed_at && working(&s.report) && s.report.transitions_sent > 0
    });

    // The learner went on, and finishes the run.
    let after = watcher.wait_learner("training to go on", SHORT, |m| m.rounds >= before.rounds + 300);
    assert!(after.actors_alive >= 1);
    let status = learner.wait_exit(RUN);
    assert!(status.success(), "learner: {status}\n{}", learner.tail(30));
    let last = watcher.wait_learner("the final learner report", SHORT, |m| m.state == "done");
    assert!(last.actor_restarts >= 1, "{last:?}");
    assert!(last.actor_leaves >= 1 && last.actor_joins >= 3, "{last:?}");
    assert!(last.rejected.is_empty(), "{:?}", last.rejected);
}
