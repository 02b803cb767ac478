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

mod actor_crash;
mod auth;
mod hostile_peer;
mod learner_crash;
mod refusal;
mod training;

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
