//! 64 actor processes on one learner, across namespace hosts (direct layout, with
//! authentication): a learner host and four actor hosts of 16 actors each, one world per actor
//! (batches of 8 transitions). A short run finishes with every actor welcomed, each one's
//! credit flowing to the end (every actor sent many times the credit it got during the
//! warm-up, and acted with the learner's weights), every transition sent received, the
//! learner's ingest keeping up (all but the last batches in flight at the end stored, the
//! replay ratio within ±5% of its target from round 200 on). Needs root and `ip`; elsewhere it
//! prints `SKIPPED` and checks nothing.

use crate::{assert_accounts, Setup, CREDENTIALS, SHORT};
use bodyguard_tests::hosts::{reports, Hosts};
use bodyguard_tests::*;
use std::time::{Duration, Instant};

const HOSTS: [&str; 4] = ["h0", "h1", "h2", "h3"];
const ACTORS_PER_HOST: usize = 16;
/// Transitions per batch: one world (`--envs 1`) × small_config's 8 steps.
const BATCH: u64 = 8;
/// One world per actor, so episodes come 64 at a time.
const EPISODES: u64 = 6_000;
/// Generous: about 25 s on the idle two-core development machine.
const LONG: Duration = Duration::from_secs(300);

#[test]
fn sixty_four_actors_on_four_hosts_feed_one_learner() {
    let run = "t-scale";
    let mut names = vec!["learner"];
    names.extend(HOSTS);
    let Some(hosts) = Hosts::new("scale", &names) else { return };
    let setup = Setup::new("scale", &small_config(run, EPISODES));
    let started = Instant::now();
    let (ep, mut learner, tap) = setup.start_authenticated_learner_on(&hosts, run);
    let mut ids = Vec::new();
    let mut actors = Vec::new();
    for host in HOSTS {
        for k in 0..ACTORS_PER_HOST {
            let id = format!("{run}-{host}-{k}");
            actors.push(setup.start_actor_on(&hosts, host, &id, &ep, &["--envs", "1"], &CREDENTIALS));
            ids.push(id);
        }
    }

    let status = learner.wait_exit(LONG);
    assert!(status.success(), "learner: {status}\n{}", learner.tail(30));
    for a in &mut actors {
        let status = a.wait_exit(SHORT);
        assert!(status.success(), "{}: {status}\n{}", a.name, a.tail(20));
    }
    let wall = started.elapsed();
    for id in &ids {
        assert!(
            !learner.lines_with(&format!("actor joined actor={id} ")).is_empty(),
            "{id} was never welcomed\n{}",
            learner.tail(30)
        );
    }
    // The tap has the actors' last reports once each has sent its `done`.
    let deadline = Instant::now() + SHORT;
    while reports(&tap).1.iter().filter(|m| m.state == "done").count() < ids.len()
        && Instant::now() < deadline
    {
        std::thread::sleep(Duration::from_millis(200));
    }
    let (learner_reports, actor_reports) = reports(&tap);
    let accounts = assert_accounts(&learner_reports, &actor_reports, &ids, ids.len() as u64 * 2 * BATCH);
    let last = learner_reports.last().expect("a report");
    assert!(last.episodes >= EPISODES, "{last:?}");
    assert_eq!(last.actor_joins, ids.len() as u64, "{last:?}");
    // During the warm-up every actor gets its two batches of credit; after it, credit goes
    // round as training allows. Each actor sent at least ten times that first credit: its
    // credit kept flowing (a fair share is over a hundred times).
    assert!(
        accounts.fewest_sent >= 10 * 2 * BATCH,
        "an actor sent only {} transitions: its credit stopped flowing",
        accounts.fewest_sent
    );
    eprintln!("scale: {} actors, {:.1} s in all: {accounts}", ids.len(), wall.as_secs_f64());
    drop(actors);
    drop(tap);
    drop(learner);
    drop(hosts);
}
