//! `learner distil-eval`: does a network that imitates the planner's decisions beat `shield`
//! in closed loop?
//!
//! `learner/analysis/planner_distil.py` fits, from `learner planner-dump`'s states, a classifier
//! over "keep shield's movement" and the planner's candidates (docs/results/notes.md,
//! hypothesis 23), and `actor::policy::distilled` plays it (`distilled:NET@THRESHOLD`). This
//! chooses its threshold on validation episodes and scores it against `shield` (or another
//! chooser, `--against`), paired by episode, on more episodes than `actor eval`'s 1,000 can
//! resolve a gain this small with.

use crate::closed_loop::{paired, validate_then_evaluate, EVAL_EPISODES, EVAL_SEED};
use actor::policy::distilled::Distilled;
use actor::policy::PolicySpec;
use actor::world::EpisodeStats;
use proto::config::Config;
use std::path::Path;

/// Plays the network at each threshold on validation episodes, and the threshold that scores
/// best there on the evaluation's episodes (seed 1000 unless `eval_seed` says otherwise);
/// prints each against `against` (an `actor eval --policy` spec, `shield` on the command
/// line's default), paired by episode: against another chooser, that is the two networks'
/// head-to-head difference with its interval. With `after` (`NET@THRESHOLD`), that chooser's
/// departures come first and the swept network is its fallback (hypothesis 44).
pub fn eval(
    config: &Config,
    net: &Path,
    thresholds: &[f32],
    after: Option<&str>,
    against: &str,
    episodes: Option<u64>,
    eval_seed: Option<u64>,
) -> anyhow::Result<()> {
    anyhow::ensure!(!thresholds.is_empty(), "--threshold: give at least one");
    let baseline = PolicySpec::parse(against).map_err(|e| anyhow::anyhow!("--against {e}"))?;
    anyhow::ensure!(
        thresholds.iter().all(|t| (0.0..1.0).contains(t)),
        "--threshold must be in [0, 1), not {thresholds:?}"
    );
    let episodes = episodes.unwrap_or(EVAL_EPISODES);
    anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
    // Read once, before any episode is played; each play sets its threshold and counts afresh.
    let mut policy = match after {
        Some(first) => match PolicySpec::parse(&format!("distilled:{first}")) {
            Ok(PolicySpec::Distilled { net: first, threshold, fallback: None }) => {
                let swept = (net.to_path_buf(), 0.0);
                Distilled::load_with_fallback(&first, threshold, Some(&swept), &config.scenario)?
            }
            Ok(_) => anyhow::bail!("--after {first}: one network, NET[@THRESHOLD]"),
            Err(e) => anyhow::bail!("--after {e}"),
        },
        None => Distilled::load(net, &config.scenario, 0.0)?,
    };
    let play = |threshold: f32, seed: u64, base: &Vec<EpisodeStats>, what: &str| -> anyhow::Result<f64> {
        match policy.fallback.as_mut() {
            Some(second) => second.threshold = threshold,
            None => policy.threshold = threshold,
        }
        (policy.decisions, policy.departures) = (0, 0);
        let clock = std::time::Instant::now();
        let now = actor::eval::play_built(config, &mut policy, episodes, seed)?;
        println!(
            "{what}, threshold {threshold}: leaves shield on {:.2}% of decisions; {} against {against} ({:.0} episodes/s)",
            100.0 * policy.departure_share(),
            paired(&now, base),
            episodes as f64 / clock.elapsed().as_secs_f64().max(1e-9)
        );
        Ok(now.iter().map(|e| e.return_mean).sum::<f64>() / now.len() as f64)
    };
    let baseline_on =
        |seed| actor::eval::play_built(config, baseline.build(config, 0)?.as_mut(), episodes, seed);
    validate_then_evaluate(thresholds, eval_seed.unwrap_or(EVAL_SEED), baseline_on, play)
}
