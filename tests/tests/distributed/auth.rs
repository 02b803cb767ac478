//! An authenticated run (`--auth-dictionary`): an actor with credentials trains; a peer
//! without them, or with a wrong password, cannot connect, so it can neither publish into the
//! run nor read its weights, and the learner's counters show nothing from it.

use crate::{arg, Setup, CREDENTIALS, RUN, SHORT};
use bodyguard_tests::*;
use std::time::{Duration, Instant};

#[test]
fn peers_without_credentials_reach_nothing_in_an_authenticated_run() {
    let run = "t-auth";
    let setup = Setup::new("auth", &small_config(run, 1500));
    let (config, ep) = (&setup.config, &setup.ep);
    let dictionary = setup.dir.write("users.txt", "trainer:s3cret-pass\nwatcher:another-pass\n");
    let mut learner = setup.start_learner(&["--auth-dictionary", arg(&dictionary)]);

    // Peers without credentials, or with a wrong password, cannot open a session at all.
    let timeout = Some(Duration::from_secs(2));
    for (who, credentials) in [("no credentials", None), ("a wrong password", Some(("trainer", "guess")))] {
        let started = Instant::now();
        let result = open(client_config(ep, credentials, timeout));
        assert!(result.is_err(), "a peer with {who} connected to an authenticated learner");
        assert!(started.elapsed() < SHORT);
    }
    // The same client with a user of the dictionary connects at once (so the failures above
    // are the authentication's doing).
    open(client_config(ep, Some(("watcher", "another-pass")), timeout)).expect("a peer with credentials");
    // A real actor without credentials keeps knocking in vain, and is never counted.
    let mut outsider = actor(&format!("{run}-outsider"), config, ep, &[]);

    let watcher = Watcher::with_config(run, client_config(ep, Some(("watcher", "another-pass")), None));
    let id = format!("{run}-member");
    let credentials = CREDENTIALS;
    let mut member = actor(&id, config, ep, &credentials);

    let status = learner.wait_exit(RUN);
    assert!(status.success(), "learner: {status}\n{}", learner.tail(30));
    assert!(member.wait_exit(SHORT).success(), "{}", member.tail(20));
    let last = watcher.wait_learner("the final learner report", SHORT, |m| m.state == "done");
    let done = watcher.wait_actor(&id, "the member's final report", SHORT, |s| s.report.state == "done");
    assert!(last.rounds > 0 && last.episodes >= 1500, "{last:?}");
    // Nothing from the outsiders: no join, no rejected message, not one transition beyond the
    // member's.
    assert_eq!((last.actor_joins, last.actor_leaves), (1, 1), "{last:?}");
    assert!(last.rejected.is_empty(), "{:?}", last.rejected);
    assert_eq!(last.transitions_received, done.report.transitions_sent);
    assert_eq!(watcher.actor_ids(), vec![id.clone()]);
    assert!(learner.lines_with("actor joined").iter().all(|l| l.contains(&id)), "{}", learner.tail(30));
    assert!(outsider.try_status().is_none(), "the outsider gave up: {}", outsider.tail(20));
    assert!(outsider.lines_with("joined the learner").is_empty(), "{}", outsider.tail(20));
}
