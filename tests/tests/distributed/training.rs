//! A learner and two actors (`actor run` processes of the test) train a small run to the end.

use crate::{assert_accounts, Setup, RUN, SHORT};
use bodyguard_tests::*;
use proto::metrics::{ActorMetrics, LearnerMetrics};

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

    // Weights rise at the actors: every actor's reports show its policy version growing.
    let mut actor_reports = Vec::new();
    for id in &ids {
        watcher.wait_actor(id, &format!("{id}'s final report"), SHORT, |s| s.report.state == "done");
        let reports: Vec<ActorMetrics> = watcher.actor(id).into_iter().map(|s| s.report).collect();
        let versions: Vec<u64> = reports.iter().map(|m| m.policy_version).collect();
        assert!(versions.windows(2).all(|w| w[0] <= w[1]), "{id}'s policy version went back: {versions:?}");
        let distinct = versions.windows(2).filter(|w| w[0] < w[1]).count() + 1;
        assert!(
            distinct >= 3 && versions.first() < versions.last(),
            "{id}'s policy version did not rise over the run: {versions:?}"
        );
        actor_reports.extend(reports);
    }
    // Every transition sent arrived, and the replay ratio held its target.
    let learner_reports: Vec<LearnerMetrics> = watcher.learner().into_iter().map(|s| s.report).collect();
    assert_accounts(&learner_reports, &actor_reports, &ids, 2 * 2 * SMALL_BATCH);
    for file in ["policy.bin", "checkpoint", "metrics.jsonl", "config.toml"] {
        assert!(setup.run_dir.join(file).is_file(), "the run left no {file}");
    }
}
