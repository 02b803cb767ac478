//! Actors that label the states they visit (`[actor] label_policy`): the labels travel with
//! the transitions, and the learner keeps every labelled state among its demonstrations.

use crate::{Setup, RUN, SHORT};
use bodyguard_tests::*;

#[test]
fn labelled_transitions_reach_the_learners_demonstrations() {
    let run = "t-labels";
    let config = small_config(run, 600)
        .replace("batch_steps = 8\n", "batch_steps = 8\nlabel_policy = \"circle\"\n")
        .replace("[maddpg]\n", "[maddpg]\ncloning_weight = 1.0\n");
    let setup = Setup::new("labels", &config);
    let (config, ep) = (&setup.config, &setup.ep);
    let mut learner = setup.start_learner(&[]);
    let watcher = Watcher::new(run, ep);
    let mut actor = actor(&format!("{run}-a0"), config, ep, &[]);
    let status = learner.wait_exit(RUN);
    assert!(status.success(), "learner: {status}\n{}", learner.tail(30));
    let status = actor.wait_exit(SHORT);
    assert!(status.success(), "actor: {status}\n{}", actor.tail(20));
    let last = watcher.wait_learner("the final learner report", SHORT, |m| m.state == "done");
    assert!(last.rejected.is_empty(), "labelled batches were rejected: {:?}", last.rejected);
    assert!(last.rounds > 0, "no rounds ran");
    // Every stored transition came labelled, so the demonstrations hold as many.
    assert_eq!(
        last.demonstrations, last.transitions_accepted,
        "{} transitions stored but {} labelled states kept",
        last.transitions_accepted, last.demonstrations
    );
}
