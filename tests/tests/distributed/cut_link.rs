//! Across namespace hosts (a learner host and two actor hosts on a bridge, direct layout): one
//! actor host's link is cut for 20 s while training goes on. The learner's reports keep coming
//! (never silent for 3 s); the uncut actor keeps at least half its own rate of transitions,
//! and the learner at least half its rounds per transition received, so nothing waits on the
//! cut link; the cut actor is declared gone within 15 s of the cut and is back within 15 s of
//! the link's return; the run finishes. Needs root and `ip`; elsewhere it prints `SKIPPED` and
//! checks nothing.

use crate::{Setup, CREDENTIALS, RUN, SHORT};
use bodyguard_tests::hosts::{reports, wait_actor, wait_learner, Hosts};
use bodyguard_tests::*;
use proto::metrics::{ActorMetrics, LearnerMetrics};
use std::time::Duration;

const EPISODES: u64 = 40_000;
const CUT: Duration = Duration::from_secs(20);
const GONE_WITHIN: f64 = 15.0;
const BACK_WITHIN: f64 = 15.0;
const SILENT_AT_MOST: f64 = 3.0;

#[test]
fn a_cut_actor_link_neither_stalls_the_learner_nor_keeps_the_actor_out() {
    let run = "t-cut-link";
    let Some(hosts) = Hosts::new("cut_link", &["learner", "a", "b"]) else { return };
    // Enough to outlast the cut and the rejoin: 60 s where this config trains 650 episodes a
    // second, 160 s on a two-core machine where it trains 250.
    let setup = Setup::new("cut-link", &small_config(run, EPISODES));
    let (ep, mut learner, tap) = setup.start_authenticated_learner_on(&hosts, run);
    let ids = [format!("{run}-a"), format!("{run}-b")];
    let mut actors: Vec<Proc> = ["a", "b"]
        .iter()
        .zip(&ids)
        .map(|(host, id)| setup.start_actor_on(&hosts, host, id, &ep, &[], &CREDENTIALS))
        .collect();
    // The uncut actor's latest report, taken with each learner report the rates are measured
    // between. Actors report less often than the learner, so the first may come after it.
    let uncut = || reports(&tap).1.into_iter().rev().find(|m| m.actor == ids[0]);
    wait_learner(&tap, "both actors training", RUN, |m| m.actors_alive == 2 && m.rounds >= 100);
    wait_actor(&tap, &ids[0], "any figures", SHORT, |_| true);
    let uncut_warm = uncut().expect("a report of actor a");
    let warm = reports(&tap).0.last().cloned().expect("a report");
    // The rates before the cut, over three seconds of training with both actors.
    std::thread::sleep(Duration::from_secs(3));
    let before = reports(&tap).0.last().cloned().expect("a report");
    let uncut_before = uncut().expect("a report of actor a");

    hosts.set_link("b", false);
    let cut_at = reports(&tap).0.last().expect("a report").elapsed_s;
    std::thread::sleep(CUT);
    let restored_at = reports(&tap).0.last().expect("a report").elapsed_s;
    let uncut_restored = uncut().expect("a report of actor a");
    hosts.set_link("b", true);
    let back = wait_learner(&tap, "actor b back", Duration::from_secs(40), |m| {
        assert!(m.state != "done", "the run finished before b could rejoin: raise EPISODES");
        m.elapsed_s > restored_at && m.actors_alive == 2
    });

    // The rest of the run takes what this machine's rate so far says, not a fixed time: the
    // same 40,000 episodes have taken 60 s on one two-core machine and 160 s on another.
    let rate = back.episodes as f64 / back.elapsed_s.max(1e-3);
    let left = EPISODES.saturating_sub(back.episodes) as f64 / rate.max(1.0);
    let status = learner.wait_exit(RUN.max(Duration::from_secs_f64(2.0 * left) + SHORT));
    assert!(status.success(), "learner: {status}\n{}", learner.tail(30));
    for a in &mut actors {
        let status = a.wait_exit(SHORT);
        assert!(status.success(), "{}: {status}\n{}", a.name, a.tail(20));
    }
    let (learner_reports, _) = reports(&tap);
    let during: Vec<&LearnerMetrics> = learner_reports
        .iter()
        .filter(|m| m.elapsed_s >= cut_at - 1.0 && m.elapsed_s <= back.elapsed_s)
        .collect();
    let longest_silence = during.windows(2).map(|w| w[1].elapsed_s - w[0].elapsed_s).fold(0.0, f64::max);
    let gone = learner_reports
        .iter()
        .find(|m| m.elapsed_s > cut_at && m.actors_alive == 1)
        .expect("b declared gone");
    let at_restore = learner_reports.iter().rev().find(|m| m.elapsed_s <= restored_at).expect("a report");
    // Rounds per second follow the data (the learner keeps its replay ratio), so with one of two
    // actors cut they may fairly halve. What a stall would show is the uncut actor held back
    // (its credit comes from the learner) or the learner training less on what still arrives.
    let per_second = |from: &LearnerMetrics, to: &LearnerMetrics| {
        (to.rounds - from.rounds) as f64 / (to.elapsed_s - from.elapsed_s)
    };
    let per_transition = |from: &LearnerMetrics, to: &LearnerMetrics| {
        let received = to.transitions_accepted - from.transitions_accepted;
        assert!(received > 0, "no transition arrived between {from:?} and {to:?}");
        (to.rounds - from.rounds) as f64 / received as f64
    };
    let sent_per_second = |from: &ActorMetrics, to: &ActorMetrics| {
        (to.transitions_sent - from.transitions_sent) as f64 / (to.elapsed_s - from.elapsed_s)
    };
    let (uncut_sent_before, uncut_sent_during) =
        (sent_per_second(&uncut_warm, &uncut_before), sent_per_second(&uncut_before, &uncut_restored));
    let (rounds_per_transition_before, rounds_per_transition_during) =
        (per_transition(&warm, &before), per_transition(&before, at_restore));
    eprintln!(
        "cut_link: longest silence {longest_silence:.2} s; b declared gone {:.1} s after the cut, back {:.1} s after the link returned; rounds/s {:.1} before, {:.1} during; actor a sent {uncut_sent_before:.0}/s before, {uncut_sent_during:.0}/s during; rounds per transition {rounds_per_transition_before:.4} before, {rounds_per_transition_during:.4} during",
        gone.elapsed_s - cut_at,
        back.elapsed_s - restored_at,
        per_second(&warm, &before),
        per_second(&before, at_restore),
    );
    assert!(longest_silence <= SILENT_AT_MOST, "the learner was silent for {longest_silence:.2} s");
    assert!(
        gone.elapsed_s - cut_at <= GONE_WITHIN,
        "b declared gone {:.1} s after the cut",
        gone.elapsed_s - cut_at
    );
    assert!(gone.actor_leaves >= 1, "{gone:?}");
    assert!(
        back.elapsed_s - restored_at <= BACK_WITHIN,
        "b back {:.1} s after the link",
        back.elapsed_s - restored_at
    );
    assert!(
        uncut_sent_during > uncut_sent_before / 2.0,
        "the uncut actor's transitions/s fell from {uncut_sent_before:.0} to {uncut_sent_during:.0} during the cut"
    );
    assert!(
        rounds_per_transition_during > rounds_per_transition_before / 2.0,
        "the learner's rounds per transition fell from {rounds_per_transition_before:.4} to {rounds_per_transition_during:.4} during the cut"
    );
    let last = learner_reports.last().expect("a report");
    assert_eq!(last.state, "done", "{last:?}");
    assert!(last.episodes >= EPISODES, "{last:?}");
    assert!(
        learner.lines_with(&format!("actor joined actor={} ", ids[1])).len() >= 2,
        "{}",
        learner.tail(30)
    );
    drop(actors);
    drop(tap);
    drop(learner);
    drop(hosts);
}
