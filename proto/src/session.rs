//! Joining the Zenoh network: one argument struct for every binary's connection flags, turned
//! into a `zenoh::Config` in one place.
//!
//! Multicast scouting is off, so nothing is discovered by accident. The learner is a Zenoh
//! router: it listens (default `tcp/127.0.0.1:7447`) and routes between everyone connected to it
//! (an actor's metrics reach a watcher through it). Actors and watchers are clients: they listen
//! on nothing and connect (default `tcp/127.0.0.1:7447`), retrying for as long as it takes, so
//! an actor started before its learner, or outliving one, carries on when a learner appears.
//! With a `zenohd` router, point everyone's `--connect` at it (the learner's too).
//!
//! A learner refuses to listen beyond loopback without authentication (a usrpwd dictionary or
//! mutual TLS) unless told `--allow-unauthenticated`: on an open endpoint any host that reaches
//! it can feed the replay buffer, read the policy and pose as the learner to its actors.

use anyhow::Context as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The learner's default listening endpoint: loopback, so that a learner started without
/// flags is not open to the network (across machines: `--listen tcp/0.0.0.0:7447` with
/// `--auth-dictionary`).
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";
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
    /// (Learner) Listen beyond loopback without authentication all the same: any host that
    /// reaches the endpoint can then publish into the run, read its weights and pose as its
    /// learner.
    #[arg(long)]
    pub allow_unauthenticated: bool,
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
    /// when called, as here, from plain threads. A learner that would listen beyond loopback
    /// without authentication refuses, unless `--allow-unauthenticated`.
    pub fn open(&self, role: Role) -> anyhow::Result<zenoh::Session> {
        let config = self.zenoh_config(role)?;
        if role == Role::Learner && !self.allow_unauthenticated {
            if let Some(endpoint) = exposed_endpoint(&config) {
                anyhow::bail!(
                    "refusing to listen on {endpoint} without authentication: any host that reaches it could feed the replay buffer, read the policy and pose as the learner; pass --auth-dictionary FILE (README: Who may join), listen on 127.0.0.1, or pass --allow-unauthenticated to accept that"
                );
            }
        }
        let is_client = config.get_json("mode").is_ok_and(|m| m.trim_matches('"') == "client");
        let opened = Arc::new(AtomicBool::new(false));
        if is_client {
            let endpoints = config.get_json("connect/endpoints").unwrap_or_default();
            announce_the_wait(endpoints, Arc::clone(&opened));
        }
        let session = zenoh::open(config).wait();
        opened.store(true, Ordering::SeqCst);
        session.map_err(|e| anyhow::anyhow!("{e}")).context("cannot open the Zenoh session")
    }
}

/// How long a client waits silently for its first connection, and how often it then says it is
/// still waiting.
const SILENT_WAIT: Duration = Duration::from_secs(1);
const STILL_WAITING_EVERY: Duration = Duration::from_secs(10);

/// A client's `open` waits for as long as nothing accepts it at `endpoints`: say so once it
/// has taken a moment, then every [`STILL_WAITING_EVERY`], until `opened`.
fn announce_the_wait(endpoints: String, opened: Arc<AtomicBool>) {
    let started = Instant::now();
    let waited = move |until: Duration| {
        while started.elapsed() < until {
            if opened.load(Ordering::SeqCst) {
                return false;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        !opened.load(Ordering::SeqCst)
    };
    let _ = std::thread::Builder::new().name("connect-wait".into()).spawn(move || {
        if !waited(SILENT_WAIT) {
            return;
        }
        tracing::info!("waiting for the learner (or its router) at {endpoints}: nothing has accepted this process there yet; start it, or check --connect");
        let mut next = SILENT_WAIT + STILL_WAITING_EVERY;
        while waited(next) {
            tracing::info!("still waiting for the learner (or its router) at {endpoints}, {} s", next.as_secs());
            next += STILL_WAITING_EVERY;
        }
    });
}

impl ConnectArgs {
    /// The endpoints this process listens on, for messages (none for a client).
    pub fn listen_endpoints(&self, role: Role) -> Vec<String> {
        self.zenoh_config(role).map(|c| listen_endpoints(&c)).unwrap_or_default()
    }

    /// The endpoints this process connects to, for messages (`[]` when it only listens).
    pub fn connect_endpoints(&self, role: Role) -> String {
        self.zenoh_config(role)
            .ok()
            .and_then(|c| c.get_json("connect/endpoints").ok())
            .unwrap_or_else(|| "[]".into())
    }
}

/// The first endpoint `config` listens on beyond loopback, if it does so without
/// authentication (neither a usrpwd dictionary nor mutual TLS).
pub fn exposed_endpoint(config: &zenoh::Config) -> Option<String> {
    let set = |key: &str| config.get_json(key).ok().filter(|v| v != "null" && v != "false");
    if set("transport/auth/usrpwd/dictionary_file").is_some()
        || set("transport/link/tls/enable_mtls").is_some()
    {
        return None;
    }
    listen_endpoints(config).into_iter().find(|e| !is_loopback(e))
}

/// The endpoints `config` listens on: its own list, or Zenoh's default for its mode.
fn listen_endpoints(config: &zenoh::Config) -> Vec<String> {
    let mode = config.get_json("mode").ok().map(|m| m.trim_matches('"').to_string());
    let mode = mode.filter(|m| m != "null").unwrap_or_else(|| "peer".into());
    let value: serde_json::Value = config
        .get_json("listen/endpoints")
        .ok()
        .and_then(|j| serde_json::from_str(&j).ok())
        .unwrap_or_default();
    // A list, or one list per mode.
    let list = match &value {
        serde_json::Value::Object(per_mode) => per_mode.get(&mode).cloned().unwrap_or_default(),
        other => other.clone(),
    };
    match list {
        serde_json::Value::Array(items) => {
            items.iter().filter_map(|i| i.as_str().map(String::from)).collect()
        }
        // Unset: Zenoh's defaults, `tcp/[::]:7447` for a router and `tcp/[::]:0` for a peer.
        _ if mode == "client" => Vec::new(),
        _ => vec!["tcp/[::]:7447".into()],
    }
}

/// Whether an endpoint (`proto/address[?config][#metadata]`) can only be reached from this
/// machine: a loopback address, `localhost`, or a Unix socket. Anything else, host names
/// included, counts as reachable from the network.
fn is_loopback(endpoint: &str) -> bool {
    let endpoint = endpoint.split(['?', '#']).next().unwrap_or_default();
    let Some((protocol, address)) = endpoint.split_once('/') else { return false };
    if protocol.starts_with("unixsock") {
        return true;
    }
    let host = match address.strip_prefix('[') {
        Some(v6) => v6.split(']').next().unwrap_or_default(),
        None => address.rsplit_once(':').map_or(address, |(host, _)| host),
    };
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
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
        assert!(learner.get_json("listen/endpoints").unwrap().contains("127.0.0.1:7447"));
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
    fn loopback_endpoints_are_told_from_reachable_ones() {
        for local in ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/localhost:7447", "unixsock-stream//tmp/z"]
        {
            assert!(is_loopback(local), "{local}");
        }
        for open in ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/10.0.0.5:7447", "tcp/myhost:7447", "nonsense"]
        {
            assert!(!is_loopback(open), "{open}");
        }
        assert!(is_loopback("tcp/127.0.0.1:7447#iface=lo"));
    }

    #[test]
    fn a_learner_open_to_the_network_needs_authentication_or_consent() {
        let learner = |args: ConnectArgs| args.zenoh_config(Role::Learner).unwrap();
        assert_eq!(exposed_endpoint(&learner(ConnectArgs::default())), None, "the default is loopback");
        let open = ConnectArgs { listen: vec!["tcp/0.0.0.0:7447".into()], ..Default::default() };
        assert_eq!(exposed_endpoint(&learner(open.clone())).as_deref(), Some("tcp/0.0.0.0:7447"));
        let err = open.open(Role::Learner).expect_err("an open learner started").to_string();
        assert!(err.contains("refusing to listen on tcp/0.0.0.0:7447 without authentication"), "{err}");
        assert!(err.contains("--auth-dictionary") && err.contains("--allow-unauthenticated"), "{err}");
        let dictionary = std::env::temp_dir().join(format!("bodyguard-session-{}.txt", std::process::id()));
        std::fs::write(&dictionary, "u:p\n").unwrap();
        let authenticated = ConnectArgs { auth_dictionary: Some(dictionary.clone()), ..open };
        assert_eq!(exposed_endpoint(&learner(authenticated)), None);
        std::fs::remove_file(dictionary).ok();
        // A Zenoh config file without endpoints listens where Zenoh's router default does.
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/zenoh");
        let file = ConnectArgs { zenoh_config: Some(dir.join("learner.json5")), ..Default::default() };
        assert!(exposed_endpoint(&learner(file)).is_some());
        let mut bare = zenoh::Config::default();
        bare.insert_json5("mode", "\"router\"").unwrap();
        assert_eq!(exposed_endpoint(&bare).as_deref(), Some("tcp/[::]:7447"));
        let behind =
            ConnectArgs { zenoh_config: Some(dir.join("learner-behind-router.json5")), ..Default::default() };
        assert_eq!(exposed_endpoint(&learner(behind)), None, "a client listens on nothing");
    }

    #[test]
    fn a_bad_endpoint_is_a_clear_error() {
        let bad = ConnectArgs { listen: vec!["nonsense".into()], ..Default::default() };
        let err = bad.zenoh_config(Role::Learner).unwrap_err().to_string();
        assert!(err.contains("listen/endpoints"), "{err}");
    }
}
