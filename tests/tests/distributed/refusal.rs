//! An actor started with another scenario than the learner's is refused, and both sides say
//! so clearly; the learner carries on with the actors that fit.

use crate::{Setup, RUN, SHORT};
use bodyguard_tests::*;

#[test]
fn an_actor_of_another_scenario_is_refused_clearly_on_both_sides() {
    let run = "t-refusal";
    let setup = Setup::new("refusal", &small_config(run, 300));
    let (config, ep) = (&setup.config, &setup.ep);
    // Same run, one more bystander: another scenario, so another fingerprint.
    let other = setup.dir.write("other.toml", &small_config_with(run, 300, 4));
    let mut learner = setup.start_learner(&[]);
    let watcher = Watcher::new(run, ep);

    let mut misfit = actor(&format!("{run}-misfit"), &other, ep, &[]);
    let status = misfit.wait_exit(SHORT);
    assert_eq!(status.code(), Some(2), "the refused actor's exit: {status}\n{}", misfit.tail(20));
    let error = misfit.wait_for_line("actor: error: the learner refused this actor: ", SHORT);
    assert!(
        error.contains("scenario") && error.contains("fingerprint") && error.contains("learner's config"),
        "the refusal does not say why: {error}"
    );
    assert!(
        misfit.lines().iter().all(|l| !l.contains("panicked") && !l.contains("RUST_BACKTRACE")),
        "the refused actor panicked:\n{}",
        misfit.tail(20)
    );
    let refused = learner.wait_for_line(&format!("refused actor \"{run}-misfit\": "), SHORT);
    assert!(refused.contains("fingerprint"), "the learner's line does not say why: {refused}");
    watcher.wait_learner("the refusal to be counted", SHORT, |m| m.rejected.get("fingerprint") == Some(&1));

    // The learner is unharmed: an actor that fits joins and the run finishes.
    let mut fit = actor(&format!("{run}-fit"), config, ep, &[]);
    let status = learner.wait_exit(RUN);
    assert!(status.success(), "learner: {status}\n{}", learner.tail(30));
    assert!(fit.wait_exit(SHORT).success(), "{}", fit.tail(20));
    let last = watcher.wait_learner("the final learner report", SHORT, |m| m.state == "done");
    assert!(last.rounds > 0 && last.episodes >= 300, "{last:?}");
    assert_eq!(learner.lines_with("actor joined").len(), 1, "{}", learner.tail(30));
    assert!(learner.lines_with("actor joined")[0].contains(&format!("{run}-fit")));
    // The refused actor never joined, so it does not "leave" either.
    assert!(learner.lines_with(&format!("actor left actor={run}-misfit")).is_empty(), "{}", learner.tail(30));
    assert_eq!(last.actor_leaves, 1, "{last:?}");
}
