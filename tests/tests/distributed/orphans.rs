//! `kill -9` of a learner started with `--local-actors`: no actor it started outlives it by
//! more than 5 s (actors started by hand wait for the next learner: see `learner_crash`).

use crate::{Setup, SHORT};
use bodyguard_tests::*;
use std::time::{Duration, Instant};

#[test]
fn local_actors_die_with_a_killed_learner() {
    let run = "t-orphans";
    let setup = Setup::new("orphans", &small_config(run, 1_000_000));
    let mut learner = setup.start_learner(&["--local-actors", "2"]);
    let watcher = Watcher::new(run, &setup.ep);
    let pids: Vec<u32> = (0..2)
        .map(|i| {
            pid_field(&learner.wait_for_line(&format!("started local actor actor={run}-local-{i} "), SHORT))
        })
        .collect();
    for i in 0..2 {
        let id = format!("{run}-local-{i}");
        watcher.wait_actor(&id, &format!("{id} to work"), SHORT, |s| working(&s.report));
    }
    learner.kill9();
    let killed = Instant::now();
    let alive = |pid: u32| {
        // Not reaped by us (the learner was their parent), so a zombie counts as gone.
        std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .is_ok_and(|stat| stat.rsplit(')').next().is_some_and(|rest| !rest.trim_start().starts_with('Z')))
    };
    while pids.iter().any(|&p| alive(p)) && killed.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let left: Vec<u32> = pids.iter().copied().filter(|&p| alive(p)).collect();
    assert!(left.is_empty(), "local actors {left:?} outlived their learner by 5 s");
    eprintln!(
        "orphans: local actors gone {:.2} s after kill -9 of the learner",
        killed.elapsed().as_secs_f64()
    );
}
