//! `actor`: evaluate, benchmark, trace and render the crowded mall (and, with `run`, roll out
//! for a learner over Zenoh).

use actor::policy::PolicySpec;
use actor::{bench, cli, eval, remote, render, trace};
use clap::{Parser, Subcommand};
use proto::session::ConnectArgs;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser)]
#[command(name = "actor", version, about = "Bodyguard rollout actor: the crowded mall and its bodyguards")]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Roll out for a learner over Zenoh until it finishes training.
    Run {
        /// The run's config.
        #[arg(long, default_value = "configs/mall.toml")]
        config: PathBuf,
        /// This actor's name in the run (one key chunk); default actor-<host>-<pid>.
        #[arg(long)]
        id: Option<String>,
        /// Worlds stepped side by side (default: the config's actor.envs).
        #[arg(long)]
        envs: Option<usize>,
        /// Mixed into this actor's random streams.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[command(flatten)]
        connect: ConnectArgs,
    },
    /// Score a policy on N fixed episodes: mean ± 95% CI per metric.
    Eval {
        /// The run's config.
        #[arg(long, default_value = "configs/mall.toml")]
        config: PathBuf,
        /// none, random, circle, threat-vector, shield, planner[-guess][:H:F[:M]] (a measure, not a team), distilled:NET[@T] (a network fitted to the planner), or a weights file (e.g. runs/NAME/policy.bin).
        #[arg(long)]
        policy: String,
        #[arg(long)]
        episodes: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print one JSON object on the last line instead of the table.
        #[arg(long)]
        json: bool,
        /// Also report `teacher_gap`: how far the policy's movements are from this policy's
        /// (e.g. shield, the team a learner imitates) in the states the policy visits.
        #[arg(long)]
        teacher: Option<String>,
        /// Also report each figure's difference from this policy's on the same episodes, paired
        /// by episode (e.g. shield): far narrower intervals than two separate evaluations give.
        #[arg(long)]
        against: Option<String>,
    },
    /// Environment steps per second on one thread.
    Bench {
        /// The run's config.
        #[arg(long, default_value = "configs/mall.toml")]
        config: PathBuf,
        #[arg(long, default_value = "circle")]
        policy: String,
        /// Worlds stepped side by side.
        #[arg(long, default_value_t = 64)]
        envs: usize,
        /// Seconds measured (after a warm-up of a fifth of that).
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// Also report the time per stage of the step (slows the step a little).
        #[arg(long)]
        stages: bool,
        #[arg(long)]
        json: bool,
    },
    /// Record one seeded episode as JSON lines.
    Trace {
        /// The run's config.
        #[arg(long, default_value = "configs/mall.toml")]
        config: PathBuf,
        #[arg(long)]
        policy: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Draw a trace: .svg or .png (final state with trails) or .gif (animated).
    Render {
        #[arg(long)]
        trace: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Leave out the ring the bodyguards should hold.
        #[arg(long)]
        no_ring: bool,
        /// Leave out the sight lines of threatening bystanders.
        #[arg(long)]
        no_sight_lines: bool,
        /// Picture side in pixels.
        #[arg(long, default_value_t = 640)]
        pixels: u32,
    },
}

fn main() -> ExitCode {
    cli::default_stop_signals();
    cli::init_logging();
    match cli::parse_args::<Args>("actor") {
        Ok(args) => cli::finish("actor", run(args)),
        Err(code) => code,
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        Command::Run { config, id, envs, seed, connect } => {
            let config = cli::load_config(&config)?;
            let id = id.unwrap_or_else(default_actor_id);
            let envs = envs.unwrap_or(config.actor.envs);
            remote::run(&config, &remote::RunOptions { id, envs, seed, connect })?;
        }
        Command::Eval { config, policy, episodes, seed, json, teacher, against } => {
            let config = cli::load_config(&config)?;
            let policy = PolicySpec::parse(&policy).map_err(anyhow::Error::msg)?;
            let against = against.map(|a| PolicySpec::parse(&a).map_err(anyhow::Error::msg)).transpose()?;
            let mut summary =
                eval::evaluate_against(&config, &policy, against.as_ref(), episodes, seed, true)?;
            if let Some(teacher) = teacher {
                let teacher = PolicySpec::parse(&teacher).map_err(anyhow::Error::msg)?;
                summary.teacher_gap = Some(eval::teacher_gap(&config, &policy, &teacher, episodes, seed)?);
            }
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                print!("{}", summary.table());
            }
        }
        Command::Bench { config, policy, envs, seconds, stages, json } => {
            let config = cli::load_config(&config)?;
            let policy = PolicySpec::parse(&policy).map_err(anyhow::Error::msg)?;
            anyhow::ensure!(seconds > 0.0 && seconds.is_finite(), "--seconds must be positive");
            let measure = Duration::from_secs_f64(seconds);
            let result = bench::bench(&config, &policy, envs, measure / 5, measure, stages)?;
            if json {
                println!("{}", serde_json::to_string(&result)?);
            } else {
                println!(
                    "policy {}, {} envs: {} steps in {:.2} s",
                    result.policy, result.envs, result.steps, result.seconds
                );
                for (stage, ns) in &result.stage_ns_per_step {
                    println!("  {stage:<24} {ns:>7.0} ns/step");
                }
                println!("steps_per_sec {:.0}", result.steps_per_sec);
            }
        }
        Command::Trace { config, policy, seed, out } => {
            let config = cli::load_config(&config)?;
            let policy = PolicySpec::parse(&policy).map_err(anyhow::Error::msg)?;
            let (header, steps) = trace::record(&config, &policy, seed)?;
            trace::write(&out, &header, &steps)?;
            eprintln!("wrote {} ({} steps of policy {})", out.display(), steps.len() - 1, header.policy);
        }
        Command::Render { trace, out, no_ring, no_sight_lines, pixels } => {
            anyhow::ensure!((64..=4096).contains(&pixels), "--pixels must be between 64 and 4096");
            let (header, steps) = trace::read(&trace)?;
            let options = render::RenderOptions { ring: !no_ring, sight_lines: !no_sight_lines, pixels };
            render::render(&header, &steps, &out, &options)?;
            eprintln!("wrote {}", out.display());
        }
    }
    Ok(())
}

fn default_actor_id() -> String {
    let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
    let host: String = host.trim().chars().filter(|c| c.is_ascii_alphanumeric() || *c == '-').collect();
    format!("actor-{}-{}", if host.is_empty() { "local" } else { &host }, std::process::id())
}
