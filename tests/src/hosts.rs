//! Separate hosts on one machine, for the cross-host tests: Linux network namespaces, each with
//! one address on a bridge of its own. The bridge sits in a namespace of its own too (the
//! "switch"), so nothing is added to the machine's own network: no address, route or
//! firewall rule, and no traffic leaves the machine. Needs root and `ip`; [`Hosts::new`]
//! returns `None` (and the test says `SKIPPED` loudly) where they are missing.

use crate::Proc;
use std::path::Path;
use std::process::Command;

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

impl Hosts {
    /// One namespace per name, the n-th (from 1) at 10.213.0.n. `None`, having printed a
    /// `SKIPPED` line, where namespaces cannot be made.
    pub fn new(test: &str, names: &[&str]) -> Option<Hosts> {
        if let Some(why) = unavailable() {
            // Straight to stderr, past the test harness's capture (which hides what a passing
            // test prints with eprintln!): a skip must be seen.
            use std::io::Write as _;
            let _ = writeln!(std::io::stderr(), "SKIPPED: {test}: {why}; this test did not run");
            return None;
        }
        // Short (interface names hold 15 bytes) and unique to this test process.
        let prefix = format!("bg{}", std::process::id() % 100_000);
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
