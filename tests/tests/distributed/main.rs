//! Cross-process tests of distributed training: the real `learner` and `actor` binaries, on
//! loopback, over Zenoh (SPEC §5–§6). The harness (`bodyguard_tests`, in `tests/src/lib.rs`)
//! builds the binaries if needed, starts every process in its own process group and kills it
//! when a test ends or fails, and reads the metrics every peer publishes. The tests take turns
//! (two cores; each one trains): the whole binary runs in about a minute.
//!
//! 1. `training`: a learner and two actors train; weights rise at the actors, every
//!    transition sent is received, the replay ratio holds its target.
//! 2. `hostile_peer`: garbage on every topic and query is dropped, counted by reason, logged
//!    once per reason, and never stored; learner and actors train on.
//! 3. `refusal`: an actor with another scenario is refused, clearly, on both sides.
//! 4. `actor_crash`: a local actor killed with SIGKILL is restarted and rejoins with the
//!    latest weights, while the learner trains on.
//! 5. `learner_crash`: a learner killed with SIGKILL is resumed from its checkpoint; its
//!    actors rejoin by themselves and nothing checkpointed is lost.
//! 6. `auth`: with an auth dictionary, an actor with credentials trains and peers without them
//!    reach nothing.
//! 7. `replay`: a captured real batch replayed thousands of times, under its own key and
//!    another's, adds nothing; the replay ratio holds.
//! 8. `forgery`: forged weights and `finished` credit (another incarnation, an impossible
//!    version, another session) change nothing; actors follow their learner to the end.
//! 9. `second_learner`: a second learner of the run is refused; a stray learner token does not
//!    take the first one's actors.
//! 10. `duplicate_id`: a second actor under a working actor's id waits and takes nothing.
//! 11. `exposure`: listening beyond loopback needs authentication or explicit consent.
//! 12. `stopping`: SIGTERM or SIGINT ends every process within 5 s, whatever it waits for.
//! 13. `orphans`: local actors die with a learner killed by `kill -9`.
//! 14. `cut_link`: across namespace hosts, a 20 s cut of one actor host's link neither stalls
//!     the learner nor keeps that actor out once the link is back (root and `ip` only).
//! 15. `messages`: connection problems are told once, with their cause and fix.

mod actor_crash;
mod auth;
mod cut_link;
mod duplicate_id;
mod exposure;
mod forgery;
mod hostile_peer;
mod learner_crash;
mod messages;
mod orphans;
mod refusal;
mod replay;
mod second_learner;
mod stopping;
mod training;

use bodyguard_tests::{learner, serial, Proc, TempDir};
use std::path::PathBuf;
use std::sync::MutexGuard;
use std::time::Duration;

/// Bounds for waits that normally take a few seconds (generous for a loaded two-core machine).
pub const SHORT: Duration = Duration::from_secs(30);
/// Bounds for a whole training run of a test config (each takes under 10 s on an idle
/// two-core machine, a minute with both cores busy elsewhere).
pub const RUN: Duration = Duration::from_secs(120);

/// `path` as a command-line argument.
pub fn arg(path: &std::path::Path) -> &str {
    path.to_str().expect("UTF-8 path")
}

/// What every test starts from: a scratch directory holding the run's config, a free loopback
/// endpoint, a run directory, and the test's turn (held until the directory is gone).
pub struct Setup {
    pub dir: TempDir,
    pub config: PathBuf,
    pub ep: String,
    pub run_dir: PathBuf,
    _turn: MutexGuard<'static, ()>,
}

impl Setup {
    pub fn new(name: &str, config: &str) -> Setup {
        let turn = serial();
        let dir = TempDir::new(name);
        let config = dir.write("config.toml", config);
        let ep = bodyguard_tests::endpoint(bodyguard_tests::free_port());
        let run_dir = dir.join("run");
        Setup { dir, config, ep, run_dir, _turn: turn }
    }

    /// `learner train` on this config, run directory and endpoint (plus `extra`), once ready.
    pub fn start_learner(&self, extra: &[&str]) -> Proc {
        let mut args =
            vec!["--config", arg(&self.config), "--run-dir", arg(&self.run_dir), "--listen", &self.ep];
        args.extend_from_slice(extra);
        let learner = learner("learner", &args);
        learner.wait_for_line("learner ready", SHORT);
        learner
    }
}
