//! What both binaries share at the command line: logging set-up, and turning every error into
//! one line on stderr with exit code 2 (no backtraces for users).

use clap::Parser;
use std::process::ExitCode;

/// Logs go to stderr through `tracing`; `RUST_LOG` filters (default `info`, with Zenoh's own
/// crates at `error`: their warnings about connection attempts are expected while peers come
/// and go; `RUST_LOG=info,zenoh=info` shows them).
pub fn init_logging() {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,zenoh=error,zenoh_transport=error,zenoh_link_tcp=error")
    });
    use tracing_subscriber::prelude::*;
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false);
    let _ = tracing_subscriber::registry().with(filter).with(ZenohHandshakeRefusals).with(fmt).try_init();
}

/// Turns Zenoh's `Received a close message (reason 0) in response to an InitSyn on: …`, which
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
        if !event.metadata().target().starts_with("zenoh") {
            return true;
        }
        let mut message = Message(String::new());
        event.record(&mut message);
        let Some(link) = message.0.split("in response to an InitSyn on: ").nth(1) else { return true };
        static SAID: std::sync::Once = std::sync::Once::new();
        SAID.call_once(|| {
            let link = link.split(" at ").next().unwrap_or(link).trim();
            eprintln!(
                "WARN the Zenoh peer closed the connection during the handshake ({link}): it requires authentication and this process has no credentials or wrong ones; set {} and {} to a user:password line of the learner's --auth-dictionary (or the router's dictionary_file). Still retrying.",
                proto::session::USER_ENV,
                proto::session::PASSWORD_ENV
            );
        });
        false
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

/// Loads a config file, as every subcommand does.
pub fn load_config(path: &std::path::Path) -> anyhow::Result<proto::config::Config> {
    Ok(proto::config::Config::load(path)?)
}
