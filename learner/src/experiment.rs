//! `learner experiment`: the paper's question answered with figures. Every *arm* (a learner
//! configuration) is trained for several seeds in-process (deterministic, and the fastest way on
//! one machine), every trained team and every scripted baseline plays the same fixed evaluation
//! episodes, and `docs/RESULTS.md` is written (`experiment/page.rs`).
//!
//! The arms: the best learner (`--config`, `configs/mall.toml`) as MADDPG and as DDPG (the
//! same learner with a local critic: the paper's comparison on equal terms), the reference
//! MADDPG and DDPG (`--reference`), the authors' reward weighting as MADDPG and DDPG
//! (`--authors`), and one ablation per lever: the best MADDPG with that lever set back to the
//! reference's value, and with each lever that is not in it added.
//!
//! With `--resume`, a run an earlier experiment finished on the same config is kept, not
//! trained again (`experiment-run.toml` in its directory says it finished and how long it
//! took; its checkpoint says on which config).

use crate::critic_check::{self, CriticCheck};
use crate::critic_slope::{self, CriticSlope};
use crate::in_process::Report;
use crate::maddpg::MaddpgConfig;
use crate::report::baselines;
use crate::run_log::{self, LogRow};
use crate::settings::LearnerSettings;
use crate::trainer::{RunDir, Trainer};
use actor::behaviour::{self, Behaviour};
use actor::eval::{play_episodes, EvalSummary};
use actor::policy::PolicySpec;
use actor::progress::Progress;
use actor::world::EpisodeStats;
use plotters::style::RGBColor;
use proto::config::Config;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

mod page;

/// What an experiment runs.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The best learner: its MADDPG and DDPG arms, and the ablations.
    pub config_path: PathBuf,
    /// The reference learner (Lowe et al.'s hyperparameters), if compared.
    pub reference_path: Option<PathBuf>,
    /// The authors' reward weighting, if compared.
    pub authors_path: Option<PathBuf>,
    /// Train one ablation per lever of the best learner.
    pub ablations: bool,
    pub seeds: Vec<u64>,
    /// Training episodes per run (default: each config's).
    pub episodes: Option<u64>,
    pub eval_episodes: u64,
    /// The evaluation seed: distinct from the training seeds.
    pub eval_seed: u64,
    /// Where the runs go (one directory each).
    pub runs_dir: PathBuf,
    /// The Markdown file to write; its pictures go in a `results/` directory beside it.
    pub results: PathBuf,
    /// The command line that regenerates it, quoted in the file.
    pub command: String,
    /// Runs trained at once, each on its own thread (libtorch's threads are per process: give
    /// each run one, `--threads 1`, and as many jobs as cores).
    pub jobs: usize,
    /// Keep the runs an earlier experiment finished in `runs_dir` on the same config, and
    /// train only the others (an interrupted regeneration goes on where it stopped).
    pub resume: bool,
}

/// Episodes `critic-slope` plays side by side for each best and reference arm (every step of
/// each scored, one bodyguard pushed per step).
const SLOPE_EPISODES: u64 = 64;

/// The learner's departures from the reference, each named and listed by the config keys
/// that make it, `table.key` (keys that only make sense together are one lever). An ablation
/// removes the lever's keys, which puts them back to the reference defaults.
pub const LEVERS: &[(&str, &[&str])] = &[
    ("residual on shield's advice", &["policy.residual", "maddpg.cloning_movement_weight"]),
    (
        "shield's advice",
        &[
            "scenario.observation.shield_advice",
            "scenario.observation.advice_chooser",
            "policy.residual",
            "maddpg.cloning_movement_weight",
        ],
    ),
    (
        "imitation of shield",
        &[
            "maddpg.cloning_weight",
            "maddpg.cloning_decay_rounds",
            "maddpg.cloning_pretrain_rounds",
            "maddpg.cloning_pretrain_lr",
            "learner.demonstration_episodes",
            "actor.label_policy",
        ],
    ),
    ("labels of visited states", &["actor.label_policy"]),
    ("the distilled chooser's advice", &["scenario.observation.advice_chooser"]),
    ("actor width", &["policy.hidden"]),
    ("reward heads", &["maddpg.reward_heads"]),
    ("parameter sharing", &["maddpg.share_parameters"]),
    ("reweighted training reward", &["maddpg.train_threat_weight", "maddpg.train_ring_weight"]),
    ("target-actor export", &["maddpg.export_target_actor"]),
    ("exploration noise", &["actor.exploration_noise"]),
    ("learning-rate decay", &["maddpg.lr_decay_rounds", "maddpg.lr_final"]),
    ("learning rate", &["maddpg.lr"]),
    ("update rate", &["maddpg.env_steps_per_round"]),
    ("batch size", &["maddpg.batch_size"]),
    ("critic width", &["maddpg.critic_hidden"]),
    ("exploration temperature", &["maddpg.gumbel_temperature"]),
    ("target step", &["maddpg.tau"]),
];

/// `config` as a TOML document, each `table.key` (or `table.subtable.key`) removed where
/// present; `None` if none of `keys` is set in `config`, so the ablation would train the best
/// learner again.
fn without_keys(config: &Config, keys: &[&str]) -> anyhow::Result<Option<Config>> {
    let mut doc = toml::Value::try_from(config)?;
    let defaults = toml::Value::try_from(Config::default())?;
    let mut removed = false;
    for key in keys {
        let path: Vec<&str> = key.split('.').collect();
        let (&name, tables) =
            path.split_last().filter(|(_, t)| !t.is_empty()).expect("LEVERS keys are table.key");
        let default = tables.iter().try_fold(&defaults, |v, t| v.get(t)).and_then(|t| t.get(name));
        let table = tables.iter().try_fold(&mut doc, |v, t| v.get_mut(t));
        if let Some(t) = table.and_then(toml::Value::as_table_mut) {
            if t.get(name).is_some_and(|v| Some(v) != default) {
                removed = true;
            }
            t.remove(name);
        }
    }
    Ok(removed.then(|| doc.try_into()).transpose()?)
}

/// Levers measured the other way round: the best MADDPG with one of these added (those that
/// did not earn a place in the default, kept measured so the page says what they are worth).
fn additions() -> Vec<(&'static str, &'static str, toml::Value)> {
    vec![
        ("reward heads", "reward_heads", toml::Value::Boolean(true)),
        // From 0.01 to `lr_final`'s default, 0.001, over the rounds of 10,000 episodes.
        ("learning-rate decay", "lr_decay_rounds", toml::Value::Integer(2240)),
        ("twin critics", "twin_critics", toml::Value::Boolean(true)),
        ("blocking credit", "train_blocking_weight", toml::Value::Float(1.0)),
        // Schaul et al.'s α, with `prioritised_replay_beta`'s default (their β's start, 0.4).
        ("prioritised replay", "prioritised_replay_alpha", toml::Value::Float(0.6)),
        ("cloning symmetries", "cloning_symmetries", toml::Value::Boolean(true)),
    ]
}

/// The ablation arms' colour in the curves.
const GREY: RGBColor = RGBColor(127, 127, 127);

/// A switch of the config, for the additions that are not `[maddpg]` keys.
type Switch = fn(&mut Config) -> &mut bool;

/// The additions that are the actors', not the learner's: what they see and how they read it.
const SEEN_ADDITIONS: [(&str, &str, Switch); 2] = [
    ("the goal frame", "[policy] goal_frame", |c| &mut c.policy.goal_frame),
    ("closing speeds", "[scenario.observation] closing_speeds", |c| {
        &mut c.scenario.observation.closing_speeds
    }),
];

/// What an arm is, for the page's sections.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Role {
    Best,
    Reference,
    Authors,
    Ablation,
}

/// One learner configuration and its trained runs.
pub(crate) struct Arm {
    pub(crate) name: String,
    pub(crate) role: Role,
    /// One line: what differs from `maddpg`, the `--config` learner with the global critic.
    pub(crate) what: String,
    pub(crate) config: Config,
    pub(crate) colour: RGBColor,
    pub(crate) runs: Vec<Run>,
    /// Mean over the seeds' runs.
    pub(crate) behaviour: Option<Behaviour>,
    /// The first seed's critic against Monte-Carlo returns.
    pub(crate) critic: Option<CriticCheck>,
    /// `critic-slope` on the first seed's run (the best and reference arms).
    pub(crate) slope: Option<CriticSlope>,
}

pub(crate) struct Run {
    pub(crate) seed: u64,
    /// Kept from an earlier experiment (`Plan::resume`), not trained by this one.
    pub(crate) kept: bool,
    pub(crate) dir: PathBuf,
    /// Evaluation episodes in episode order (paired across arms: episode k is one world).
    pub(crate) episodes: Vec<EpisodeStats>,
    pub(crate) log: Vec<LogRow>,
    pub(crate) seconds: f64,
}

impl Arm {
    /// Pooled over every seed's evaluation episodes.
    pub(crate) fn pooled(&self) -> EvalSummary {
        let all: Vec<EpisodeStats> = self.runs.iter().flat_map(|r| r.episodes.iter().copied()).collect();
        EvalSummary::of(&self.name, 0, &all)
    }
}

/// Everything the page shows besides the arms.
pub(crate) struct Scripted {
    pub(crate) table: Vec<(String, EvalSummary, Vec<EpisodeStats>)>,
    pub(crate) behaviours: Vec<(String, Behaviour)>,
    /// `report::planners`' figures: the room above `shield`, not teams to beat.
    pub(crate) planners: Vec<(String, EvalSummary, Vec<EpisodeStats>)>,
    /// The goal checked on episodes the table does not hold, and ten times as many of them.
    pub(crate) goal: Option<GoalCheck>,
}

/// The best MADDPG against the best scripted team (by the table's return), paired by episode
/// on `episodes` of `seed`, averaged over the training seeds episode by episode: a gain on
/// `shield` of a fortieth of an episode's return is within the interval of the table's 1,000
/// episodes.
pub(crate) struct GoalCheck {
    pub(crate) against: String,
    pub(crate) episodes: u64,
    pub(crate) seed: u64,
    pub(crate) return_gain: actor::eval::MetricSummary,
    pub(crate) residual_gain: actor::eval::MetricSummary,
}

/// Plays `arm`'s runs and the scripted team `against` on `GoalCheck`'s episodes.
fn check_goal(plan: &Plan, arm: &Arm, against: &str, spec: &PolicySpec) -> anyhow::Result<GoalCheck> {
    let (episodes, seed) = (10 * plan.eval_episodes, plan.eval_seed + 1000);
    let theirs = play_episodes(&arm.config, spec, episodes, seed, false)?;
    let ours = arm
        .runs
        .iter()
        .map(|r| {
            play_episodes(&arm.config, &PolicySpec::Weights(r.dir.join("policy.bin")), episodes, seed, false)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let pairs = || ours.iter().map(|o| (&o[..], &theirs[..]));
    Ok(GoalCheck {
        against: against.into(),
        episodes,
        seed,
        return_gain: page::paired_runs(pairs(), page::episode_return),
        residual_gain: page::paired_runs(pairs(), page::residual),
    })
}

/// Runs the plan and writes the results file; returns its path.
pub fn run(plan: &Plan) -> anyhow::Result<PathBuf> {
    let base = actor::cli::load_config(&plan.config_path)?;
    let mut arms = arms(plan, &base)?;
    train_every_arm(plan, &mut arms)?;
    for arm in &mut arms {
        let mut sum = Behaviour::default();
        for r in &arm.runs {
            let spec = PolicySpec::Weights(r.dir.join("policy.bin"));
            let b = behaviour::measure(&arm.config, &spec, plan.eval_episodes, plan.eval_seed)?;
            sum.threatened_steps += b.threatened_steps;
            sum.angle_to_threat_deg += b.angle_to_threat_deg / arm.runs.len() as f64;
            sum.threat_blocked += b.threat_blocked / arm.runs.len() as f64;
            sum.guard_distance += b.guard_distance / arm.runs.len() as f64;
        }
        arm.behaviour = Some(sum);
        if matches!(arm.role, Role::Best | Role::Reference) {
            arm.critic = Some(critic_check::check(&arm.runs[0].dir, 200, plan.eval_seed + 1, None, None)?);
            arm.slope = Some(critic_slope::check(&arm.runs[0].dir, SLOPE_EPISODES, plan.eval_seed + 1, 0.1)?);
        }
    }
    let mut scripted =
        Scripted { table: Vec::new(), behaviours: Vec::new(), planners: Vec::new(), goal: None };
    for (name, spec) in crate::report::planners() {
        let episodes = play_episodes(&base, &spec, plan.eval_episodes, plan.eval_seed, false)?;
        scripted.planners.push((name.into(), EvalSummary::of(name, plan.eval_seed, &episodes), episodes));
    }
    for (name, spec) in baselines() {
        let episodes = play_episodes(&base, &spec, plan.eval_episodes, plan.eval_seed, false)?;
        scripted.table.push((name.into(), EvalSummary::of(name, plan.eval_seed, &episodes), episodes));
        let b = behaviour::measure(&base, &spec, plan.eval_episodes, plan.eval_seed)?;
        scripted.behaviours.push((name.into(), b));
    }
    let best_scripted = baselines()
        .into_iter()
        .zip(&scripted.table)
        .max_by(|(_, a), (_, b)| a.1.return_.mean.total_cmp(&b.1.return_.mean))
        .map(|((name, spec), _)| (name, spec));
    if let (Some((name, spec)), Some(maddpg)) = (best_scripted, arms.first()) {
        scripted.goal = Some(check_goal(plan, maddpg, name, &spec)?);
    }
    let pictures = plan.results.parent().unwrap_or(Path::new(".")).join("results");
    std::fs::create_dir_all(&pictures)?;
    let figures = page::draw(plan, &base, &arms, &scripted, &pictures)?;
    std::fs::write(&plan.results, page::write(plan, &base, &arms, &scripted, &figures)?)?;
    Ok(plan.results.clone())
}

/// The arms of the plan, untrained.
fn arms(plan: &Plan, base: &Config) -> anyhow::Result<Vec<Arm>> {
    let with_critic = |config: &Config, critic: &str| {
        let mut c = config.clone();
        c.maddpg.insert("critic".into(), toml::Value::String(critic.into()));
        c
    };
    let arm = |name: &str, role, what: &str, config: Config, colour| Arm {
        name: name.into(),
        role,
        what: what.into(),
        config,
        colour,
        runs: Vec::new(),
        behaviour: None,
        critic: None,
        slope: None,
    };
    // Named by the config, not as "the best learner": the page is also made for other configs
    // (a scenario of another size, a learner under test), and its arms must say what they are.
    let best = |critic: &str| format!("`{}`, {critic} critic", plan.config_path.display());
    let mut arms = vec![
        arm("maddpg", Role::Best, &best("global"), with_critic(base, "global"), RGBColor(31, 119, 180)),
        arm("ddpg", Role::Best, &best("local"), with_critic(base, "local"), RGBColor(214, 39, 40)),
    ];
    if let Some(path) = &plan.reference_path {
        let reference = actor::cli::load_config(path)?;
        for (name, critic, colour) in [
            ("maddpg-reference", "global", RGBColor(23, 190, 207)),
            ("ddpg-reference", "local", RGBColor(255, 127, 14)),
        ] {
            let what = format!("`{}`, {critic} critic", path.display());
            arms.push(arm(name, Role::Reference, &what, with_critic(&reference, critic), colour));
        }
    }
    if let Some(path) = &plan.authors_path {
        let authors = actor::cli::load_config(path)?;
        let hp = MaddpgConfig::from_config(&authors)?;
        for (name, critic, colour) in [
            ("maddpg-authors", "global", RGBColor(148, 103, 189)),
            ("ddpg-authors", "local", RGBColor(227, 119, 194)),
        ] {
            let what = format!(
                "`{}` (trained on threat ×{}, ring ×{}), {critic} critic",
                path.display(),
                hp.train_threat_weight,
                hp.train_ring_weight
            );
            arms.push(arm(name, Role::Authors, &what, with_critic(&authors, critic), colour));
        }
    }
    if plan.ablations {
        for (lever, keys) in LEVERS {
            let Some(config) = without_keys(&with_critic(base, "global"), keys)? else { continue };
            MaddpgConfig::from_config(&config)?;
            LearnerSettings::from_config(&config)?;
            let name = format!("maddpg without {lever}");
            let what = format!("`{}` back to the reference", keys.join("`, `"));
            arms.push(arm(&name, Role::Ablation, &what, config, GREY));
        }
        let added = |lever: &str, what: &str, config| {
            arm(&format!("maddpg with {lever}"), Role::Ablation, what, config, GREY)
        };
        for (lever, key, value) in additions() {
            if base.maddpg.contains_key(key) {
                continue;
            }
            let mut config = with_critic(base, "global");
            let what = format!("`{key} = {value}` added");
            config.maddpg.insert(key.into(), value);
            if MaddpgConfig::from_config(&config)?.validate_for(&config.scenario).is_err() {
                // A lever this learner cannot take (symmetries are refused with shield's advice).
                continue;
            }
            arms.push(added(lever, &what, config));
        }
        for (lever, key, flag) in SEEN_ADDITIONS {
            let mut config = with_critic(base, "global");
            if !std::mem::replace(flag(&mut config), true) {
                arms.push(added(lever, &format!("`{key} = true` added"), config));
            }
        }
    }
    // Every arm must be trainable before the first of an hour's runs starts, not at its own.
    for arm in &arms {
        MaddpgConfig::from_config(&arm.config)?
            .validate_for(&arm.config.scenario)
            .map_err(|e| anyhow::anyhow!("arm {}: {e}", arm.name))?;
    }
    Ok(arms)
}

/// Every arm's runs, `plan.jobs` at a time, each arm's in seed order.
fn train_every_arm(plan: &Plan, arms: &mut [Arm]) -> anyhow::Result<()> {
    use std::sync::Mutex;
    // Whether each run is kept is decided here, once, so that the ETA counts only what is left
    // to train and each run acts on the same decision.
    let jobs: Vec<(usize, u64, Option<f64>)> = (0..arms.len())
        .flat_map(|a| plan.seeds.iter().map(move |&s| (a, s)))
        .map(|(a, seed)| (a, seed, kept_run(plan, &arms[a], seed)))
        .collect();
    let total = jobs.len();
    let to_train = jobs.iter().filter(|(_, _, kept)| kept.is_none()).count();
    // One run at a time shows its own progress; several at once add their episodes to one
    // count, which `report_training` shows.
    let episodes_to_train: u64 = jobs
        .iter()
        .filter(|(_, _, kept)| kept.is_none())
        .map(|&(a, seed, _)| run_of(plan, &arms[a], seed).0.run.episodes)
        .sum();
    let trained_episodes = AtomicU64::new(0);
    let report = if plan.jobs <= 1 { Report::Own } else { Report::Into(&trained_episodes) };
    let workers_done = AtomicBool::new(false);
    let queue = Mutex::new(jobs.into_iter());
    let finished: Mutex<Vec<(usize, Run)>> = Mutex::new(Vec::new());
    let started = std::time::Instant::now();
    let shared: &[Arm] = arms;
    std::thread::scope(|scope| -> anyhow::Result<()> {
        let workers: Vec<_> = (0..plan.jobs.max(1))
            .map(|_| {
                scope.spawn(|| -> anyhow::Result<()> {
                    loop {
                        let Some((a, seed, kept)) = queue.lock().expect("queue").next() else { return Ok(()) };
                        let arm = &shared[a];
                        let run = train_and_evaluate(plan, arm, seed, kept, report)?;
                        let summary = EvalSummary::of(&arm.name, plan.eval_seed, &run.episodes);
                        let kept = if run.kept { " (kept from an earlier experiment)" } else { "" };
                        let mut finished = finished.lock().expect("finished");
                        finished.push((a, run));
                        let (done, elapsed) = (finished.len(), started.elapsed().as_secs_f64());
                        // Kept runs take no time: the rate and what is left are the trained runs'.
                        let trained = finished.iter().filter(|(_, r)| !r.kept).count();
                        let eta = match (trained, to_train - trained) {
                            (_, 0) => String::from("0 s"),
                            (0, _) => String::from("?"),
                            (n, left) => format!("{:.0} s", elapsed / n as f64 * left as f64),
                        };
                        eprintln!(
                            "experiment: {done}/{total} runs done ({elapsed:.0} s, ETA {eta}): {} seed {seed}{kept}: residual threat {:.3}, return {:.3}",
                            arm.name, summary.residual_threat.mean, summary.return_.mean
                        );
                    }
                })
            })
            .collect();
        if matches!(report, Report::Into(_)) && episodes_to_train > 0 {
            scope.spawn(|| report_training(&trained_episodes, episodes_to_train, &workers_done));
        }
        let results: Vec<_> = workers.into_iter().map(|w| w.join()).collect();
        // Before any error or panic leaves: the scope waits for the reporter, which waits for this.
        workers_done.store(true, Ordering::Relaxed);
        results.into_iter().try_for_each(|r| r.expect("an experiment worker panicked"))
    })?;
    let mut finished = finished.into_inner().expect("finished");
    finished.sort_by_key(|(a, run)| (*a, run.seed));
    for (a, run) in finished {
        arms[a].runs.push(run);
    }
    Ok(())
}

/// Shows the episodes trained so far by all of the experiment's runs, until `done`.
fn report_training(trained: &AtomicU64, total: u64, done: &AtomicBool) {
    let mut progress = Progress::new("experiment: training", total, "episodes");
    while !done.load(Ordering::Relaxed) {
        std::thread::sleep(std::time::Duration::from_millis(500));
        progress.set(trained.load(Ordering::Relaxed), String::new);
    }
    progress.finish(trained.load(Ordering::Relaxed), "");
}

/// What a finished run leaves in its directory: its training time. Written last, so a run
/// stopped part way has none; the config it trained on is the checkpoint's.
const FINISHED: &str = "experiment-run.toml";

/// Trains `arm` for `seed`, or keeps the run an earlier experiment finished on the same config
/// (`kept`: its training time, from `kept_run`), and plays its policy on the evaluation
/// episodes.
fn train_and_evaluate(
    plan: &Plan,
    arm: &Arm,
    seed: u64,
    kept: Option<f64>,
    report: Report,
) -> anyhow::Result<Run> {
    let (config, run_dir) = run_of(plan, arm, seed);
    let (seconds, policy) = match kept {
        Some(seconds) => (seconds, run_dir.policy()),
        None => {
            if run_dir.0.exists() {
                std::fs::remove_dir_all(&run_dir.0)?;
            }
            let started = std::time::Instant::now();
            let settings = LearnerSettings::from_config(&config)?;
            let mut trainer = Trainer::new(config.clone(), settings, &run_dir.0)?;
            crate::in_process::train(&mut trainer, report, &AtomicBool::new(false))?;
            trainer.checkpoint()?;
            let policy = trainer.write_policy(false)?;
            let seconds = started.elapsed().as_secs_f64();
            write_finished(&run_dir, seconds)?;
            (seconds, policy)
        }
    };
    let episodes =
        play_episodes(&config, &PolicySpec::Weights(policy), plan.eval_episodes, plan.eval_seed, false)?;
    let log = run_log::read(&run_dir.metrics())?;
    Ok(Run { seed, kept: kept.is_some(), dir: run_dir.0, episodes, log, seconds })
}

/// The config `arm` trains on for `seed`, and the directory its run goes in.
fn run_of(plan: &Plan, arm: &Arm, seed: u64) -> (Config, RunDir) {
    let mut config = arm.config.clone();
    config.run.seed = seed;
    if let Some(n) = plan.episodes {
        config.run.episodes = n;
    }
    let slug: String = arm.name.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '-' }).collect();
    (config, RunDir(plan.runs_dir.join(format!("{slug}-seed{seed}"))))
}

/// With `plan.resume`, the training time of the run an earlier experiment finished for `arm` and
/// `seed` on the same config; `None` where the run is to be trained.
fn kept_run(plan: &Plan, arm: &Arm, seed: u64) -> Option<f64> {
    let (config, run_dir) = run_of(plan, arm, seed);
    plan.resume.then(|| finished_seconds(&run_dir, &config)).flatten()
}

/// `FINISHED`'s contents.
#[derive(serde::Serialize, serde::Deserialize)]
struct Finished {
    seconds: f64,
}

fn write_finished(run_dir: &RunDir, seconds: f64) -> anyhow::Result<()> {
    let text = toml::to_string(&Finished { seconds })?;
    crate::validation::write_whole(&run_dir.0.join(FINISHED), text.as_bytes())
}

/// The training time of the run in `run_dir` if it finished, and its checkpoint holds exactly
/// `config`; `None` if it did not finish, or trained on anything else.
fn finished_seconds(run_dir: &RunDir, config: &Config) -> Option<f64> {
    let text = std::fs::read_to_string(run_dir.0.join(FINISHED)).ok()?;
    let finished: Finished = toml::from_str(&text).ok()?;
    let trained_on = crate::checkpoint::peek_config(&run_dir.checkpoint()).ok()?;
    let files = [run_dir.policy(), run_dir.metrics()];
    (trained_on == *config && files.iter().all(|f| f.exists())).then_some(finished.seconds)
}

/// The first evaluation-style seed from `from` on whose episode 0 a bystander comes close to the
/// VIP with `circle` guarding (total threat of at least 3): the episode the pictures show.
pub(crate) fn closing_in_seed(config: &Config, from: u64) -> anyhow::Result<u64> {
    for seed in from..from + 200 {
        let stats = play_episodes(config, &PolicySpec::Circle, 1, seed, false)?;
        if stats[0].total_threat >= 3.0 && stats[0].contacts > 0 {
            return Ok(seed);
        }
    }
    Ok(from)
}

/// The log rows of several runs averaged row by row (rows align: same logging interval).
pub(crate) fn mean_log(runs: &[Run]) -> Vec<LogRow> {
    let n = runs.iter().map(|r| r.log.len()).min().unwrap_or(0);
    (0..n)
        .map(|i| {
            let rows: Vec<&LogRow> = runs.iter().map(|r| &r.log[i]).collect();
            let mean = |f: fn(&LogRow) -> f64| rows.iter().map(|r| f(r)).sum::<f64>() / rows.len() as f64;
            LogRow {
                episodes: rows[0].episodes,
                return_mean: mean(|r| r.return_mean),
                residual_threat: mean(|r| r.residual_threat),
                ..LogRow::default()
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use actor::experience::Labeller;
    use actor::vec_env::VecEnv;
    use std::sync::Arc;

    /// A user trains any file of `configs/` as it ships: each one loads, validates, has
    /// `[maddpg]` and `[learner]` tables the learner accepts for its scenario, and the teams it
    /// names (the demonstrating one, the actors' labeller, the advice its world observes, with
    /// the chooser files beside it) build. `small.toml` is the tests' own.
    #[test]
    fn every_shipped_config_is_one_the_learner_accepts() {
        let dir = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../configs"));
        let mut names = Vec::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let name = path.file_name().unwrap().to_string_lossy().into_owned();
                // `load` validates the config as well as reading it.
                let config = Config::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
                let hp = MaddpgConfig::from_config(&config).unwrap_or_else(|e| panic!("{name}: {e}"));
                hp.validate_for(&config.scenario).unwrap_or_else(|e| panic!("{name}: {e}"));
                let settings =
                    LearnerSettings::from_config(&config).unwrap_or_else(|e| panic!("{name}: {e}"));
                if settings.demonstration_episodes > 0 {
                    crate::demonstrations::demonstrating_team(&config, &settings, 0)
                        .unwrap_or_else(|e| panic!("{name}: {e}"));
                }
                let envs = VecEnv::new(Arc::new(config.scenario.clone()), 1, 0, true);
                Labeller::from_config(&config, &envs, 0).unwrap_or_else(|e| panic!("{name}: {e}"));
                names.push(name);
            }
        }
        names.sort();
        let want = ["mall-authors.toml", "mall-reference.toml", "mall-six.toml", "mall.toml", "small.toml"];
        assert_eq!(names, want);
    }

    /// Every lever of `configs/mall.toml` that it sets comes off as a config the learner
    /// accepts, nested keys included: without shield's advice the scenario no longer observes it
    /// and the policy is no longer residual.
    #[test]
    fn every_lever_of_the_papers_config_comes_off_cleanly() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/mall.toml");
        let base = Config::load(std::path::Path::new(path)).unwrap();
        let mut removed = 0;
        for (lever, keys) in LEVERS {
            let Some(config) = without_keys(&base, keys).unwrap() else { continue };
            config.validate().unwrap_or_else(|e| panic!("without {lever}: {e}"));
            MaddpgConfig::from_config(&config).unwrap_or_else(|e| panic!("without {lever}: {e}"));
            removed += 1;
        }
        assert!(removed >= 5, "only {removed} levers are set in configs/mall.toml");
        let plain = without_keys(&base, &["scenario.observation.shield_advice", "policy.residual"]).unwrap();
        let plain = plain.expect("configs/mall.toml observes shield's advice");
        assert!(!plain.scenario.observation.shield_advice && !plain.policy.residual);
        assert_eq!(plain.scenario.obs_dim(), base.scenario.obs_dim() - 2);
    }

    /// The actors' additions (`SEEN_ADDITIONS`) are arms of the best MADDPG with that one
    /// switch on, and nothing else changed.
    #[test]
    fn each_seen_addition_turns_on_its_switch_alone() {
        let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/mall.toml"));
        let base = Config::load(&path).unwrap();
        let plan = Plan {
            config_path: path,
            reference_path: None,
            authors_path: None,
            ablations: true,
            seeds: vec![1],
            episodes: None,
            eval_episodes: 1,
            eval_seed: 1000,
            runs_dir: PathBuf::new(),
            results: PathBuf::new(),
            command: String::new(),
            jobs: 1,
            resume: false,
        };
        let arms = arms(&plan, &base).unwrap();
        let best = &arms.iter().find(|a| a.name == "maddpg").unwrap().config;
        for (lever, _, flag) in SEEN_ADDITIONS {
            let added = arms.iter().find(|a| a.name == format!("maddpg with {lever}")).expect(lever);
            let mut want = best.clone();
            assert!(!std::mem::replace(flag(&mut want), true), "{lever} is on in configs/mall.toml");
            assert!(added.config == want, "{lever}: the arm changes more than its switch");
        }
    }

    /// With `resume`, a run that finished on the arm's config is kept as it is (its policy, its
    /// training time); one on another config, or one stopped part way, is trained again.
    #[test]
    fn resume_keeps_only_runs_finished_on_the_same_config() {
        let dir = std::env::temp_dir().join(format!("bodyguard-experiment-resume-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let config = Config::parse("[run]\nepisodes = 2\n[scenario]\nepisode_steps = 5\n").unwrap();
        let arm = Arm {
            name: "maddpg".into(),
            role: Role::Best,
            what: String::new(),
            config: config.clone(),
            colour: RGBColor(0, 0, 0),
            runs: Vec::new(),
            behaviour: None,
            critic: None,
            slope: None,
        };
        let plan = Plan {
            config_path: PathBuf::new(),
            reference_path: None,
            authors_path: None,
            ablations: false,
            seeds: vec![1],
            episodes: None,
            eval_episodes: 2,
            eval_seed: 1000,
            runs_dir: dir.clone(),
            results: dir.join("RESULTS.md"),
            command: String::new(),
            jobs: 1,
            resume: true,
        };
        let first = train_and_evaluate(&plan, &arm, 1, kept_run(&plan, &arm, 1), Report::Quiet).unwrap();
        assert!(!first.kept);
        let policy = std::fs::read(first.dir.join("policy.bin")).unwrap();
        let again = train_and_evaluate(&plan, &arm, 1, kept_run(&plan, &arm, 1), Report::Quiet).unwrap();
        assert!(again.kept);
        assert_eq!(again.seconds, first.seconds);
        assert_eq!(std::fs::read(again.dir.join("policy.bin")).unwrap(), policy);
        assert_eq!(again.episodes.len(), 2);

        let longer = Plan { episodes: Some(3), ..plan.clone() };
        assert!(
            !train_and_evaluate(&longer, &arm, 1, kept_run(&longer, &arm, 1), Report::Quiet).unwrap().kept,
            "another config is retrained"
        );
        std::fs::remove_file(first.dir.join(FINISHED)).unwrap();
        assert!(
            !train_and_evaluate(&longer, &arm, 1, kept_run(&longer, &arm, 1), Report::Quiet).unwrap().kept,
            "an unfinished run is retrained"
        );
        let fresh = Plan { resume: false, ..longer };
        assert!(
            !train_and_evaluate(&fresh, &arm, 1, kept_run(&fresh, &arm, 1), Report::Quiet).unwrap().kept,
            "without resume, every run is trained"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
