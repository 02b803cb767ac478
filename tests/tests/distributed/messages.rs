//! The lines an operator reads when something is off say what happened and what to do, once:
//! an actor started before its learner says where it waits (then "still waiting, N s"); one
//! without credentials, or with a wrong password, says so once, instead of Zenoh's raw
//! handshake lines at every retry, and the learner says once per reason whom it refused; a
//! learner behind a router says where it connected; a watch ends when the run is done.

use crate::{arg, Setup, CREDENTIALS, RUN, SHORT};
use bodyguard_tests::*;
use proto::session::{PASSWORD_ENV, USER_ENV};
use std::time::Duration;

#[test]
fn connection_problems_are_told_once_with_their_cause_and_fix() {
    let run = "t-messages";
    let setup = Setup::new("messages", &small_config(run, 1500));
    let (config, ep) = (&setup.config, &setup.ep);
    let (dictionary, credentials) = (setup.write_auth_dictionary(), CREDENTIALS);

    let id = format!("{run}-early");
    let mut early = actor(&id, config, ep, &credentials);
    let waiting = early.wait_for_line("waiting for the learner (or its router) at", SHORT);
    assert!(waiting.contains(ep) && waiting.contains("--connect"), "{waiting}");
    early.wait_for_line("still waiting for the learner (or its router) at", SHORT);

    let mut learner = setup.start_learner(&["--auth-dictionary", arg(&dictionary)]);
    let ready = learner.wait_for_line("learner ready", SHORT);
    assert!(ready.contains(&format!("listen=[\"{ep}\"]")), "{ready}");
    let outsider = actor(&format!("{run}-outsider"), config, ep, &[]);
    let said = outsider.wait_for_line("requires authentication", SHORT);
    assert!(
        said.contains(USER_ENV) && said.contains(PASSWORD_ENV) && said.contains("--auth-dictionary"),
        "{said}"
    );
    let wrong = [(USER_ENV, "trainer"), (PASSWORD_ENV, "guess")];
    let guesser = actor(&format!("{run}-guesser"), config, ep, &wrong);
    guesser.wait_for_line("requires authentication", SHORT);
    learner.wait_for_line("refused a peer with no credentials", SHORT);
    learner.wait_for_line("refused a peer with a wrong password", SHORT);

    // Another run's learner, a client of this one as of a router.
    let behind_router =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/zenoh/learner-behind-router.json5");
    let other = setup.dir.write("other.toml", &small_config(&format!("{run}-other"), 300));
    let other_dir = setup.dir.join("other-run");
    let args = [
        "train",
        "--config",
        arg(&other),
        "--run-dir",
        arg(&other_dir),
        "--zenoh-config",
        arg(&behind_router),
        "--connect",
        ep,
    ];
    let mut client = Proc::spawn("learner behind a router", &bins().learner, &args, &credentials);
    let ready = client.wait_for_line("learner ready", SHORT);
    assert!(ready.contains("listen=[]") && ready.contains(&format!("connected=[\"{ep}\"]")), "{ready}");
    client.signal(15);
    client.wait_exit(SHORT);

    let watch_args = ["watch", "--run", run, "--connect", ep];
    let mut watch = Proc::spawn("watch", &bins().learner, &watch_args, &credentials);
    assert!(learner.wait_exit(RUN).success(), "{}", learner.tail(30));
    assert!(early.wait_exit(SHORT).success(), "{}", early.tail(20));
    let status = watch.wait_exit(SHORT);
    assert!(status.success(), "{}", watch.tail(20));
    watch.wait_for_line(&format!("the run {run} finished"), Duration::from_secs(1));

    // Zenoh retried the outsider's handshake all along: one line said why, none of Zenoh's.
    for knocker in [&outsider, &guesser] {
        assert_eq!(knocker.lines_with("requires authentication").len(), 1, "{}", knocker.tail(20));
        let raw = knocker.lines_with("InitSyn").len() + knocker.lines_with("OpenSyn").len();
        assert_eq!(raw, 0, "{}", knocker.tail(20));
    }
    for reason in ["no credentials", "a wrong password"] {
        let said = learner.lines_with(&format!("refused a peer with {reason}")).len();
        assert_eq!(said, 1, "{}", learner.tail(30));
    }
}
