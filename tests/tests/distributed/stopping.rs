//! SIGTERM and SIGINT end every process within 5 s, whatever it waits for: a learner behind a
//! router that is not there, one that a router refuses, a learner waiting for actors, one
//! training (it checkpoints first), actors waiting for a learner or working, and watchers.

use crate::{arg, Setup, CREDENTIALS, SHORT};
use bodyguard_tests::*;
use std::time::{Duration, Instant};

const SIGINT: i32 = 2;
const SIGTERM: i32 = 15;
/// What the issue asks of every process.
const EXIT_WITHIN: Duration = Duration::from_secs(5);

/// Sends `sig` and returns how long `proc` took to exit, failing past [`EXIT_WITHIN`].
fn stop(proc: &mut Proc, sig: i32) -> Duration {
    assert!(proc.try_status().is_none(), "{} ended before the signal\n{}", proc.name, proc.tail(20));
    let sent = Instant::now();
    proc.signal(sig);
    proc.wait_exit(EXIT_WITHIN + Duration::from_secs(5));
    let took = sent.elapsed();
    assert!(took <= EXIT_WITHIN, "{} took {took:?} to exit after signal {sig}\n{}", proc.name, proc.tail(20));
    eprintln!("stopping: {} exited {:.2} s after signal {sig}", proc.name, took.as_secs_f64());
    took
}

#[test]
fn every_process_exits_within_5_s_of_sigterm_or_sigint_whatever_it_waits_for() {
    let run = "t-stopping";
    let setup = Setup::new("stopping", &small_config(run, 1_000_000));
    let (config, ep) = (&setup.config, &setup.ep);
    let (dictionary, credentials) = (setup.write_auth_dictionary(), CREDENTIALS);
    // Nothing listens here.
    let nowhere = endpoint(free_port());
    let behind_router =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/zenoh/learner-behind-router.json5");

    let mut waiting: Vec<(Proc, i32)> = Vec::new();
    for (i, sig) in [SIGTERM, SIGINT].into_iter().enumerate() {
        let other_run = setup.dir.write(&format!("other-{i}.toml"), &small_config(&format!("{run}-{i}"), 10));
        let run_dir = setup.dir.join(&format!("other-run-{i}"));
        let learner_args = |to: &str| {
            vec![
                "--config".to_string(),
                arg(&other_run).into(),
                "--run-dir".into(),
                arg(&run_dir).into(),
                "--zenoh-config".into(),
                arg(&behind_router).into(),
                "--connect".into(),
                to.into(),
            ]
        };
        let absent: Vec<String> = learner_args(&nowhere);
        let absent: Vec<&str> = absent.iter().map(String::as_str).collect();
        waiting.push((learner(&format!("learner behind an absent router ({sig})"), &absent), sig));
        waiting.push((actor(&format!("{run}-early-{i}"), config, &nowhere, &[]), sig));
        let watch = ["watch", "--run", run, "--connect", &nowhere];
        waiting.push((Proc::spawn(&format!("watch of nothing ({sig})"), &bins().learner, &watch, &[]), sig));
        // The learner below refuses what has no credentials.
        let refused: Vec<String> = learner_args(ep);
        let refused: Vec<&str> = refused.iter().map(String::as_str).collect();
        waiting.push((learner(&format!("learner a router refuses ({sig})"), &refused), sig));
        waiting.push((actor(&format!("{run}-refused-{i}"), config, ep, &[]), sig));
    }

    let mut idle = setup.start_learner(&["--auth-dictionary", arg(&dictionary)]);
    let idle_dir = setup.run_dir.clone();
    // A second learner of another run, training with an actor, on its own endpoint.
    let busy_ep = endpoint(free_port());
    let busy_config = setup.dir.write("busy.toml", &small_config(&format!("{run}-busy"), 1_000_000));
    let busy_dir = setup.dir.join("busy-run");
    let mut busy = learner(
        "training learner",
        &["--config", arg(&busy_config), "--run-dir", arg(&busy_dir), "--listen", &busy_ep],
    );
    busy.wait_for_line("learner ready", SHORT);
    let watcher = Watcher::new(&format!("{run}-busy"), &busy_ep);
    let worker_id = format!("{run}-busy-worker");
    let mut worker = actor(&worker_id, &busy_config, &busy_ep, &[]);
    let member_id = format!("{run}-member");
    let mut member = actor(&member_id, config, ep, &credentials);
    watcher.wait_learner("the busy learner to train", SHORT, |m| m.rounds >= 100);
    let mut live_watch = Proc::spawn(
        "watch of a live run",
        &bins().learner,
        &["watch", "--run", &format!("{run}-busy"), "--connect", &busy_ep],
        &[],
    );
    live_watch.wait_for_line("learner", SHORT);
    // Let the waiting ones settle into their waits.
    std::thread::sleep(Duration::from_secs(3));

    for (proc, sig) in &mut waiting {
        stop(proc, *sig);
    }
    stop(&mut live_watch, SIGTERM);
    stop(&mut member, SIGINT);
    // A working actor, then the learners: training ones checkpoint on the way out.
    stop(&mut worker, SIGTERM);
    let before = checkpoint_counters(&busy_dir.join("checkpoint")).map_or(0, |(rounds, _)| rounds);
    stop(&mut busy, SIGTERM);
    let (rounds, _) =
        checkpoint_counters(&busy_dir.join("checkpoint")).expect("the stopped learner's checkpoint");
    assert!(rounds >= before && rounds >= 100, "checkpoint at {rounds} rounds, {before} before the signal");
    assert!(busy.lines().iter().any(|l| l.contains("stopping: checkpointing")), "{}", busy.tail(20));
    stop(&mut idle, SIGINT);
    assert!(idle_dir.join("checkpoint").is_file(), "the idle learner left no checkpoint\n{}", idle.tail(20));
}
