//! `learner report`: what a finished run is worth, as files in its directory: `eval.json` and
//! `eval.md` (the trained team against every scripted baseline on the same fixed episodes),
//! `curves.png` (training curves with the baselines as horizontal lines) and `episode.gif` /
//! `episode.png` (the trained team in one seeded episode).

use crate::run_log::{self, LogRow};
use crate::trainer::RunDir;
use actor::eval::{evaluate, EvalSummary, MetricSummary};
use actor::policy::PolicySpec;
use actor::render::{self, RenderOptions};
use actor::trace;
use anyhow::Context as _;
use plotters::prelude::*;
use proto::config::Config;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// `eval.json`: `{"policies": {name: summary}}`, each summary as `actor eval --json` prints it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalTable {
    pub policies: BTreeMap<String, EvalSummary>,
}

/// What the trained team is called in tables: `maddpg`, or `ddpg` for a local-critic run.
pub fn algorithm_name(config: &Config) -> String {
    match config.maddpg.get("critic").and_then(|v| v.as_str()) {
        Some("local") => "ddpg".into(),
        _ => "maddpg".into(),
    }
}

/// The scripted baselines every table compares against, by name.
pub fn baselines() -> [(&'static str, PolicySpec); 5] {
    [
        ("none", PolicySpec::None),
        ("random", PolicySpec::Random),
        ("circle", PolicySpec::Circle),
        ("threat-vector", PolicySpec::ThreatVector),
        ("shield", PolicySpec::Shield),
    ]
}

/// The planners: `shield` improved by trying alternatives in copies of the world, knowing the
/// bystanders' errands or guessing them. Not baselines (they play the simulator), but the
/// measure of how much one step's decisions are still worth on `shield`
/// (docs/results/notes.md, hypothesis 21).
pub fn planners() -> [(&'static str, PolicySpec); 2] {
    use actor::policy::planner::Planner;
    [
        ("planner", PolicySpec::Planner(Planner::default())),
        ("planner-guess", PolicySpec::Planner(Planner { guess_errands: true, ..Planner::default() })),
    ]
}

/// Scores `policy` and every baseline on episodes `0..episodes` of `seed`.
pub fn evaluate_all(
    config: &Config,
    name: &str,
    policy: &Path,
    episodes: u64,
    seed: u64,
) -> anyhow::Result<EvalTable> {
    let mut table = EvalTable::default();
    let trained = evaluate(config, &PolicySpec::Weights(policy.to_path_buf()), episodes, seed, true)?;
    table.policies.insert(name.to_string(), EvalSummary { policy: name.to_string(), ..trained });
    for (name, spec) in baselines() {
        table.policies.insert(name.to_string(), evaluate(config, &spec, episodes, seed, true)?);
    }
    Ok(table)
}

fn cell(m: &MetricSummary) -> String {
    format!("{:.3} ± {:.3}", m.mean, m.ci95)
}

/// The table as Markdown, trained policies first.
pub fn markdown(table: &EvalTable, episodes: u64, seed: u64) -> String {
    let mut out = format!(
        "Per episode, mean ± 95% CI over {episodes} evaluation episodes (seed {seed}; every policy plays the same episodes).\n\n\
         | policy | residual threat | total threat | return | ring violations | contacts | goal reached |\n\
         | --- | --- | --- | --- | --- | --- | --- |\n"
    );
    let scripted: Vec<&str> = baselines().iter().map(|b| b.0).collect();
    let mut names: Vec<&String> = table.policies.keys().collect();
    names.sort_by_key(|n| (scripted.contains(&n.as_str()), scripted.iter().position(|s| s == n)));
    for name in names {
        let s = &table.policies[name];
        out += &format!(
            "| {name} | {} | {} | {} | {} | {} | {} |\n",
            cell(&s.residual_threat),
            cell(&s.total_threat),
            cell(&s.return_),
            cell(&s.ring_violations),
            cell(&s.contacts),
            cell(&s.goal_reached)
        );
    }
    out
}

/// One training curve: episodes against a metric, per run.
pub struct Curve<'a> {
    pub label: String,
    pub rows: &'a [LogRow],
    pub colour: RGBColor,
}

/// Draws return and cumulative residual threat against episodes, one line per curve, with the
/// baselines' evaluated means as horizontal lines.
pub fn draw_curves(curves: &[Curve], baselines: &EvalTable, out: &Path) -> anyhow::Result<()> {
    render::register_font();
    let (w, h) = (1000u32, 800u32);
    let mut buffer = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        let fail = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("drawing failed: {e:?}");
        root.fill(&WHITE).map_err(fail)?;
        let panels = root.split_evenly((2, 1));
        type Pick = fn(&LogRow) -> f64;
        type Baseline = fn(&EvalSummary) -> f64;
        let metrics: [(&str, Pick, Baseline); 2] = [
            ("episode return (mean over bodyguards)", |r| r.return_mean, |s| s.return_.mean),
            ("cumulative residual threat per episode", |r| r.residual_threat, |s| s.residual_threat.mean),
        ];
        let max_episodes =
            curves.iter().flat_map(|c| c.rows.iter().map(|r| r.episodes)).max().unwrap_or(1) as f64;
        for (panel, (title, pick, baseline)) in panels.iter().zip(metrics) {
            let mut values: Vec<f64> = curves.iter().flat_map(|c| c.rows.iter().map(pick)).collect();
            values.extend(baselines.policies.values().map(baseline));
            let (lo, hi) =
                values.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
            let pad = ((hi - lo) * 0.08).max(1e-3);
            let mut chart = ChartBuilder::on(panel)
                .caption(title, ("sans-serif", 20))
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(60)
                .build_cartesian_2d(0.0..max_episodes, (lo - pad)..(hi + pad))
                .map_err(fail)?;
            chart
                .configure_mesh()
                .x_desc("episodes")
                .light_line_style(WHITE.mix(0.0))
                .draw()
                .map_err(fail)?;
            for (name, summary) in &baselines.policies {
                let y = baseline(summary);
                let colour = baseline_colour(name);
                chart
                    .draw_series(LineSeries::new([(0.0, y), (max_episodes, y)], colour.stroke_width(1)))
                    .map_err(fail)?
                    .label(format!("{name} (evaluated)"))
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour));
            }
            for curve in curves {
                let colour = curve.colour;
                let points = smoothed(curve.rows, pick);
                chart
                    .draw_series(LineSeries::new(points, colour.stroke_width(2)))
                    .map_err(fail)?
                    .label(curve.label.clone())
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK.mix(0.3))
                .position(SeriesLabelPosition::LowerRight)
                .draw()
                .map_err(fail)?;
        }
        root.present().map_err(fail)?;
    }
    image::save_buffer(out, &buffer, w, h, image::ColorType::Rgb8)
        .with_context(|| format!("cannot write {}", out.display()))
}

/// Rows of a log are means of a few hundred episodes, still noisy for threat (a single
/// contact is worth a whole episode of distant bystanders): plot the mean of `SMOOTH` rows.
const SMOOTH: usize = 5;

fn smoothed(rows: &[LogRow], pick: fn(&LogRow) -> f64) -> Vec<(f64, f64)> {
    (0..rows.len())
        .map(|i| {
            let window = &rows[i.saturating_sub(SMOOTH - 1)..=i];
            (rows[i].episodes as f64, window.iter().map(pick).sum::<f64>() / window.len() as f64)
        })
        .collect()
}

/// Each baseline keeps its colour in every picture.
fn baseline_colour(name: &str) -> RGBAColor {
    match name {
        "none" => RGBColor(127, 127, 127),
        "random" => RGBColor(148, 103, 189),
        "circle" => RGBColor(255, 127, 14),
        _ => RGBColor(44, 160, 44),
    }
    .mix(0.9)
}

/// Traces episode 0 of `seed` under `policy` and renders it to `out` (by extension).
pub fn render_episode(config: &Config, policy: &PolicySpec, seed: u64, out: &Path) -> anyhow::Result<()> {
    let (mut header, steps) = trace::record(config, policy, seed)?;
    if let PolicySpec::Weights(_) = policy {
        header.policy = algorithm_name(config);
    }
    render::render(&header, &steps, out, &RenderOptions::default())
}

fn config_log_every(config: &Config) -> u64 {
    crate::settings::LearnerSettings::from_config(config).map_or(100, |s| s.log_every_episodes)
}

/// Everything `learner report` writes for a finished run; returns the files written.
pub fn report(run_dir: &Path, episodes: u64, seed: u64) -> anyhow::Result<Vec<PathBuf>> {
    let dir = RunDir(run_dir.to_path_buf());
    let config = actor::cli::load_config(&dir.config())?;
    let name = algorithm_name(&config);
    anyhow::ensure!(dir.policy().is_file(), "{} has no policy.bin: train it first", run_dir.display());
    let table = evaluate_all(&config, &name, &dir.policy(), episodes, seed)?;
    let json = run_dir.join("eval.json");
    std::fs::write(&json, serde_json::to_string_pretty(&table)?)?;
    let md = run_dir.join("eval.md");
    std::fs::write(
        &md,
        format!("# Evaluation of {}\n\n{}", run_dir.display(), markdown(&table, episodes, seed)),
    )?;
    let rows = run_log::read(&dir.metrics())?;
    let mut scripted = table.clone();
    scripted.policies.remove(&name);
    let curves = run_dir.join("curves.png");
    let label = format!("{name} (training, mean of {} episodes)", SMOOTH as u64 * config_log_every(&config));
    draw_curves(&[Curve { label, rows: &rows, colour: RGBColor(31, 119, 180) }], &scripted, &curves)?;
    let gif = run_dir.join("episode.gif");
    let png = run_dir.join("episode.png");
    let trained = PolicySpec::Weights(dir.policy());
    render_episode(&config, &trained, seed, &gif)?;
    render_episode(&config, &trained, seed, &png)?;
    Ok(vec![json, md, curves, gif, png])
}
