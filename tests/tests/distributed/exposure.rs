//! A learner asked to listen beyond loopback without authentication refuses to start, says
//! why and what to do, and writes nothing; with `--allow-unauthenticated`, or with an auth
//! dictionary, it starts.

use crate::{arg, Setup, SHORT};
use bodyguard_tests::*;

#[test]
fn a_learner_listening_beyond_loopback_needs_authentication_or_consent() {
    let setup = Setup::new("exposure", &small_config("t-exposure", 300));
    let open = format!("tcp/0.0.0.0:{}", free_port());
    let base = ["--config", arg(&setup.config), "--listen", &open];
    let in_dir = |dir: &std::path::Path, extra: &[&str]| -> Vec<String> {
        base.iter().chain(&["--run-dir", arg(dir)]).chain(extra).map(|s| s.to_string()).collect()
    };
    let start =
        |name: &str, args: &[String]| learner(name, &args.iter().map(String::as_str).collect::<Vec<_>>());

    let mut refused = start("open learner", &in_dir(&setup.run_dir, &[]));
    let status = refused.wait_exit(SHORT);
    assert_eq!(status.code(), Some(2), "{status}\n{}", refused.tail(20));
    let error = refused.wait_for_line("learner: error: ", SHORT);
    assert!(error.contains(&format!("refusing to listen on {open} without authentication")), "{error}");
    assert!(error.contains("--auth-dictionary") && error.contains("--allow-unauthenticated"), "{error}");
    assert!(refused.lines_with("panicked").is_empty(), "{}", refused.tail(20));
    assert!(!setup.run_dir.exists(), "the refused learner wrote its run directory");

    let consented =
        start("consenting learner", &in_dir(&setup.dir.join("consented"), &["--allow-unauthenticated"]));
    consented.wait_for_line("learner ready", SHORT);
    drop(consented);

    let dictionary = setup.dir.write("users.txt", "actor:s3cret\n");
    let authenticated = in_dir(&setup.dir.join("authenticated"), &["--auth-dictionary", arg(&dictionary)]);
    start("authenticated learner", &authenticated).wait_for_line("learner ready", SHORT);
}
