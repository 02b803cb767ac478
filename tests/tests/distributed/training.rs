//! A learner and two actors (`actor run` processes of the test) train a small run to the end.

use crate::{Setup, RUN, SHORT};
use bodyguard_tests::*;

#[test]
fn a_learner_and_two_actors_train_and_account_for_every_transition() {
    let run = "t-training";
    let setup = Setup::new("training", &small_config(run, 3000));
    let (config, ep) = (&setup.config, &setup.ep);
    let mut learner = setup.start_learner(&[]);
    let watcher = Watcher::new(run, ep);
    let ids = [format!("{run}-a0"), format!("{run}-a1")];
    let mut actors: Vec<Proc> = ids.iter().map(|id| actor(id, config, ep, &[])).collect();

    let status = learner.wait_exit(RUN);
    assert!(status.success(), "learner: {status}\n{}", learner.tail(30));
    for a in &mut actors {
        let status = a.wait_exit(SHORT);
        assert!(status.success(), "{}: {status}\n{}", a.name, a.tail(20));
    }
    let last = watcher.wait_learner("the final learner report", SHORT, |m| m.state == "done");
    assert!(last.rounds >= 300, "only {} rounds", last.rounds);
    assert!(last.episodes >= 3000, "only {} episodes", last.episodes);
    assert!(last.rejected.is_empty(), "honest actors had messages rejected: {:?}", last.rejected);

    // Weights rise at the actors: every actor's reports show its policy version growing.
    let mut sent = 0;
    for id in &ids {
        let versions: Vec<u64> = watcher.actor(id).iter().map(|s| s.report.policy_version).collect();
        assert!(versions.windows(2).all(|w| w[0] <= w[1]), "{id}'s policy version went back: {versions:?}");
        let distinct = versions.windows(2).filter(|w| w[0] < w[1]).count() + 1;
        assert!(
            distinct >= 3 && versions.first() < versions.last(),
            "{id}'s policy version did not rise over the run: {versions:?}"
        );
        let done =
            watcher.wait_actor(id, &format!("{id}'s final report"), SHORT, |s| s.report.state == "done");
        sent += done.report.transitions_sent;
    }
    // Every transition sent arrived: the learner received exactly what the actors sent (the
    // last batches after the end are received but not stored, so accepted may be a little less).
    assert_eq!(
        last.transitions_received, sent,
        "the actors sent {sent} transitions, the learner received {}",
        last.transitions_received
    );
    assert!(last.transitions_accepted <= last.transitions_received);
    assert!(
        last.transitions_received - last.transitions_accepted <= 2 * 2 * SMALL_BATCH,
        "{} transitions received but not stored",
        last.transitions_received - last.transitions_accepted
    );

    // The replay ratio holds within ±5% of its target, once training is under way, to the end.
    let within = |ratio: f64, target: f64| (ratio / target - 1.0).abs() <= 0.05;
    for seen in watcher.learner() {
        let m = &seen.report;
        if m.rounds >= 200 {
            assert!(
                within(m.replay_ratio, m.replay_ratio_target),
                "replay ratio {:.3} vs target {:.3} at round {}",
                m.replay_ratio,
                m.replay_ratio_target,
                m.rounds
            );
        }
    }
    assert!(within(last.replay_ratio, last.replay_ratio_target), "final replay ratio {last:?}");
    for file in ["policy.bin", "checkpoint", "metrics.jsonl", "config.toml"] {
        assert!(setup.run_dir.join(file).is_file(), "the run left no {file}");
    }
}
