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
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false)
        .try_init();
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
