//! Separate hosts on one machine, for the cross-host tests: Linux network namespaces, each with
//! one address on a bridge of its own. The bridge sits in a namespace of its own too (the
//! "switch"), so nothing is added to the machine's own network: no address, route or
//! firewall rule, and no traffic leaves the machine. Needs root and `ip`; [`Hosts::new`]
//! returns `None` (and the test says `SKIPPED` loudly) where they are missing.
//!
//! The test process itself is on none of these networks, so what a test reads of a run's
//! metrics it reads through `metrics_tap` (`src/bin/metrics_tap.rs`) on one of the hosts:
//! [`reports`] parses what the tap printed. [`zenohd`] finds the router of the router layout.

use crate::Proc;
use proto::metrics::{ActorMetrics, LearnerMetrics};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// The zenohd release the router-layout test runs: the Zenoh of the workspace's Cargo.lock.
pub const ZENOHD_VERSION: &str = "1.10.2";

/// Namespaces `<prefix>-<name>` on the bridge of `<prefix>-sw`, each at `10.213.0.<n>/24`.
pub struct Hosts {
    prefix: String,
    names: Vec<String>,
}

fn ip(args: &[&str]) -> anyhow::Result<()> {
    let output = Command::new("ip").args(args).output()?;
    anyhow::ensure!(
        output.status.success(),
        "ip {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&output.stderr).trim()
    );
    Ok(())
}

/// Why the cross-host tests cannot run here, if they cannot.
pub fn unavailable() -> Option<String> {
    // SAFETY: geteuid(2) takes nothing and cannot fail.
    if unsafe { geteuid() } != 0 {
        return Some("needs root and ip (not root)".into());
    }
    if Command::new("ip").arg("-V").output().is_err() {
        return Some("needs root and ip (no ip command)".into());
    }
    None
}

extern "C" {
    fn geteuid() -> u32;
}

/// Prints `SKIPPED: <test>: <why>; this test did not run` straight to stderr, past the test
/// harness's capture (which hides what a passing test prints with eprintln!): a skip must be
/// seen.
pub fn skipped(test: &str, why: &str) {
    use std::io::Write as _;
    let _ = writeln!(std::io::stderr(), "SKIPPED: {test}: {why}; this test did not run");
}

/// The `zenohd` binary of release [`ZENOHD_VERSION`]: `$BODYGUARD_ZENOHD` (which
/// `deploy/setup.sh` writes into its env file), else where `deploy/setup.sh` installs it
/// (`$BODYGUARD_CACHE/zenohd-<version>/bin/zenohd`, the cache defaulting to
/// `~/.cache/bodyguard`), else `zenohd` on the `PATH`. `Err` says why there is none.
pub fn zenohd() -> Result<PathBuf, String> {
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(path) = std::env::var_os("BODYGUARD_ZENOHD").filter(|p| !p.is_empty()) {
        candidates.push(path.into());
    }
    let cache = std::env::var_os("BODYGUARD_CACHE")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|home| Path::new(&home).join(".cache/bodyguard")));
    if let Some(cache) = cache {
        candidates.push(cache.join(format!("zenohd-{ZENOHD_VERSION}/bin/zenohd")));
    }
    candidates.push("zenohd".into());
    let mut tried = Vec::new();
    for candidate in candidates {
        match Command::new(&candidate).arg("--version").output() {
            Ok(out) if String::from_utf8_lossy(&out.stdout).contains(&format!("v{ZENOHD_VERSION}")) => {
                return Ok(candidate)
            }
            Ok(out) => tried.push(format!(
                "{} is {:?}",
                candidate.display(),
                String::from_utf8_lossy(&out.stdout).trim()
            )),
            Err(_) => tried.push(format!("no {}", candidate.display())),
        }
    }
    Err(format!("needs zenohd {ZENOHD_VERSION} ({}; deploy/setup.sh installs it)", tried.join(", ")))
}

/// Every report a `metrics_tap` has printed so far: the learner's, and every actor's.
pub fn reports(tap: &Proc) -> (Vec<LearnerMetrics>, Vec<ActorMetrics>) {
    let (mut learner, mut actors) = (Vec::new(), Vec::new());
    for line in tap.lines() {
        if let Some(json) = line.strip_prefix("learner ") {
            learner.extend(serde_json::from_str::<LearnerMetrics>(json).ok());
        } else if let Some(json) = line.strip_prefix("actor ") {
            actors.extend(serde_json::from_str::<ActorMetrics>(json).ok());
        }
    }
    (learner, actors)
}

/// Waits for the first learner report of `tap` that satisfies `ok`.
pub fn wait_learner(
    tap: &Proc,
    what: &str,
    timeout: Duration,
    ok: impl Fn(&LearnerMetrics) -> bool,
) -> LearnerMetrics {
    wait_report(tap, "learner", what, timeout, |(learner, _)| learner.into_iter().find(|m| ok(m)))
}

/// Waits for the first report of actor `id` on `tap` that satisfies `ok`.
pub fn wait_actor(
    tap: &Proc,
    id: &str,
    what: &str,
    timeout: Duration,
    ok: impl Fn(&ActorMetrics) -> bool,
) -> ActorMetrics {
    wait_report(tap, "actor", what, timeout, |(_, actors)| {
        actors.into_iter().find(|m| m.actor == id && ok(m))
    })
}

fn wait_report<T>(
    tap: &Proc,
    whose: &str,
    what: &str,
    timeout: Duration,
    found: impl Fn((Vec<LearnerMetrics>, Vec<ActorMetrics>)) -> Option<T>,
) -> T {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(m) = found(reports(tap)) {
            return m;
        }
        assert!(
            Instant::now() < deadline,
            "no {whose} report with {what} within {timeout:?}\n{}",
            tap.tail(5)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

impl Hosts {
    /// One namespace per name, the n-th (from 1) at 10.213.0.n. `None`, having printed a
    /// `SKIPPED` line, where namespaces cannot be made.
    pub fn new(test: &str, names: &[&str]) -> Option<Hosts> {
        if let Some(why) = unavailable() {
            skipped(test, &why);
            return None;
        }
        // Unique to this test process and, within it, to this test (the tests of a binary run on
        // threads of one process, and make their hosts before they take their turn); short
        // enough for interface names (15 bytes: `bg<pid>-<n>p<index>`).
        static MADE: AtomicU32 = AtomicU32::new(0);
        let prefix = format!("bg{}-{}", std::process::id(), MADE.fetch_add(1, Ordering::SeqCst));
        let hosts = Hosts { prefix, names: names.iter().map(|n| n.to_string()).collect() };
        if let Err(e) = hosts.build() {
            panic!("cannot build the namespace hosts of {test} (root and ip are here): {e:#}");
        }
        Some(hosts)
    }

    fn switch(&self) -> String {
        format!("{}-sw", self.prefix)
    }

    /// The namespace of host `name`.
    pub fn ns(&self, name: &str) -> String {
        format!("{}-{name}", self.prefix)
    }

    /// The switch's port towards host `name`.
    fn port(&self, name: &str) -> String {
        let index = self.names.iter().position(|n| n == name).expect("a host of this test");
        format!("{}p{index}", self.prefix)
    }

    /// Host `name`'s address.
    pub fn address(&self, name: &str) -> String {
        let index = self.names.iter().position(|n| n == name).expect("a host of this test");
        format!("10.213.0.{}", index + 1)
    }

    fn build(&self) -> anyhow::Result<()> {
        let switch = self.switch();
        ip(&["netns", "add", &switch])?;
        ip(&["-n", &switch, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", &switch, "link", "set", "br0", "up"])?;
        for name in &self.names {
            let (ns, port, address) = (self.ns(name), self.port(name), format!("{}/24", self.address(name)));
            ip(&["netns", "add", &ns])?;
            ip(&["-n", &switch, "link", "add", &port, "type", "veth", "peer", "name", "eth0", "netns", &ns])?;
            ip(&["-n", &switch, "link", "set", &port, "master", "br0"])?;
            ip(&["-n", &switch, "link", "set", &port, "up"])?;
            ip(&["-n", &ns, "addr", "add", &address, "dev", "eth0"])?;
            ip(&["-n", &ns, "link", "set", "eth0", "up"])?;
            ip(&["-n", &ns, "link", "set", "lo", "up"])?;
        }
        Ok(())
    }

    /// Takes host `name`'s link down (`up = false`: as if its cable were pulled) or back up.
    pub fn set_link(&self, name: &str, up: bool) {
        let state = if up { "up" } else { "down" };
        ip(&["-n", &self.switch(), "link", "set", &self.port(name), state])
            .unwrap_or_else(|e| panic!("cannot set {name}'s link {state}: {e}"));
    }

    /// `program args` started on host `name` (see [`Proc::spawn`]).
    pub fn spawn(&self, host: &str, what: &str, program: &Path, args: &[&str], env: &[(&str, &str)]) -> Proc {
        let ns = self.ns(host);
        let program = program.to_str().expect("UTF-8 path");
        let mut all = vec!["netns", "exec", &ns, program];
        all.extend_from_slice(args);
        Proc::spawn(what, Path::new("ip"), &all, env)
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        // Deleting a namespace deletes its ends of the links; the switch's go with it.
        for name in &self.names {
            let _ = ip(&["netns", "del", &self.ns(name)]);
        }
        let _ = ip(&["netns", "del", &self.switch()]);
    }
}
