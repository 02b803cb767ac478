//! Cross-process tests of distributed training: the real `learner` and `actor` binaries, on
//! loopback, over Zenoh (SPEC §5–§6). The harness (`bodyguard_tests`, in `tests/src/lib.rs`)
//! builds the binaries if needed, starts every process in its own process group and kills it
//! when a test ends or fails, and reads the metrics every peer publishes. The tests take turns
//! (two cores; each one trains): the whole binary runs in about four minutes, the cross-host
//! tests two of them.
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
//! 16. `router_layout`: across namespace hosts, learner, actors and watchers meet at a real
//!     `zenohd` router and train to the end (root, `ip` and zenohd only).
//! 17. `scale`: 64 actor processes on four namespace hosts feed one learner: nothing lost, the
//!     replay ratio held, every actor's credit flowing (root and `ip` only).

mod actor_crash;
mod auth;
mod cut_link;
mod duplicate_id;
mod exposure;
mod forgery;
mod hostile_peer;
mod labels;
mod learner_crash;
mod messages;
mod orphans;
mod refusal;
mod replay;
mod router_layout;
mod scale;
mod second_learner;
mod stopping;
mod training;

use bodyguard_tests::hosts::Hosts;
use bodyguard_tests::{bins, learner, serial, Proc, TempDir, Watcher};
use proto::keys::Keys;
use proto::metrics::{ActorMetrics, LearnerMetrics};
use proto::session::{PASSWORD_ENV, USER_ENV};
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

    /// [`Setup::start_learner`] with two local actors, the run's metrics watched, and what a
    /// peer needs to speak the run's protocol (the tests of the learner's defences start here).
    pub fn start_learner_with_local_pair(&self, run: &str) -> LocalPair {
        let learner = self.start_learner(&["--local-actors", "2"]);
        let watcher = Watcher::new(run, &self.ep);
        let toml = std::fs::read_to_string(&self.config).expect("the test config reads back");
        let fingerprint = proto::config::Config::parse(&toml).expect("the test config parses").fingerprint();
        let ids = [format!("{run}-local-0"), format!("{run}-local-1")];
        LocalPair { learner, watcher, ids, fingerprint, keys: Keys::new(run) }
    }

    /// `learner train` on namespace host `learner`, listening at its address and admitting only
    /// [`CREDENTIALS`], once ready; and a metrics tap beside it. Returns the endpoint, the
    /// learner and the tap.
    pub fn start_authenticated_learner_on(&self, hosts: &Hosts, run: &str) -> (String, Proc, Proc) {
        let dictionary = self.write_auth_dictionary();
        let ep = format!("tcp/{}:7447", hosts.address("learner"));
        let (config, run_dir) = (arg(&self.config), arg(&self.run_dir));
        let args = [
            "train",
            "--config",
            config,
            "--run-dir",
            run_dir,
            "--listen",
            &ep,
            "--auth-dictionary",
            arg(&dictionary),
        ];
        let learner = hosts.spawn("learner", "learner", &bins().learner, &args, &[]);
        learner.wait_for_line("learner ready", SHORT);
        let tap = hosts.spawn("learner", "metrics tap", &bins().metrics_tap, &[run, &ep], &CREDENTIALS);
        (ep, learner, tap)
    }

    /// `users.txt` in the scratch directory, for `--auth-dictionary`: it admits the one user
    /// of [`CREDENTIALS`].
    pub fn write_auth_dictionary(&self) -> PathBuf {
        self.dir.write("users.txt", &format!("{USER}:{PASSWORD}\n"))
    }

    /// `actor run` on this config as `id` on namespace host `host`, connecting to `ep` (plus
    /// `extra`), with environment `env`.
    pub fn start_actor_on(
        &self,
        hosts: &Hosts,
        host: &str,
        id: &str,
        ep: &str,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> Proc {
        let mut args = vec!["run", "--config", arg(&self.config), "--id", id, "--connect", ep];
        args.extend_from_slice(extra);
        hosts.spawn(host, &format!("actor {id}"), &bins().actor, &args, env)
    }
}

/// The one user of [`Setup::write_auth_dictionary`].
const USER: &str = "trainer";
const PASSWORD: &str = "s3cret-pass";

/// That user, as the environment of a process that joins an authenticated run.
pub const CREDENTIALS: [(&str, &str); 2] = [(USER_ENV, USER), (PASSWORD_ENV, PASSWORD)];

/// A learner training with two local actors (see [`Setup::start_learner_with_local_pair`]).
pub struct LocalPair {
    pub learner: Proc,
    pub watcher: Watcher,
    /// The two actors' ids.
    pub ids: [String; 2],
    /// The config's fingerprint, which every envelope of the run carries.
    pub fingerprint: u64,
    pub keys: Keys,
}

/// What a finished run's reports add up to (see [`assert_accounts`]).
#[derive(Debug, Clone)]
pub struct Accounts {
    /// Seconds from the learner's start to its final report.
    pub elapsed_s: f64,
    pub rounds: u64,
    /// Transitions the actors sent, and those the learner received (the difference is lost).
    pub sent: u64,
    pub received: u64,
    /// Transitions that reached the replay buffer, and per second of the run.
    pub accepted: u64,
    pub accepted_per_sec: f64,
    /// The highest `transitions_per_sec` of a learner report.
    pub peak_per_sec: f64,
    pub replay_ratio: f64,
    pub replay_ratio_target: f64,
    /// The least and the most transitions one actor sent.
    pub fewest_sent: u64,
    pub most_sent: u64,
}

impl std::fmt::Display for Accounts {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(
            f,
            "{:.1} s, {} rounds; {} transitions sent, {} received ({} lost), {} stored ({:.0}/s over the run, {:.0}/s at the peak report); replay ratio {:.3} (target {:.3}); per actor {}..{} sent",
            self.elapsed_s,
            self.rounds,
            self.sent,
            self.received,
            self.sent - self.received,
            self.accepted,
            self.accepted_per_sec,
            self.peak_per_sec,
            self.replay_ratio,
            self.replay_ratio_target,
            self.fewest_sent,
            self.most_sent
        )
    }
}

/// The checks every finished run must pass, from its metrics reports (in arrival order): the
/// learner ended `done` with nothing rejected; each of `ids` ended `done`, having sent
/// transitions and acted with weights from the learner; the learner received exactly what the
/// actors sent (the last batches, after the end, are received but not stored: at most
/// `in_flight` transitions); the replay ratio held within ±5% of its target from round 200 to
/// the end.
pub fn assert_accounts(
    learner: &[LearnerMetrics],
    actors: &[ActorMetrics],
    ids: &[String],
    in_flight: u64,
) -> Accounts {
    let last = learner.last().expect("learner reports");
    assert_eq!(last.state, "done", "the last learner report: {last:?}");
    assert!(last.rejected.is_empty(), "honest actors had messages rejected: {:?}", last.rejected);
    let mut sent = Vec::new();
    for id in ids {
        let done = actors
            .iter()
            .rev()
            .find(|m| &m.actor == id && m.state == "done")
            .unwrap_or_else(|| panic!("no final report of actor {id}"));
        assert!(done.transitions_sent > 0, "{id} sent nothing: {done:?}");
        assert!(done.policy_version > 0, "{id} never got the learner's weights: {done:?}");
        assert_eq!(done.learner.as_deref(), Some(last.learner.as_str()), "{id} worked for another learner");
        sent.push(done.transitions_sent);
    }
    let total: u64 = sent.iter().sum();
    assert_eq!(
        last.transitions_received, total,
        "the actors sent {total} transitions, the learner received {}",
        last.transitions_received
    );
    assert!(last.transitions_accepted <= last.transitions_received, "{last:?}");
    assert!(
        last.transitions_received - last.transitions_accepted <= in_flight,
        "{} transitions received but not stored (at most {in_flight} may arrive after the end)",
        last.transitions_received - last.transitions_accepted
    );
    let within = |ratio: f64, target: f64| (ratio / target - 1.0).abs() <= 0.05;
    for m in learner.iter().filter(|m| m.rounds >= 200) {
        assert!(
            within(m.replay_ratio, m.replay_ratio_target),
            "replay ratio {:.3} vs target {:.3} at round {}",
            m.replay_ratio,
            m.replay_ratio_target,
            m.rounds
        );
    }
    assert!(within(last.replay_ratio, last.replay_ratio_target), "final replay ratio {last:?}");
    Accounts {
        elapsed_s: last.elapsed_s,
        rounds: last.rounds,
        sent: total,
        received: last.transitions_received,
        accepted: last.transitions_accepted,
        accepted_per_sec: last.transitions_accepted as f64 / last.elapsed_s.max(1e-9),
        peak_per_sec: learner.iter().map(|m| m.transitions_per_sec).fold(0.0, f64::max),
        replay_ratio: last.replay_ratio,
        replay_ratio_target: last.replay_ratio_target,
        fewest_sent: sent.iter().copied().min().unwrap_or(0),
        most_sent: sent.iter().copied().max().unwrap_or(0),
    }
}
