//! What both binaries share at the command line: logging set-up, and turning every error into
//! one line on stderr with exit code 2 (no backtraces for users).

use anyhow::Context as _;
use clap::Parser;
use std::process::ExitCode;

/// Logs go to stderr through `tracing`; `RUST_LOG` filters (default `info`, with Zenoh's own
/// crates at `error`: their warnings about connection attempts are expected while peers come
/// and go; `RUST_LOG=info,zenoh=info` shows them).
/// Puts SIGINT and SIGTERM back to their default action, ending the process. A process started
/// with them ignored (a non-interactive shell starts background jobs with SIGINT ignored, and
/// children inherit that) would otherwise never stop on Ctrl-C or `kill -INT`. Handlers
/// installed later, such as the learner's checkpoint-then-stop one, take over from these.
pub fn default_stop_signals() {
    // SAFETY: `signal` with `SIG_DFL` only resets a disposition; it runs first thing in `main`,
    // before any other thread exists.
    unsafe {
        libc::signal(libc::SIGINT, libc::SIG_DFL);
        libc::signal(libc::SIGTERM, libc::SIG_DFL);
    }
}

pub fn init_logging() {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        // Zenoh's accept debug lines carry the reason a peer failed authentication; they are
        // turned into one line per reason below, and the rest of them dropped.
        tracing_subscriber::EnvFilter::new(format!(
            "info,zenoh=error,zenoh_transport=error,zenoh_link_tcp=error,{ACCEPT_TARGET}=debug"
        ))
    });
    use tracing_subscriber::prelude::*;
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false);
    let _ = tracing_subscriber::registry().with(filter).with(ZenohHandshakeRefusals).with(fmt).try_init();
}

/// Turns Zenoh's `Received a close message (reason 0) in response to an InitSyn on: …` (or
/// `… an OpenSyn …`), which
/// it logs at every retry (every few seconds), into one line that says what it means and what
/// to do: a peer that requires authentication closes the handshake of a process without its
/// credentials (or with wrong ones). The raw lines are dropped.
struct ZenohHandshakeRefusals;

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for ZenohHandshakeRefusals {
    fn event_enabled(
        &self,
        event: &tracing::Event<'_>,
        _: tracing_subscriber::layer::Context<'_, S>,
    ) -> bool {
        let target = event.metadata().target();
        if !target.starts_with("zenoh") {
            return true;
        }
        let mut message = Message(String::new());
        event.record(&mut message);
        if target == ACCEPT_TARGET {
            if *event.metadata().level() == tracing::Level::DEBUG {
                refused_a_peer(&message.0);
                return false;
            }
            return true;
        }
        // InitSyn: closed before any credentials were asked for (this process has none); OpenSyn:
        // closed after it sent them (wrong ones).
        let Some((_, link)) = message
            .0
            .split_once("in response to an InitSyn on: ")
            .or_else(|| message.0.split_once("in response to an OpenSyn on: "))
        else {
            return true;
        };
        static SAID: std::sync::Once = std::sync::Once::new();
        SAID.call_once(|| {
            let to = link.split("dst: ").nth(1).unwrap_or(link);
            let to = to.split([',', ' ']).next().unwrap_or(to);
            eprintln!(
                "WARN {to} closed the connection during the handshake: it requires authentication and this process has no credentials or wrong ones; set {} and {} to a user:password line of the learner's --auth-dictionary (or the router's dictionary_file). Still retrying.",
                proto::session::USER_ENV,
                proto::session::PASSWORD_ENV
            );
        });
        false
    }
}

/// Where Zenoh logs why it refused an incoming connection (at debug level).
const ACCEPT_TARGET: &str = "zenoh_transport::unicast::establishment::accept";

/// On a listening process (the learner): a peer failed Zenoh's user/password authentication.
/// Logged once per reason (a peer that keeps knocking retries every few seconds).
fn refused_a_peer(zenoh_message: &str) {
    if !zenoh_message.contains("UsrPwd extension") {
        return;
    }
    let why = if zenoh_message.contains("Invalid password") {
        "a wrong password"
    } else if zenoh_message.contains("Invalid user") {
        "a user not in the dictionary"
    } else if zenoh_message.contains("Expected extension") {
        "no credentials"
    } else {
        "credentials that do not check out"
    };
    static SAID: std::sync::Mutex<Vec<&'static str>> = std::sync::Mutex::new(Vec::new());
    let mut said = SAID.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if !said.contains(&why) {
        said.push(why);
        let zenoh_says = zenoh_message.split(" at /").next().unwrap_or(zenoh_message).trim();
        eprintln!(
            "WARN refused a peer with {why} (Zenoh: {zenoh_says}): it reaches nothing; give its host a user:password line of --auth-dictionary in {} and {} (further such refusals are not logged)",
            proto::session::USER_ENV,
            proto::session::PASSWORD_ENV
        );
    }
}

struct Message(String);

impl tracing::field::Visit for Message {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
}

/// Parses arguments as `A`; on a usage error prints one line and returns exit code 2.
pub fn parse_args<A: Parser>(program: &str) -> Result<A, ExitCode> {
    A::try_parse().map_err(|e| {
        use clap::error::ErrorKind;
        if matches!(
            e.kind(),
            ErrorKind::DisplayHelp
                | ErrorKind::DisplayVersion
                | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
        ) {
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
        // clap explains over several lines, then prints usage: keep the explanation, on one line.
        let rendered = e.render().to_string();
        let problem: Vec<&str> = rendered
            .lines()
            .map(str::trim)
            .take_while(|l| !l.is_empty() && !l.starts_with("Usage:"))
            .collect();
        let problem = problem.join(" ");
        eprintln!("{program}: error: {} (see {program} --help)", problem.trim_start_matches("error: "));
        ExitCode::from(2)
    })
}

/// Runs `body`, printing any error as `program: error: a: b: c` and returning exit code 2.
pub fn finish(program: &str, result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let chain: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("{program}: error: {}", chain.join(": "));
            ExitCode::from(2)
        }
    }
}

/// Loads a config file, as every subcommand does, with the network it names for the advice
/// (so that a file that is not one is this error, not a world that cannot be built).
pub fn load_config(path: &std::path::Path) -> anyhow::Result<proto::config::Config> {
    let config = proto::config::Config::load(path)?;
    crate::policy::distilled::advice_chooser(&config.scenario)
        .with_context(|| format!("config {}", path.display()))?;
    Ok(config)
}
