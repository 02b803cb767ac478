//! The router layout across namespace hosts, through the real `zenohd` (release 1.10.2, the
//! Zenoh of Cargo.lock, with the shipped `configs/zenoh/router.json5`): a router host, a learner
//! host (a client of the router with the shipped `configs/zenoh/learner-behind-router.json5`,
//! listening on nothing), two actor hosts and a watcher host, each connected to the router
//! alone. A short run finishes with every transition sent received, the replay ratio within
//! ±5% of its target, and the metrics read on the watcher host through the router (by the
//! test's tap and by `learner watch`, which ends with the run). Needs root, `ip` and zenohd
//! (`deploy/setup.sh` installs it); elsewhere it prints `SKIPPED` and checks nothing.

use crate::{arg, assert_accounts, Setup, RUN, SHORT};
use bodyguard_tests::hosts::{self, reports, wait_learner, Hosts};
use bodyguard_tests::*;
use std::path::Path;

#[test]
fn learner_actors_and_watchers_train_through_a_zenohd_router() {
    let run = "t-router";
    let test = "router_layout";
    if let Some(why) = hosts::unavailable() {
        return hosts::skipped(test, &why);
    }
    let zenohd = match hosts::zenohd() {
        Ok(path) => path,
        Err(why) => return hosts::skipped(test, &why),
    };
    let Some(hosts) = Hosts::new(test, &["router", "learner", "a", "b", "watch"]) else { return };
    let setup = Setup::new("router-layout", &small_config(run, 3000));
    let zenoh_configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/zenoh");
    let router_config = zenoh_configs.join("router.json5");
    let learner_config = zenoh_configs.join("learner-behind-router.json5");
    let ep = format!("tcp/{}:7447", hosts.address("router"));
    let (config, run_dir) = (arg(&setup.config), arg(&setup.run_dir));

    // zenohd at `info` says where it listens; the binaries' own filter would silence it.
    let router_args = ["-c", arg(&router_config)];
    let _router = hosts.spawn("router", "zenohd", &zenohd, &router_args, &[("RUST_LOG", "info")]);
    let learner_args = [
        "train",
        "--config",
        config,
        "--run-dir",
        run_dir,
        "--zenoh-config",
        arg(&learner_config),
        "--connect",
        &ep,
    ];
    let mut learner = hosts.spawn("learner", "learner", &bins().learner, &learner_args, &[]);
    let ready = learner.wait_for_line("learner ready", SHORT);
    // Behind the router: it listens on nothing, so every peer reaches it through the router.
    assert!(ready.contains("listen=[]") && ready.contains("connected=[") && ready.contains(&ep), "{ready}");
    let tap = hosts.spawn("watch", "metrics tap", &bins().metrics_tap, &[run, &ep], &[]);
    let mut watch = hosts.spawn(
        "watch",
        "learner watch",
        &bins().learner,
        &["watch", "--run", run, "--connect", &ep],
        &[],
    );
    let ids = [format!("{run}-a"), format!("{run}-b")];
    let mut actors: Vec<Proc> = ["a", "b"]
        .iter()
        .zip(&ids)
        .map(|(host, id)| setup.start_actor_on(&hosts, host, id, &ep, &[], &[]))
        .collect();

    let status = learner.wait_exit(RUN);
    assert!(status.success(), "learner: {status}\n{}", learner.tail(30));
    for a in &mut actors {
        let status = a.wait_exit(SHORT);
        assert!(status.success(), "{}: {status}\n{}", a.name, a.tail(20));
    }
    let status = watch.wait_exit(SHORT);
    assert!(status.success(), "learner watch: {status}\n{}", watch.tail(20));
    assert!(
        !watch.lines_with(&format!("the run {run} finished")).is_empty(),
        "learner watch did not see the run end through the router\n{}",
        watch.tail(20)
    );
    let last = wait_learner(&tap, "the final report", SHORT, |m| m.state == "done");
    assert!(last.rounds >= 300 && last.episodes >= 3000, "{last:?}");
    for id in &ids {
        assert!(!learner.lines_with(&format!("actor joined actor={id} ")).is_empty(), "{}", learner.tail(30));
    }
    let (learner_reports, actor_reports) = reports(&tap);
    let accounts = assert_accounts(&learner_reports, &actor_reports, &ids, 2 * 2 * SMALL_BATCH);
    eprintln!("router_layout: {accounts}");
    drop(actors);
    drop(watch);
    drop(tap);
    drop(learner);
    drop(hosts);
}
