//! A second actor process started under the id of one at work: the learner leaves its hello
//! unanswered while the first one's token lives (counted as `id_in_use`, logged once), so it
//! takes no session, no credit and no weights, and the first one works on undisturbed.

use crate::{Setup, RUN, SHORT};
use bodyguard_tests::*;

#[test]
fn a_second_actor_under_a_working_actors_id_waits_and_takes_nothing() {
    let run = "t-duplicate";
    let setup = Setup::new("duplicate-id", &small_config(run, 2000));
    let (config, ep) = (&setup.config, &setup.ep);
    let mut learner = setup.start_learner(&[]);
    let watcher = Watcher::new(run, ep);
    let id = format!("{run}-a0");
    let mut first = actor(&id, config, ep, &[]);
    first.wait_for_line("joined the learner", SHORT);
    watcher.wait_actor(&id, "the first actor to work", SHORT, |s| {
        working(&s.report) && s.report.transitions_sent > 0
    });

    let mut duplicate = actor(&id, config, ep, &[]);
    watcher.wait_learner("the duplicate's hellos to be counted", SHORT, |m| {
        m.rejected.get("id_in_use").is_some_and(|&n| n >= 3)
    });

    // Until the end of training the duplicate was never welcomed (what happens once the first
    // one has gone is another matter: then the id is free).
    let done = watcher.wait_actor(&id, "the first actor's final report", RUN, |s| s.report.state == "done");
    assert!(duplicate.lines_with("joined the learner").is_empty(), "{}", duplicate.tail(20));
    assert_eq!(learner.lines_with("actor joined").len(), 1, "{}", learner.tail(30));
    assert!(duplicate.try_status().is_none(), "the duplicate gave up: {}", duplicate.tail(20));

    let status = learner.wait_exit(RUN);
    assert!(status.success(), "learner: {status}\n{}", learner.tail(30));
    assert!(first.wait_exit(SHORT).success(), "{}", first.tail(20));
    let last = watcher.wait_learner("the final learner report", SHORT, |m| m.state == "done");
    assert_eq!(last.transitions_received, done.report.transitions_sent, "{last:?}");
    assert_eq!(last.rejected.keys().collect::<Vec<_>>(), ["id_in_use"], "{:?}", last.rejected);
    assert_eq!(logged_reason(&learner.lines(), "id_in_use", "dropped a message"), 1, "{}", learner.tail(30));
    assert_eq!(first.lines_with("joined the learner").len(), 1);
}
