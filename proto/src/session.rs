//! Joining the Zenoh network: one argument struct for every binary's connection flags, turned
//! into a `zenoh::Config` in one place.
//!
//! Multicast scouting is off, so nothing is discovered by accident. The learner is a Zenoh
//! router: it listens (default `tcp/0.0.0.0:7447`) and routes between everyone connected to it
//! (an actor's metrics reach a watcher through it). Actors and watchers are clients: they listen
//! on nothing and connect (default `tcp/127.0.0.1:7447`), retrying for as long as it takes, so
//! an actor started before its learner, or outliving one, carries on when a learner appears.
//! With a `zenohd` router, point everyone's `--connect` at it (the learner's too).

use anyhow::Context as _;
use std::path::PathBuf;
use zenoh::Wait;

/// The learner's default listening endpoint (SPEC §5).
pub const DEFAULT_LISTEN: &str = "tcp/0.0.0.0:7447";
/// Where actors and watchers look for the learner by default.
pub const DEFAULT_CONNECT: &str = "tcp/127.0.0.1:7447";
/// Environment variables holding Zenoh user/password credentials (kept off command lines).
pub const USER_ENV: &str = "BODYGUARD_ZENOH_USER";
pub const PASSWORD_ENV: &str = "BODYGUARD_ZENOH_PASSWORD";

/// Connection flags shared by `learner` and `actor`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConnectArgs {
    /// A Zenoh configuration file (JSON5, e.g. configs/zenoh/actor.json5); the flags below
    /// override its endpoints.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Endpoint to connect to (repeatable), e.g. tcp/10.0.0.5:7447.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Require Zenoh user/password authentication from every peer that connects: a file of
    /// `user:password` lines. Peers authenticate with BODYGUARD_ZENOH_USER and
    /// BODYGUARD_ZENOH_PASSWORD.
    #[arg(long, value_name = "FILE")]
    pub auth_dictionary: Option<PathBuf>,
}

/// What a process does on the network, which sets its defaults.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Listens for actors and watchers.
    Learner,
    /// Connects to a learner or router.
    Actor,
}

impl ConnectArgs {
    /// The Zenoh configuration these flags describe for `role`.
    pub fn zenoh_config(&self, role: Role) -> anyhow::Result<zenoh::Config> {
        let mut config = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| anyhow::anyhow!("cannot load Zenoh config {}: {e}", path.display()))?,
            None => zenoh::Config::default(),
        };
        let mut set = |key: &str, value: String| {
            config.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("Zenoh config {key} = {value}: {e}"))
        };
        if self.zenoh_config.is_none() {
            set("scouting/multicast/enabled", "false".into())?;
            match role {
                Role::Learner => {
                    set("mode", "\"router\"".into())?;
                    set("listen/endpoints", json_list(&[DEFAULT_LISTEN.to_string()]))?;
                }
                Role::Actor => {
                    set("mode", "\"client\"".into())?;
                    set("connect/endpoints", json_list(&[DEFAULT_CONNECT.to_string()]))?;
                    // Wait for a learner (or router) as long as it takes, at start and after
                    // losing it, instead of giving up.
                    set("connect/timeout_ms", "-1".into())?;
                    set("connect/exit_on_failure", "false".into())?;
                }
            }
        }
        if !self.listen.is_empty() {
            set("listen/endpoints", json_list(&self.listen))?;
        }
        if !self.connect.is_empty() {
            set("connect/endpoints", json_list(&self.connect))?;
        }
        if let Some(dictionary) = &self.auth_dictionary {
            anyhow::ensure!(dictionary.is_file(), "auth dictionary {} is not a file", dictionary.display());
            set(
                "transport/auth/usrpwd/dictionary_file",
                serde_json::to_string(&dictionary.display().to_string())?,
            )?;
        }
        if let (Ok(user), Ok(password)) = (std::env::var(USER_ENV), std::env::var(PASSWORD_ENV)) {
            set("transport/auth/usrpwd/user", serde_json::to_string(&user)?)?;
            set("transport/auth/usrpwd/password", serde_json::to_string(&password)?)?;
        }
        Ok(config)
    }

    /// Opens the session. Zenoh needs a multi-threaded Tokio runtime, which it starts itself
    /// when called, as here, from plain threads.
    pub fn open(&self, role: Role) -> anyhow::Result<zenoh::Session> {
        let config = self.zenoh_config(role)?;
        zenoh::open(config)
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))
            .context("cannot open the Zenoh session")
    }
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).expect("strings serialise")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roles_get_their_defaults_and_flags_override_them() {
        let args = ConnectArgs::default();
        let learner = args.zenoh_config(Role::Learner).unwrap();
        assert!(learner.get_json("listen/endpoints").unwrap().contains("0.0.0.0:7447"));
        assert_eq!(learner.get_json("scouting/multicast/enabled").unwrap(), "false");
        let actor = args.zenoh_config(Role::Actor).unwrap();
        assert!(actor.get_json("connect/endpoints").unwrap().contains("127.0.0.1:7447"));
        let custom = ConnectArgs { connect: vec!["tcp/10.1.2.3:7000".into()], ..Default::default() };
        assert!(custom
            .zenoh_config(Role::Actor)
            .unwrap()
            .get_json("connect/endpoints")
            .unwrap()
            .contains("10.1.2.3:7000"));
    }

    #[test]
    fn the_shipped_zenoh_configs_load() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/zenoh");
        for name in ["learner.json5", "actor.json5", "router.json5", "learner-behind-router.json5"] {
            let args = ConnectArgs { zenoh_config: Some(dir.join(name)), ..Default::default() };
            let config = args.zenoh_config(Role::Actor).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(config.get_json("scouting/multicast/enabled").unwrap(), "false", "{name}");
        }
    }

    #[test]
    fn a_bad_endpoint_is_a_clear_error() {
        let bad = ConnectArgs { listen: vec!["nonsense".into()], ..Default::default() };
        let err = bad.zenoh_config(Role::Learner).unwrap_err().to_string();
        assert!(err.contains("listen/endpoints"), "{err}");
    }
}
