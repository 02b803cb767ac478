//! `learner`: train MADDPG on the crowded mall (in this process or fed by actors over Zenoh),
//! watch a run live, and benchmark the update round and the transport.

use actor::cli;
use clap::{Parser, Subcommand};
use learner::settings::LearnerSettings;
use learner::trainer::Trainer;
use learner::{
    bench, critic_check, critic_choose, critic_slope, distributed, episode_search, experiment, in_process,
    network, planner_distil, planner_dump, report, slope_follow, transport_bench, watch,
};
use proto::session::ConnectArgs;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

#[derive(Parser)]
#[command(name = "learner", version, about = "Bodyguard learner: MADDPG on the crowded mall")]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train: over Zenoh with actors (started here with --local-actors, or anywhere), or --in-process.
    Train {
        /// The run's config (not needed with --resume, which reads the run's own).
        #[arg(long, required_unless_present = "resume")]
        config: Option<PathBuf>,
        /// Step the worlds in this process instead of receiving transitions (deterministic).
        #[arg(long, conflicts_with = "local_actors")]
        in_process: bool,
        /// Start and supervise this many actor processes on this machine.
        #[arg(long, default_value_t = 0)]
        local_actors: usize,
        /// Where the run's files go (default runs/<run name>).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Continue the run in this directory from its checkpoint.
        #[arg(long, conflicts_with_all = ["config", "run_dir"])]
        resume: Option<PathBuf>,
        /// Override run.episodes.
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        episodes: Option<u64>,
        /// Override run.seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Override [learner] device: cpu, cuda, cuda:N.
        #[arg(long)]
        device: Option<String>,
        /// Override [learner] threads (libtorch).
        #[arg(long)]
        threads: Option<usize>,
        #[command(flatten)]
        connect: ConnectArgs,
    },
    /// Evaluate a finished run against every scripted baseline and draw it: writes eval.json,
    /// eval.md, curves.png, episode.gif and episode.png into the run directory.
    Report {
        #[arg(long)]
        run_dir: PathBuf,
        /// Evaluation episodes per policy.
        #[arg(long, default_value_t = 1000)]
        episodes: u64,
        /// Evaluation seed (episode k is the world of seed mix(S, k) for every policy).
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Train MADDPG and DDPG (best and reference learners, the authors' weighting, one ablation
    /// per lever) for several seeds, evaluate them with every scripted baseline on fixed
    /// episodes, and write the results page (docs/RESULTS.md and docs/results/).
    Experiment {
        /// The best learner.
        #[arg(long, default_value = "configs/mall.toml")]
        config: PathBuf,
        /// The reference learner (Lowe et al.'s hyperparameters).
        #[arg(long, default_value = "configs/mall-reference.toml")]
        reference: PathBuf,
        /// The authors' reward weighting.
        #[arg(long, default_value = "configs/mall-authors.toml")]
        authors: PathBuf,
        /// Only the best learner's MADDPG and DDPG: no reference, authors or ablation arms.
        #[arg(long)]
        only_best: bool,
        /// Training seeds per algorithm: 1..=N.
        #[arg(long, default_value_t = 3)]
        seeds: u64,
        /// Override run.episodes.
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        episodes: Option<u64>,
        #[arg(long, default_value_t = 1000)]
        eval_episodes: u64,
        /// Evaluation seed, distinct from the training seeds.
        #[arg(long, default_value_t = 1000)]
        eval_seed: u64,
        #[arg(long, default_value = "runs/experiment")]
        runs_dir: PathBuf,
        #[arg(long, default_value = "docs/RESULTS.md")]
        results: PathBuf,
        /// libtorch threads (default: one per core).
        #[arg(long)]
        threads: Option<usize>,
        /// Runs trained at once (with `--threads 1`, one per core is fastest).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
        jobs: u64,
        /// Keep every run an earlier experiment finished in --runs-dir on the same config (its
        /// seed and episodes included) and train only the rest. Nothing records the code that
        /// trained a kept run: resume with the build that started the experiment.
        #[arg(long)]
        resume: bool,
    },
    /// The trained critic against Monte-Carlo returns on held-out episodes, per reward term.
    CriticCheck {
        /// A run directory (its checkpoint).
        #[arg(long)]
        run_dir: PathBuf,
        #[arg(long, default_value_t = 200)]
        episodes: u64,
        /// Evaluation seed, distinct from the training seeds.
        #[arg(long, default_value_t = 2000)]
        seed: u64,
        #[arg(long)]
        json: bool,
        /// Also write the scored steps (observations, actions, per-term returns, Q) to this
        /// safetensors file, to fit other value functions to the same returns offline.
        #[arg(long)]
        dump: Option<PathBuf>,
        /// Play the episodes with this run's team (its checkpoint's policy and exploration)
        /// instead of the checked run's own, so that two critics are scored on the same states.
        #[arg(long)]
        episodes_of: Option<PathBuf>,
    },
    /// The critic's slope in each bodyguard's own movement against the world's, measured by
    /// pushing the movement in copies of held-out episodes and playing them out.
    CriticSlope {
        /// A run directory (its checkpoint).
        #[arg(long)]
        run_dir: PathBuf,
        /// Episodes played side by side (every step of each is scored).
        #[arg(long, default_value_t = 64)]
        episodes: u64,
        /// Evaluation seed, distinct from the training seeds.
        #[arg(long, default_value_t = 2000)]
        seed: u64,
        /// The push, in units of the movement difference a1 − a2 (or a3 − a4).
        #[arg(long, default_value_t = 0.1)]
        epsilon: f32,
        #[arg(long)]
        json: bool,
    },
    /// Improve a trained run's actor along the world's own measured slopes of its return, no
    /// critic (docs/results/notes.md, hypotheses 17 and 18).
    SlopeFollow {
        /// A run directory (its checkpoint).
        #[arg(long)]
        run_dir: PathBuf,
        /// Where the improved policy.bin (and with --dump, slopes.safetensors) go.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        options: slope_follow::Options,
    },
    /// Improve a trained run's team by random search over its weights, judged by whole
    /// episodes' returns (docs/results/notes.md, hypothesis 20).
    EpisodeSearch {
        /// A run directory (its config.toml and policy.bin).
        #[arg(long)]
        run_dir: PathBuf,
        /// Where the found policy.bin goes.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        options: episode_search::Options,
    },
    /// Write what the planner's every candidate would gain in the states a team visits, for
    /// the fits in learner/analysis/ (docs/results/notes.md, hypotheses 22, 23, 42 and 43).
    PlannerDump {
        #[arg(long, default_value = "configs/mall.toml")]
        config: PathBuf,
        /// The planner asked: planner or planner-guess, with optional :HORIZON:FUTURES.
        #[arg(long, default_value = "planner")]
        planner: String,
        /// The team that plays the episodes whose states are labelled: shield (what the chooser
        /// was first fitted on), or distilled:NET@THRESHOLD for a DAgger round on the states the
        /// chooser itself visits.
        #[arg(long, default_value = "shield")]
        policy: String,
        #[arg(long, default_value_t = 500)]
        episodes: u64,
        #[arg(long, default_value_t = 3000)]
        seed: u64,
        /// Where planner.safetensors goes.
        #[arg(long)]
        out: PathBuf,
    },
    /// Play a network fitted to the planner's decisions (learner/analysis/planner_distil.py)
    /// against shield, or against `--against` (docs/results/notes.md, hypothesis 23).
    DistilEval {
        #[arg(long, default_value = "configs/mall.toml")]
        config: PathBuf,
        /// The fitted network (safetensors).
        #[arg(long)]
        net: PathBuf,
        /// Leave shield's movement where the network puts more than this on leaving it; with
        /// several, each is played on validation episodes and the best there is evaluated.
        #[arg(long, value_delimiter = ',', default_value = "0.5")]
        threshold: Vec<f32>,
        /// A chooser (NET[@THRESHOLD]) whose departures come first: the network is played
        /// where it keeps shield's movement, as in `distilled:FIRST+NET`, and the figures
        /// printed are the pair's (its departures and its gain on shield).
        #[arg(long)]
        after: Option<String>,
        /// What the network is scored against, paired by episode (an `actor eval --policy`
        /// spec): another chooser, e.g. `distilled:configs/shield-chooser.safetensors@0.7`,
        /// gives the two networks' head-to-head difference.
        #[arg(long, default_value = "shield")]
        against: String,
        /// Episodes of the validation (seed 77,000) and of the evaluation; default 1,000.
        #[arg(long)]
        episodes: Option<u64>,
        /// The evaluation's seed; default 1000, the results page's.
        #[arg(long)]
        eval_seed: Option<u64>,
    },
    /// Play a trained run with its critics choosing each bodyguard's movement among the
    /// planner's candidates, against the run's own team and shield (docs/results/notes.md,
    /// hypothesis 26).
    CriticChoose {
        /// A run directory (its checkpoint and policy.bin).
        #[arg(long)]
        run_dir: PathBuf,
        /// How much more Q (the mean over bodyguards) a candidate must be worth; with several,
        /// each is played on validation episodes and the best there is evaluated.
        #[arg(long, value_delimiter = ',', default_value = "0")]
        margin: Vec<f32>,
        /// Episodes of the validation (seed 77,000) and of the evaluation; default 1,000.
        #[arg(long)]
        episodes: Option<u64>,
        /// The evaluation's seed; default 1000, the results page's.
        #[arg(long)]
        eval_seed: Option<u64>,
    },
    /// A live table of a run's metrics, from any machine that reaches the learner.
    Watch {
        /// The run's name (its config's run.name).
        #[arg(long, default_value = "mall")]
        run: String,
        /// Exit once the learner reports that training is done (what the watch always does now;
        /// kept for scripts).
        #[arg(long)]
        until_done: bool,
        #[command(flatten)]
        connect: ConnectArgs,
    },
    /// Time one MADDPG update round (or, with --transport, transitions per second over Zenoh).
    Bench {
        /// The run's config.
        #[arg(long, default_value = "configs/mall.toml")]
        config: PathBuf,
        #[arg(long)]
        json: bool,
        /// Measure the transport instead: publisher processes → Zenoh → the replay buffer.
        #[arg(long)]
        transport: bool,
        /// With --transport: publisher processes.
        #[arg(long, default_value_t = 2)]
        publishers: usize,
        /// With --transport: batches each publisher sends.
        #[arg(long, default_value_t = 4000)]
        batches: u64,
        /// libtorch threads (default: one per core).
        #[arg(long)]
        threads: Option<usize>,
        /// Rounds timed after warm-up.
        #[arg(long, default_value_t = 50)]
        rounds: usize,
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// One publisher of `bench --transport` (started by it).
    #[command(hide = true)]
    BenchPublisher {
        /// The run's config.
        #[arg(long, default_value = "configs/mall.toml")]
        config: PathBuf,
        #[arg(long)]
        id: String,
        #[arg(long)]
        batches: u64,
        /// The receiving learner's incarnation and this publisher's session with it.
        #[arg(long)]
        incarnation: u64,
        #[arg(long)]
        session: u64,
        #[command(flatten)]
        connect: ConnectArgs,
    },
}

fn main() -> ExitCode {
    actor::subnormals::flush_to_zero();
    cli::default_stop_signals();
    cli::init_logging();
    match cli::parse_args::<Args>("learner") {
        Ok(args) => cli::finish("learner", run(args)),
        Err(code) => code,
    }
}

/// How long a learner told to stop while training may take to checkpoint and leave (closing
/// its Zenoh session can wait on a dead link) before it quits anyway: the newest complete
/// checkpoint then stands, as after a crash (checkpoints are written aside and renamed).
const STOP_GRACE: Duration = Duration::from_secs(4);

/// Raised once the trainer exists: before that a signal has nothing to save and quits at once.
static TRAINING: AtomicBool = AtomicBool::new(false);

/// SIGINT and SIGTERM: before training, quit now (the learner may be waiting for a router or
/// another learner's check); while training, raise `stop` so the loop checkpoints and ends,
/// and quit after [`STOP_GRACE`] whatever it is waiting for. A second signal quits at once.
fn handle_stop_signals(stop: Arc<AtomicBool>) -> anyhow::Result<()> {
    ctrlc::set_handler(move || {
        if !TRAINING.load(Ordering::SeqCst) {
            eprintln!("learner: stopped before training started; nothing to checkpoint");
            std::process::exit(130);
        }
        if stop.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!(
            "learner: stopping: checkpointing, then quitting within {} s (Ctrl-C again to quit now)",
            STOP_GRACE.as_secs()
        );
        std::thread::spawn(|| {
            std::thread::sleep(STOP_GRACE);
            eprintln!(
                "learner: not stopped after {} s; quitting (the newest checkpoint stands)",
                STOP_GRACE.as_secs()
            );
            std::process::exit(130);
        });
    })?;
    Ok(())
}

fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        Command::Train {
            config,
            in_process,
            local_actors,
            run_dir,
            resume,
            episodes,
            seed,
            device,
            threads,
            connect,
        } => {
            let overrides = |c: &mut proto::config::Config| {
                if let Some(n) = episodes {
                    c.run.episodes = n;
                }
                if let Some(d) = &device {
                    c.learner.insert("device".into(), toml::Value::String(d.clone()));
                }
                if let Some(t) = threads {
                    c.learner.insert("threads".into(), toml::Value::Integer(t as i64));
                }
            };
            let stop = Arc::new(AtomicBool::new(false));
            handle_stop_signals(Arc::clone(&stop))?;
            // The network first: a learner that may not run there stops before it writes to
            // a run directory (another learner of the run may be writing to it).
            let network = if in_process {
                None
            } else {
                let name_from = resume
                    .as_ref()
                    .map_or_else(|| config.clone().unwrap_or_default(), |d| d.join("config.toml"));
                Some(network::join(&connect, &cli::load_config(&name_from)?.run.name)?)
            };
            let (mut trainer, config_path) = match &resume {
                Some(dir) => (Trainer::resume(dir, overrides)?, dir.join("config.toml")),
                None => {
                    let path = config.expect("clap requires --config without --resume");
                    let mut config = cli::load_config(&path)?;
                    if let Some(s) = seed {
                        config.run.seed = s;
                    }
                    overrides(&mut config);
                    let settings = LearnerSettings::from_config(&config)?;
                    let dir = run_dir.unwrap_or_else(|| PathBuf::from("runs").join(&config.run.name));
                    (Trainer::new(config, settings, &dir)?, path)
                }
            };
            anyhow::ensure!(seed.is_none() || resume.is_none(), "--seed cannot change a resumed run");
            tch::set_num_threads(trainer.settings.thread_count() as i32);
            TRAINING.store(true, Ordering::SeqCst);
            let started = std::time::Instant::now();
            match network {
                None => {
                    in_process::train(&mut trainer, in_process::Report::Own, &stop)?;
                    trainer.checkpoint()?;
                    trainer.write_policy(stop.load(Ordering::SeqCst))?;
                }
                Some(network) => {
                    let options =
                        distributed::Options { connect, local_actors, config_path, show_progress: true };
                    distributed::train(&mut trainer, &options, network, Arc::clone(&stop))?;
                }
            }
            let dir = trainer.run_dir.0.display();
            let verb = if stop.load(Ordering::SeqCst) { "stopped" } else { "finished" };
            eprintln!(
                "learner: {verb}: {} episodes, {} rounds in {:.1} s; policy {dir}/policy.bin, checkpoint {dir}/checkpoint, metrics {dir}/metrics.jsonl",
                trainer.episodes(),
                trainer.rounds(),
                started.elapsed().as_secs_f64()
            );
        }
        Command::Watch { run, until_done: _, connect } => watch::watch(&connect, &run)?,
        Command::Experiment {
            config,
            reference,
            authors,
            only_best,
            seeds,
            episodes,
            eval_episodes,
            eval_seed,
            runs_dir,
            results,
            threads,
            jobs,
            resume,
        } => {
            anyhow::ensure!(seeds > 0 && eval_episodes > 0, "--seeds and --eval-episodes must be at least 1");
            let settings = LearnerSettings { threads: threads.unwrap_or(0), ..LearnerSettings::default() };
            tch::set_num_threads(settings.thread_count() as i32);
            // The page quotes the command that regenerates it; --resume only says how this
            // regeneration went.
            let command = std::env::args()
                .filter(|a| a != "--resume")
                .map(|a| if a.contains(' ') { format!("{a:?}") } else { a })
                .collect::<Vec<_>>()
                .join(" ");
            let command = command.replacen(&std::env::args().next().unwrap_or_default(), "learner", 1);
            let plan = experiment::Plan {
                config_path: config,
                reference_path: (!only_best).then_some(reference),
                authors_path: (!only_best).then_some(authors),
                ablations: !only_best,
                seeds: (1..=seeds).collect(),
                episodes,
                eval_episodes,
                eval_seed,
                runs_dir,
                results,
                command,
                jobs: jobs as usize,
                resume,
            };
            let written = experiment::run(&plan)?;
            eprintln!("wrote {}", written.display());
        }
        Command::CriticCheck { run_dir, episodes, seed, json, dump, episodes_of } => {
            let check =
                critic_check::check(&run_dir, episodes, seed, dump.as_deref(), episodes_of.as_deref())?;
            if json {
                println!("{}", serde_json::to_string(&check)?);
            } else {
                print!("{}", check.table());
            }
        }
        Command::CriticSlope { run_dir, episodes, seed, epsilon, json } => {
            let check = critic_slope::check(&run_dir, episodes, seed, epsilon)?;
            if json {
                println!("{}", serde_json::to_string(&check)?);
            } else {
                print!("{}", check.table());
            }
        }
        Command::SlopeFollow { run_dir, out, options } => slope_follow::train(&run_dir, &out, &options)?,
        Command::EpisodeSearch { run_dir, out, options } => episode_search::search(&run_dir, &out, &options)?,
        Command::PlannerDump { config, planner, policy, episodes, seed, out } => {
            let config = cli::load_config(&config)?;
            let planner = match actor::policy::PolicySpec::parse(&planner).map_err(anyhow::Error::msg)? {
                actor::policy::PolicySpec::Planner(planner) => planner,
                _ => anyhow::bail!("--planner {planner:?}: expected planner or planner-guess"),
            };
            let player = actor::policy::PolicySpec::parse(&policy).map_err(anyhow::Error::msg)?;
            planner_dump::dump(&config, &planner, &player, episodes, seed, &out)?;
        }
        Command::DistilEval { config, net, threshold, after, against, episodes, eval_seed } => {
            let config = cli::load_config(&config)?;
            planner_distil::eval(&config, &net, &threshold, after.as_deref(), &against, episodes, eval_seed)?
        }
        Command::CriticChoose { run_dir, margin, episodes, eval_seed } => {
            critic_choose::eval(&run_dir, &margin, episodes, eval_seed)?
        }
        Command::Report { run_dir, episodes, seed } => {
            anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
            for file in report::report(&run_dir, episodes, seed)? {
                eprintln!("wrote {}", file.display());
            }
            print!("{}", std::fs::read_to_string(run_dir.join("eval.md"))?);
        }
        Command::Bench { config, json, transport: true, publishers, batches, .. } => {
            let config = cli::load_config(&config)?;
            anyhow::ensure!(publishers > 0 && batches > 0, "--publishers and --batches must be at least 1");
            let report = transport_bench::run(&config, publishers, batches)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!("{report}");
            }
        }
        Command::BenchPublisher { config, id, batches, incarnation, session, connect } => {
            let binding = transport_bench::Binding { incarnation, session };
            transport_bench::publish(&cli::load_config(&config)?, &connect, &id, batches, binding)?;
        }
        Command::Bench { config, json, threads, rounds, device, .. } => {
            let config = cli::load_config(&config)?;
            let settings =
                LearnerSettings { device, threads: threads.unwrap_or(0), ..LearnerSettings::default() };
            let report =
                bench::update_round(&config, settings.thread_count(), rounds, settings.open_device()?)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!("{report}");
            }
        }
    }
    Ok(())
}
