//! `docs/RESULTS.md` and its pictures, from a finished experiment.

use super::{closing_in_seed, mean_log, Arm, Plan, Role, Scripted};
use crate::report::{self, Curve, EvalTable};
use crate::run_log::LogRow;
use actor::eval::{EvalSummary, MetricSummary};
use actor::policy::PolicySpec;
use actor::world::EpisodeStats;
use plotters::style::RGBColor;
use proto::config::Config;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub(crate) struct Figures {
    curves: PathBuf,
    /// The seed whose episode 0 the pictures show.
    episode_seed: u64,
    episodes: Vec<(String, PathBuf)>,
}

pub(crate) fn draw(
    plan: &Plan,
    base: &Config,
    arms: &[Arm],
    scripted: &Scripted,
    pictures: &Path,
) -> anyhow::Result<Figures> {
    let curves = pictures.join("curves.png");
    let logs: Vec<(String, Vec<LogRow>, RGBColor)> = arms
        .iter()
        .filter(|a| a.role != Role::Ablation)
        .map(|a| {
            (format!("{} (training, mean of {} seeds)", a.name, a.runs.len()), mean_log(&a.runs), a.colour)
        })
        .collect();
    let refs: Vec<Curve> = logs
        .iter()
        .map(|(label, rows, colour)| Curve { label: label.clone(), rows, colour: *colour })
        .collect();
    report::draw_curves(&refs, &baseline_table(scripted), &curves)?;

    let episode_seed = closing_in_seed(base, plan.eval_seed)?;
    let mut episodes = Vec::new();
    for a in arms.iter().filter(|a| a.role != Role::Ablation) {
        let png = pictures.join(format!("{}-episode.png", a.name));
        let policy = PolicySpec::Weights(a.runs[0].dir.join("policy.bin"));
        report::render_episode(&a.config, &policy, episode_seed, &png)?;
        episodes.push((format!("{} (seed {} run)", a.name, a.runs[0].seed), png));
    }
    for (name, spec) in crate::report::baselines() {
        if matches!(spec, PolicySpec::None | PolicySpec::Random) {
            continue;
        }
        let png = pictures.join(format!("{name}-episode.png"));
        report::render_episode(base, &spec, episode_seed, &png)?;
        episodes.push((name.to_string(), png));
    }
    Ok(Figures { curves, episode_seed, episodes })
}

fn baseline_table(scripted: &Scripted) -> EvalTable {
    let mut table = EvalTable::default();
    for (name, summary, _) in &scripted.table {
        table.policies.insert(name.clone(), summary.clone());
    }
    table
}

fn cell(m: &MetricSummary) -> String {
    format!("{:.3} ± {:.3}", m.mean, m.ci95)
}

fn signed_cell(m: &MetricSummary) -> String {
    format!("{:+.3} ± {:.3}", m.mean, m.ci95)
}

/// Per-episode differences `f(a) − f(b)` over paired episodes: each seed's run of arm `a`
/// against the same seed's run of `b` (or, for a scripted `b`, its one set of episodes),
/// averaged over the seeds episode by episode. The seeds play the same episodes, whose
/// differences go together, so the interval counts each episode once, not once per seed.
fn paired(a: &Arm, b: &[&[EpisodeStats]], f: fn(&EpisodeStats) -> f64) -> MetricSummary {
    paired_runs(a.runs.iter().enumerate().map(|(s, run)| (&run.episodes[..], b[s.min(b.len() - 1)])), f)
}

/// `paired` for runs given as (ours, theirs) lists of the same episodes, one pair per seed.
pub(crate) fn paired_runs<'e>(
    pairs: impl Iterator<Item = (&'e [EpisodeStats], &'e [EpisodeStats])>,
    f: fn(&EpisodeStats) -> f64,
) -> MetricSummary {
    let runs: Vec<Vec<f64>> =
        pairs.map(|(ours, theirs)| ours.iter().zip(theirs).map(|(x, y)| f(x) - f(y)).collect()).collect();
    MetricSummary::of(&episode_means(&runs))
}

/// The mean over runs of each episode's figure (runs of equal length: the same episodes).
fn episode_means(runs: &[Vec<f64>]) -> Vec<f64> {
    let episodes = runs.iter().map(Vec::len).min().unwrap_or(0);
    (0..episodes).map(|e| runs.iter().map(|r| r[e]).sum::<f64>() / runs.len() as f64).collect()
}

/// One figure per training seed: `f`'s mean over that seed's evaluation episodes.
fn seed_means(arm: &Arm, f: fn(&EpisodeStats) -> f64) -> Vec<f64> {
    arm.runs.iter().map(|r| r.episodes.iter().map(f).sum::<f64>() / r.episodes.len() as f64).collect()
}

/// `f` over training seeds: the mean of the seeds' means, with the t-interval between them.
/// Pooled episodes hold each trained team fixed; this is the spread a user training a new
/// seed meets.
fn over_seeds(arm: &Arm, f: fn(&EpisodeStats) -> f64) -> MetricSummary {
    MetricSummary::of_few(&seed_means(arm, f))
}

/// Arm `m`'s residual threat against `d`'s over training seeds, as the targets table shows it,
/// and whether their t-intervals are apart with `m` below.
fn over_seeds_against(m: &Arm, d: &Arm) -> (String, bool) {
    let (ms, ds) = (over_seeds(m, residual), over_seeds(d, residual));
    let by_seed: Vec<f64> =
        seed_means(m, residual).iter().zip(seed_means(d, residual)).map(|(m, d)| m - d).collect();
    let shown = format!(
        "{} vs {} over {} seeds (paired by seed {}; lower on {} of {})",
        cell(&ms),
        cell(&ds),
        by_seed.len(),
        signed_cell(&MetricSummary::of_few(&by_seed)),
        by_seed.iter().filter(|d| **d < 0.0).count(),
        by_seed.len(),
    );
    (shown, ms.mean + ms.ci95 < ds.mean - ds.ci95)
}

fn runs_of(arm: &Arm) -> Vec<&[EpisodeStats]> {
    arm.runs.iter().map(|r| r.episodes.as_slice()).collect()
}

pub(crate) fn residual(e: &EpisodeStats) -> f64 {
    e.residual_threat
}

pub(crate) fn episode_return(e: &EpisodeStats) -> f64 {
    e.return_mean
}

fn check(ok: bool) -> &'static str {
    if ok {
        "**yes**"
    } else {
        "no"
    }
}

pub(crate) fn write(
    plan: &Plan,
    config: &Config,
    arms: &[Arm],
    scripted: &Scripted,
    figures: &Figures,
) -> anyhow::Result<String> {
    let mut out = String::new();
    let seeds: Vec<String> = plan.seeds.iter().map(u64::to_string).collect();
    writeln!(out, "# Results: MADDPG and DDPG bodyguards against the scripted baselines\n")?;
    writeln!(
        out,
        "Scenario `{}` ({} bodyguards, {} bystanders, {} stores, {}-step episodes); training seeds {}; every policy \
         evaluated on the same {} episodes (evaluation seed {}). Every figure is under the paper's reward \
         (`[scenario.reward]`: threat weight {}, ring {}–{}, speaking penalty {}), whatever reward an arm trained on.\n",
        plan.config_path.display(),
        config.scenario.bodyguards,
        config.scenario.bystanders,
        config.scenario.stores.len(),
        config.scenario.episode_steps,
        seeds.join(", "),
        plan.eval_episodes,
        plan.eval_seed,
        config.scenario.reward.threat_weight,
        config.scenario.reward.ring_min,
        config.scenario.reward.ring_max,
        config.scenario.reward.speak_penalty,
    )?;
    writeln!(out, "Regenerate everything on this page with:\n\n```sh\n{}\n```\n", plan.command)?;

    let scripted_of = |name: &str| scripted.table.iter().find(|(n, _, _)| n == name);
    let maddpg = &arms[0];
    let ddpg = &arms[1];
    writeln!(out, "## Against the targets\n")?;
    writeln!(out, "| target | measured | reached |")?;
    writeln!(out, "| --- | --- | --- |")?;
    let m = maddpg.pooled();
    if let Some((_, circle, circle_eps)) = scripted_of("circle") {
        let gain = paired(maddpg, &[circle_eps], episode_return);
        writeln!(
            out,
            "| MADDPG's return beats circle's by ≥ 0.25 | {:+.3} ± {:.3} per episode (paired) | {} |",
            gain.mean,
            gain.ci95,
            check(gain.mean >= 0.25)
        )?;
        let cut = 1.0 - m.residual_threat.mean / circle.residual_threat.mean;
        writeln!(
            out,
            "| MADDPG's residual threat ≥ 25% below circle's | {:.3} vs {:.3}: {:.1}% below | {} |",
            m.residual_threat.mean,
            circle.residual_threat.mean,
            100.0 * cut,
            check(cut >= 0.25)
        )?;
    }
    writeln!(
        out,
        "| ring violations ≤ 1 per episode | {} | {} |",
        cell(&m.ring_violations),
        check(m.ring_violations.mean <= 1.0)
    )?;
    let d = ddpg.pooled();
    let separate =
        m.residual_threat.mean + m.residual_threat.ci95 < d.residual_threat.mean - d.residual_threat.ci95;
    let versus = paired(maddpg, &runs_of(ddpg), residual);
    writeln!(
        out,
        "| MADDPG's residual threat below DDPG's, 95% intervals apart | {} vs {} (paired difference {:+.3} ± {:.3}) | {} |",
        cell(&m.residual_threat),
        cell(&d.residual_threat),
        versus.mean,
        versus.ci95,
        check(separate)
    )?;
    let (measured, apart) = over_seeds_against(maddpg, ddpg);
    writeln!(out, "| the same over training seeds, t-intervals apart | {measured} | {} |", check(apart))?;
    let arm = |name: &str| arms.iter().find(|a| a.name == name);
    for (global, local, setting) in [
        ("maddpg-reference", "ddpg-reference", "the paper's own setting: the reference MADDPG's"),
        ("maddpg-authors", "ddpg-authors", "the authors' weighting: MADDPG's"),
    ] {
        if let (Some(m), Some(d)) = (arm(global), arm(local)) {
            writeln!(
                out,
                "| not a target, {setting} residual threat below DDPG's, over training seeds | {} | — |",
                over_seeds_against(m, d).0
            )?;
        }
    }
    if let Some(b) = &maddpg.behaviour {
        writeln!(
            out,
            "| turns toward the threat: angle ≤ 25° | {:.1}° | {} |",
            b.angle_to_threat_deg,
            check(b.angle_to_threat_deg <= 25.0)
        )?;
        writeln!(
            out,
            "| blocks the threat on ≥ 25% of threatened steps | {:.1}% | {} |",
            100.0 * b.threat_blocked,
            check(b.threat_blocked >= 0.25)
        )?;
    }
    let best_scripted_return = scripted
        .table
        .iter()
        .max_by(|a, b| a.1.return_.mean.total_cmp(&b.1.return_.mean))
        .expect("baselines");
    let gain = paired(maddpg, &[&best_scripted_return.2], episode_return);
    writeln!(
        out,
        "| goal: MADDPG's return beats the best hand-written team's (`{}`) | {:+.3} ± {:.3} (paired) | {} |",
        best_scripted_return.0,
        gain.mean,
        gain.ci95,
        check(gain.mean - gain.ci95 > 0.0)
    )?;
    if let Some(goal) = &scripted.goal {
        writeln!(
            out,
            "| goal, on {} more episodes (seed {}; each episode's difference averaged over the training seeds): MADDPG's return beats `{}`'s | {:+.3} ± {:.3} (paired; residual threat {:+.3} ± {:.3}) | {} |",
            goal.episodes,
            goal.seed,
            goal.against,
            goal.return_gain.mean,
            goal.return_gain.ci95,
            goal.residual_gain.mean,
            goal.residual_gain.ci95,
            check(goal.return_gain.mean - goal.return_gain.ci95 > 0.0)
        )?;
    }
    if let Some((_, _, tv_eps)) = scripted_of("threat-vector") {
        let diff = paired(maddpg, &[tv_eps], residual);
        writeln!(
            out,
            "| goal: MADDPG's residual threat below threat-vector's | {:+.3} ± {:.3} (paired) | {} |",
            diff.mean,
            diff.ci95,
            check(diff.mean + diff.ci95 < 0.0)
        )?;
    }
    if let Some((_, _, shield_eps)) = scripted_of("shield") {
        for (name, _, planned) in &scripted.planners {
            let gain: Vec<f64> =
                planned.iter().zip(shield_eps).map(|(p, s)| p.return_mean - s.return_mean).collect();
            let gain = MetricSummary::of(&gain);
            writeln!(
                out,
                "| not a target, the room above `shield`: `{name}`'s return minus `shield`'s (see the table) | {:+.3} ± {:.3} (paired) | — |",
                gain.mean, gain.ci95
            )?;
        }
    }

    writeln!(out, "\n## Table\n")?;
    writeln!(out, "Per episode, mean ± 95% CI; a trained arm's row pools its seeds' evaluation episodes.\n")?;
    writeln!(
        out,
        "| policy | residual threat | total threat | ring violations | contacts | goal reached | return |"
    )?;
    writeln!(out, "| --- | --- | --- | --- | --- | --- | --- |")?;
    let mut rows: Vec<(String, EvalSummary)> =
        arms.iter().filter(|a| a.role != Role::Ablation).map(|a| (a.name.clone(), a.pooled())).collect();
    rows.extend(scripted.table.iter().map(|(n, s, _)| (n.clone(), s.clone())));
    rows.extend(scripted.planners.iter().map(|(n, s, _)| (format!("{n} (a measure: see below)"), s.clone())));
    for (name, s) in &rows {
        writeln!(
            out,
            "| {name} | {} | {} | {} | {} | {} | {} |",
            cell(&s.residual_threat),
            cell(&s.total_threat),
            cell(&s.ring_violations),
            cell(&s.contacts),
            cell(&s.goal_reached),
            cell(&s.return_)
        )?;
    }
    writeln!(out, "\nWhat each trained arm is:\n")?;
    for a in arms.iter().filter(|a| a.role != Role::Ablation) {
        writeln!(out, "- `{}`: {}.", a.name, a.what)?;
    }
    writeln!(
        out,
        "\nThe planners are `shield` with every step's movements chosen by playing alternatives in copies of the \
         world for {} steps (`actor/src/policy/planner.rs`). `planner` knows each bystander's errand, which the \
         observation does not show; `planner-guess` guesses it from the bystander's motion, and plans with the \
         crowd's steering as the scenario defines it. Both play the simulator, so no target compares with them: they \
         measure how much one step's decisions are still worth on `shield`, the room a learned team has \
         (docs/results/notes.md, hypothesis 21).",
        actor::policy::planner::Planner::default().horizon
    )?;

    writeln!(out, "\nPer seed (evaluation episodes; training time in-process on this machine):\n")?;
    writeln!(out, "| arm | seed | residual threat | return | ring violations | training time |")?;
    writeln!(out, "| --- | --- | --- | --- | --- | --- |")?;
    for a in arms {
        for r in &a.runs {
            let s = EvalSummary::of(&a.name, 0, &r.episodes);
            writeln!(
                out,
                "| {} | {} | {} | {} | {} | {:.0} s |",
                a.name,
                r.seed,
                cell(&s.residual_threat),
                cell(&s.return_),
                cell(&s.ring_violations),
                r.seconds
            )?;
        }
    }

    writeln!(
        out,
        "\nBetween trainings: the mean of each seed's figure, ± the 95% Student-t interval over seeds (what a new seed \
         varies by; the tables above hold each trained team fixed):\n"
    )?;
    writeln!(out, "| arm | seeds | residual threat | return |")?;
    writeln!(out, "| --- | --- | --- | --- |")?;
    for a in arms.iter().filter(|a| a.role != Role::Ablation) {
        writeln!(
            out,
            "| {} | {} | {} | {} |",
            a.name,
            a.runs.len(),
            cell(&over_seeds(a, residual)),
            cell(&over_seeds(a, episode_return))
        )?;
    }

    let ablations: Vec<&Arm> = arms.iter().filter(|a| a.role != Role::Best || a.name == "maddpg").collect();
    writeln!(out, "\n## Ablations\n")?;
    writeln!(
        out,
        "Each row is `maddpg` with one lever changed (turned off, or added), on the same training seeds; Δ is the row minus `maddpg`, \
         per evaluation episode paired by seed and episode (mean ± 95% CI): a lever earns its place when turning it off \
         raises the residual threat or lowers the return.\n"
    )?;
    writeln!(
        out,
        "| arm | what changes | residual threat | Δ residual threat | return | Δ return | ring violations |"
    )?;
    writeln!(out, "| --- | --- | --- | --- | --- | --- | --- |")?;
    for a in ablations {
        let s = a.pooled();
        let (dr, dg) = if a.name == "maddpg" {
            ("—".to_string(), "—".to_string())
        } else {
            let runs = runs_of(maddpg);
            let delta = |f: fn(&EpisodeStats) -> f64| signed_cell(&paired(a, &runs, f));
            (delta(residual), delta(episode_return))
        };
        writeln!(
            out,
            "| {} | {} | {} | {dr} | {} | {dg} | {} |",
            a.name,
            if a.name == "maddpg" { "all levers on" } else { &a.what },
            cell(&s.residual_threat),
            cell(&s.return_),
            cell(&s.ring_violations)
        )?;
    }

    writeln!(out, "\n## Behaviour\n")?;
    writeln!(
        out,
        "Measured on the evaluation episodes (trained arms: mean over seeds). *Angle to threat*: on steps where a bystander \
         is within the safe distance, the angle seen from the VIP between the nearest bystander and the bodyguard closest \
         to it in angle (evenly spread bodyguards that ignore the crowd average 30°). *Blocked*: how often that \
         bystander's sight line is cut.\n"
    )?;
    writeln!(out, "| policy | angle to threat | threat blocked | bodyguard distance from VIP |")?;
    writeln!(out, "| --- | --- | --- | --- |")?;
    let behaviours = arms
        .iter()
        .filter_map(|a| a.behaviour.map(|b| (a.name.clone(), b)))
        .chain(scripted.behaviours.iter().cloned());
    for (name, b) in behaviours {
        writeln!(
            out,
            "| {name} | {:.1}° | {:.1}% | {:.3} |",
            b.angle_to_threat_deg,
            100.0 * b.threat_blocked,
            b.guard_distance
        )?;
    }

    writeln!(out, "\n## The critic against Monte-Carlo returns\n")?;
    writeln!(
        out,
        "`learner critic-check` on each arm's first seed: 200 held-out episodes (seed {}) played with the trained policy \
         and its training exploration, each run past T so that every scored step's discounted return is complete; Q of \
         the step's state and actions against that return, per reward term, in the reward the arm trained on. \
         *Explained*: `1 − MSE/Var(G)`. A one-output critic's threat figure is `Q − G_own` against `G_threat`.\n",
        plan.eval_seed + 1
    )?;
    writeln!(out, "| arm | term | Q mean | G mean | G std | RMSE | explained |")?;
    writeln!(out, "| --- | --- | --- | --- | --- | --- | --- |")?;
    for a in arms {
        if let Some(c) = &a.critic {
            for f in &c.fits {
                writeln!(
                    out,
                    "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.1}% |",
                    a.name,
                    f.term,
                    f.q_mean,
                    f.return_mean,
                    f.return_std,
                    f.rmse,
                    100.0 * f.explained
                )?;
            }
        }
    }

    writeln!(
        out,
        "\nThe same critics asked about other teams' actions in the trained policy's states (one step of that team, then \
         the trained policy): mean Q, and how often the critic values them above the trained policy's own action.\n"
    )?;
    writeln!(out, "| arm | actions | Q mean | above the trained action |")?;
    writeln!(out, "| --- | --- | --- | --- |")?;
    for a in arms {
        if let Some(c) = &a.critic {
            for v in &c.actions {
                writeln!(
                    out,
                    "| {} | {} | {:.3} | {:.1}% |",
                    a.name,
                    v.policy,
                    v.q_mean,
                    100.0 * v.above_own
                )?;
            }
        }
    }
    writeln!(out, "\n## The critic's slope against the world's\n")?;
    writeln!(
        out,
        "What the policy gradient takes from a critic is its slope in the bodyguard's own action. `learner critic-slope` \
         on each arm's first seed: at every step of held-out episodes (seed {}) one bodyguard's movement is pushed by \
         ±0.1 in copies of the worlds, each copy played to the end; the world's central difference of that bodyguard's \
         return (as the arm trained on it) against the critic's. *Cosine*: between the two 2-d slopes, per state (1: the \
         critic points the best way; 0: nowhere in particular). *Draws*: the world's slope measured with two draws of \
         the future exploration noise, how much of one measurement is signal. *Another future*: the same slope measured \
         in a copy reseeded into another future of the crowd (its later errands), how much of it the present state \
         decides.\n",
        plan.eval_seed + 1
    )?;
    writeln!(
        out,
        "| arm | states | correlation | cosine | own term: cosine | draws: correlation, cosine | another future: correlation, cosine | slope std: critic, world |"
    )?;
    writeln!(out, "| --- | --- | --- | --- | --- | --- | --- | --- |")?;
    for a in arms {
        if let Some(s) = &a.slope {
            let term = |name: &str| s.fits.iter().find(|f| f.term == name);
            if let (Some(total), Some(own)) = (term("total"), term("own")) {
                writeln!(
                    out,
                    "| {} | {} | {:.3} | {:.3} ± {:.3} | {:.3} | {:.3}, {:.3} | {:.3}, {:.3} | {:.3}, {:.3} |",
                    a.name,
                    s.states,
                    total.correlation,
                    total.cosine,
                    total.cosine_ci95,
                    own.cosine,
                    s.draw_correlation,
                    s.draw_cosine,
                    s.future_correlation,
                    s.future_cosine,
                    s.critic_std,
                    total.world_std
                )?;
            }
        }
    }
    writeln!(
        out,
        "\n## Training curves\n\n![training curves]({})\n",
        relative(&figures.curves, &plan.results)
    )?;
    writeln!(
        out,
        "## An episode where a bystander closes in\n\nEpisode 0 of seed {} (the first seed from {} on which a bystander \
         reaches the VIP past `circle`), the same world for every team:\n",
        figures.episode_seed, plan.eval_seed
    )?;
    for (name, png) in &figures.episodes {
        writeln!(out, "{name}:\n\n![{name}]({})\n", relative(png, &plan.results))?;
    }
    // What was found while getting here is written by hand, kept beside the pictures, and
    // included so that regenerating the page keeps it.
    let notes = plan.results.parent().unwrap_or(Path::new(".")).join("results").join("notes.md");
    if let Ok(text) = std::fs::read_to_string(&notes) {
        writeln!(out, "\n{}", text.trim_end())?;
    }
    Ok(out)
}

fn relative(path: &Path, from: &Path) -> String {
    let base = from.parent().unwrap_or(Path::new("."));
    path.strip_prefix(base).unwrap_or(path).display().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::Run;

    /// An arm whose seed `s` scores `residuals[s]` on each of its two evaluation episodes.
    fn arm_with(name: &str, residuals: &[f64]) -> Arm {
        let runs = residuals
            .iter()
            .enumerate()
            .map(|(s, &r)| Run {
                seed: s as u64 + 1,
                kept: false,
                dir: PathBuf::new(),
                episodes: vec![EpisodeStats { residual_threat: r, ..EpisodeStats::default() }; 2],
                log: Vec::new(),
                seconds: 0.0,
            })
            .collect();
        Arm {
            name: name.into(),
            role: Role::Reference,
            what: String::new(),
            config: Config::parse("").unwrap(),
            colour: RGBColor(0, 0, 0),
            runs,
            behaviour: None,
            critic: None,
            slope: None,
        }
    }

    #[test]
    fn seeds_are_compared_by_their_means_and_apart_only_when_the_intervals_are() {
        let (low, high) = (arm_with("m", &[1.0, 1.1, 0.9]), arm_with("d", &[2.0, 2.1, 1.9]));
        let (shown, apart) = over_seeds_against(&low, &high);
        assert!(apart, "{shown}");
        assert!(shown.starts_with("1.000 ± 0.248 vs 2.000 ± 0.248 over 3 seeds"), "{shown}");
        assert!(shown.contains("paired by seed -1.000 ± 0.000; lower on 3 of 3"), "{shown}");
        let (_, apart) = over_seeds_against(&low, &arm_with("d", &[1.2, 0.8, 1.3]));
        assert!(!apart);
    }

    /// Three seeds that play the same team are one seed's evidence, not three times it.
    #[test]
    fn paired_differences_count_each_episode_once() {
        let with_episodes = |residuals: &[f64], seeds: usize| {
            let mut arm = arm_with("m", &vec![0.0; seeds]);
            let episodes: Vec<EpisodeStats> = residuals
                .iter()
                .map(|&r| EpisodeStats { residual_threat: r, ..EpisodeStats::default() })
                .collect();
            arm.runs.iter_mut().for_each(|run| run.episodes = episodes.clone());
            arm
        };
        let base = vec![EpisodeStats::default(); 4];
        let team = [0.1, 0.4, 0.2, 0.7];
        let (one, three) = (with_episodes(&team, 1), with_episodes(&team, 3));
        let (one, three) = (paired(&one, &[&base], residual), paired(&three, &[&base], residual));
        assert!((one.mean - three.mean).abs() < 1e-12 && (one.ci95 - three.ci95).abs() < 1e-12);
        assert_eq!(episode_means(&[vec![1.0, 2.0], vec![3.0, 6.0]]), vec![2.0, 4.0]);
    }
}
