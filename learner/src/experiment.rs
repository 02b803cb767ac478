//! `learner experiment`: the paper's question answered with figures. MADDPG and DDPG are each
//! trained for several seeds (in-process: deterministic, and the fastest way on one machine),
//! every trained team and every scripted baseline plays the same fixed evaluation episodes,
//! and `docs/RESULTS.md` is written with the table, the training curves, an episode of each
//! algorithm, and a measure of the trained behaviour.

use crate::report::{self, baselines, Curve, EvalTable};
use crate::run_log::{self, LogRow};
use crate::settings::LearnerSettings;
use crate::trainer::Trainer;
use actor::behaviour::{self, Behaviour};
use actor::eval::{play_episodes, EvalSummary};
use actor::policy::PolicySpec;
use actor::world::EpisodeStats;
use plotters::style::RGBColor;
use proto::config::Config;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

/// What an experiment runs.
#[derive(Debug, Clone)]
pub struct Plan {
    pub config_path: PathBuf,
    pub seeds: Vec<u64>,
    /// Training episodes per run (default: the config's).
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
}

/// One algorithm's trained runs.
struct Algorithm {
    name: &'static str,
    critic: &'static str,
    colour: RGBColor,
    runs: Vec<Run>,
}

struct Run {
    seed: u64,
    dir: PathBuf,
    episodes: Vec<EpisodeStats>,
    log: Vec<LogRow>,
    seconds: f64,
}

/// Runs the plan and writes the results file; returns its path.
pub fn run(plan: &Plan) -> anyhow::Result<PathBuf> {
    let base = Config::load(&plan.config_path)?;
    let mut algorithms = vec![
        Algorithm { name: "maddpg", critic: "global", colour: RGBColor(31, 119, 180), runs: vec![] },
        Algorithm { name: "ddpg", critic: "local", colour: RGBColor(214, 39, 40), runs: vec![] },
    ];
    for algorithm in &mut algorithms {
        for &seed in &plan.seeds {
            let mut config = base.clone();
            config.run.seed = seed;
            if let Some(n) = plan.episodes {
                config.run.episodes = n;
            }
            config.maddpg.insert("critic".into(), toml::Value::String(algorithm.critic.into()));
            let dir = plan.runs_dir.join(format!("{}-seed{seed}", algorithm.name));
            if dir.exists() {
                std::fs::remove_dir_all(&dir)?;
            }
            tracing::info!("training {} seed {seed} into {}", algorithm.name, dir.display());
            let started = std::time::Instant::now();
            let settings = LearnerSettings::from_config(&config)?;
            let mut trainer = Trainer::new(config.clone(), settings, &dir)?;
            crate::in_process::train(&mut trainer, true, &AtomicBool::new(false))?;
            trainer.checkpoint()?;
            let policy = trainer.write_policy()?;
            let seconds = started.elapsed().as_secs_f64();
            let episodes = play_episodes(
                &config,
                &PolicySpec::Weights(policy),
                plan.eval_episodes,
                plan.eval_seed,
                false,
            )?;
            let log = run_log::read(&trainer.run_dir.metrics())?;
            algorithm.runs.push(Run { seed, dir, episodes, log, seconds });
        }
    }
    let mut scripted = EvalTable::default();
    let mut behaviours: Vec<(String, Behaviour)> = Vec::new();
    for (name, spec) in baselines() {
        scripted.policies.insert(
            name.into(),
            actor::eval::evaluate(&base, &spec, plan.eval_episodes, plan.eval_seed, false)?,
        );
        behaviours.push((name.into(), behaviour::measure(&base, &spec, plan.eval_episodes, plan.eval_seed)?));
    }
    for a in &algorithms {
        let policy = PolicySpec::Weights(a.runs[0].dir.join("policy.bin"));
        behaviours.insert(
            0,
            (
                format!("{} (seed {})", a.name, a.runs[0].seed),
                behaviour::measure(&base, &policy, plan.eval_episodes, plan.eval_seed)?,
            ),
        );
    }
    behaviours.sort_by_key(|(n, _)| !(n.starts_with("maddpg") || n.starts_with("ddpg")));

    let pictures = plan.results.parent().unwrap_or(Path::new(".")).join("results");
    std::fs::create_dir_all(&pictures)?;
    let curves_png = pictures.join("curves.png");
    let curves: Vec<(String, Vec<LogRow>, RGBColor)> = algorithms
        .iter()
        .map(|a| {
            (format!("{} (training, mean of {} seeds)", a.name, a.runs.len()), mean_log(&a.runs), a.colour)
        })
        .collect();
    let curve_refs: Vec<Curve> = curves
        .iter()
        .map(|(label, rows, colour)| Curve { label: label.clone(), rows, colour: *colour })
        .collect();
    report::draw_curves(&curve_refs, &scripted, &curves_png)?;
    let mut episode_pngs = Vec::new();
    for a in &algorithms {
        let png = pictures.join(format!("{}-episode.png", a.name));
        let run_config = Config::load(&a.runs[0].dir.join("config.toml"))?;
        report::render_episode(
            &run_config,
            &PolicySpec::Weights(a.runs[0].dir.join("policy.bin")),
            plan.eval_seed,
            &png,
        )?;
        episode_pngs.push((a.name, png));
    }
    let tv_png = pictures.join("threat-vector-episode.png");
    report::render_episode(&base, &PolicySpec::ThreatVector, plan.eval_seed, &tv_png)?;

    let text =
        write_results(plan, &base, &algorithms, &scripted, &behaviours, &curves_png, &episode_pngs, &tv_png)?;
    std::fs::write(&plan.results, text)?;
    Ok(plan.results.clone())
}

/// The log rows of several runs averaged row by row (rows align: same logging interval).
fn mean_log(runs: &[Run]) -> Vec<LogRow> {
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

/// Pooled over every seed's evaluation episodes.
fn pooled(a: &Algorithm) -> EvalSummary {
    let all: Vec<EpisodeStats> = a.runs.iter().flat_map(|r| r.episodes.iter().copied()).collect();
    EvalSummary::of(a.name, 0, &all)
}

fn relative(path: &Path, from: &Path) -> String {
    let base = from.parent().unwrap_or(Path::new("."));
    path.strip_prefix(base).unwrap_or(path).display().to_string()
}

#[allow(clippy::too_many_arguments)]
fn write_results(
    plan: &Plan,
    config: &Config,
    algorithms: &[Algorithm],
    scripted: &EvalTable,
    behaviours: &[(String, Behaviour)],
    curves_png: &Path,
    episode_pngs: &[(&str, PathBuf)],
    tv_png: &Path,
) -> anyhow::Result<String> {
    let mut out = String::new();
    let seeds: Vec<String> = plan.seeds.iter().map(u64::to_string).collect();
    writeln!(out, "# Results: MADDPG and DDPG bodyguards against the scripted baselines\n")?;
    writeln!(
        out,
        "Scenario `{}` ({} bodyguards, {} bystanders, {} stores, {}-step episodes); {} training episodes per run; \
         training seeds {}; every policy evaluated on the same {} episodes (evaluation seed {}).\n",
        plan.config_path.display(),
        config.scenario.bodyguards,
        config.scenario.bystanders,
        config.scenario.stores.len(),
        config.scenario.episode_steps,
        plan.episodes.unwrap_or(config.run.episodes),
        seeds.join(", "),
        plan.eval_episodes,
        plan.eval_seed
    )?;
    writeln!(out, "Regenerate everything on this page with:\n\n```sh\n{}\n```\n", plan.command)?;
    writeln!(out, "## Table\n")?;
    writeln!(
        out,
        "Per episode, mean ± 95% CI; a trained algorithm's row pools its seeds' evaluation episodes.\n"
    )?;
    writeln!(out, "| policy | residual threat | total threat | ring violations | goal reached | return |")?;
    writeln!(out, "| --- | --- | --- | --- | --- | --- |")?;
    let cell = |m: &actor::eval::MetricSummary| format!("{:.3} ± {:.3}", m.mean, m.ci95);
    let mut rows: Vec<(String, EvalSummary)> =
        algorithms.iter().map(|a| (a.name.to_string(), pooled(a))).collect();
    rows.extend(scripted.policies.iter().map(|(n, s)| (n.clone(), s.clone())));
    for (name, s) in &rows {
        writeln!(
            out,
            "| {name} | {} | {} | {} | {} | {} |",
            cell(&s.residual_threat),
            cell(&s.total_threat),
            cell(&s.ring_violations),
            cell(&s.goal_reached),
            cell(&s.return_)
        )?;
    }
    writeln!(
        out,
        "\nPer seed (mean residual threat over the evaluation episodes; training time in-process):\n"
    )?;
    writeln!(out, "| algorithm | seed | residual threat | ring violations | training time |")?;
    writeln!(out, "| --- | --- | --- | --- | --- |")?;
    for a in algorithms {
        for r in &a.runs {
            let s = EvalSummary::of(a.name, 0, &r.episodes);
            writeln!(
                out,
                "| {} | {} | {} | {} | {:.0} s |",
                a.name,
                r.seed,
                cell(&s.residual_threat),
                cell(&s.ring_violations),
                r.seconds
            )?;
        }
    }
    let best = scripted
        .policies
        .iter()
        .min_by(|a, b| a.1.residual_threat.mean.total_cmp(&b.1.residual_threat.mean))
        .map(|(n, s)| (n.clone(), s.residual_threat.mean))
        .expect("baselines");
    let maddpg = pooled(&algorithms[0]).residual_threat.mean;
    let ddpg = pooled(&algorithms[1]).residual_threat.mean;
    writeln!(out, "\n## Against the targets\n")?;
    writeln!(
        out,
        "- Best scripted baseline on residual threat: `{}` at {:.3}. MADDPG: {:.3}, {:+.1}% relative to it (the goal is −30%).",
        best.0,
        best.1,
        maddpg,
        100.0 * (maddpg / best.1 - 1.0)
    )?;
    writeln!(
        out,
        "- MADDPG against DDPG: {maddpg:.3} vs {ddpg:.3} ({:+.1}%).\n",
        100.0 * (maddpg / ddpg - 1.0)
    )?;
    writeln!(out, "## Training curves\n\n![training curves]({})\n", relative(curves_png, &plan.results))?;
    writeln!(out, "## Episodes\n")?;
    for (name, png) in episode_pngs {
        writeln!(
            out,
            "{name} (seed {} run, evaluation episode 0):\n\n![{name} episode]({})\n",
            plan.seeds[0],
            relative(png, &plan.results)
        )?;
    }
    writeln!(
        out,
        "threat-vector, the same episode:\n\n![threat-vector episode]({})\n",
        relative(tv_png, &plan.results)
    )?;
    writeln!(out, "## Behaviour\n")?;
    writeln!(
        out,
        "Measured on the evaluation episodes. *Angle to threat*: on steps where a bystander is within the safe distance, the angle \
         seen from the VIP between the nearest bystander and the bodyguard closest to it in angle (evenly spread bodyguards that \
         ignore the crowd average 30°). *Blocked*: how often that bystander's sight line is cut.\n"
    )?;
    writeln!(out, "| policy | angle to threat | threat blocked | bodyguard distance from VIP |")?;
    writeln!(out, "| --- | --- | --- | --- |")?;
    for (name, b) in behaviours {
        writeln!(
            out,
            "| {name} | {:.1}° | {:.1}% | {:.3} |",
            b.angle_to_threat_deg,
            100.0 * b.threat_blocked,
            b.guard_distance
        )?;
    }
    // What was found while getting here is written by hand, kept beside the pictures, and
    // included so that regenerating the page keeps it.
    let notes = plan.results.parent().unwrap_or(Path::new(".")).join("results").join("notes.md");
    if let Ok(text) = std::fs::read_to_string(&notes) {
        writeln!(out, "\n{}", text.trim_end())?;
    }
    Ok(out)
}
