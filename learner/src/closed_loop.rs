//! The fixed episodes on which the analysis commands (`slope-follow`, `episode-search`,
//! `distil-eval`, `critic-choose`) score a team in closed loop, and how they print it: paired
//! by episode against a baseline, and with a setting chosen on validation episodes before it
//! is scored on the evaluation's.

use actor::eval::{EvalSummary, PairedDifference};
use actor::world::EpisodeStats;

/// The evaluation's episodes: seed 1000, as `actor eval` and the results page use them.
pub(crate) const EVAL_SEED: u64 = 1000;
pub(crate) const EVAL_EPISODES: u64 = 1000;

/// Episodes a choice is made on: neither the evaluation's nor any training's.
pub(crate) const VALIDATION_SEED: u64 = 77_000;

/// Each figure now, and its paired difference from `base` with its 95% interval
/// (`actor eval --against`'s differences, on one line).
pub(crate) fn paired(now: &[EpisodeStats], base: &[EpisodeStats]) -> String {
    let (mean, d) = (EvalSummary::of("now", 0, now), PairedDifference::of("base", now, base));
    [
        ("return", mean.return_, d.return_),
        ("residual threat", mean.residual_threat, d.residual_threat),
        ("ring violations", mean.ring_violations, d.ring_violations),
    ]
    .map(|(name, mean, d)| format!("{name} {:.3} ({:+.4} ± {:.4})", mean.mean, d.mean, d.ci95))
    .join(", ")
}

/// Plays each of `settings` on validation episodes (seed 77,000) against `baseline`'s play of
/// them, and the setting with the best mean return there on `eval_seed`'s episodes: `play`
/// prints and returns the mean return of one setting on one seed's episodes, given the
/// baseline of that seed and a label of which episodes they are.
pub(crate) fn validate_then_evaluate<B>(
    settings: &[f32],
    eval_seed: u64,
    baseline: impl Fn(u64) -> anyhow::Result<B>,
    mut play: impl FnMut(f32, u64, &B, &str) -> anyhow::Result<f64>,
) -> anyhow::Result<()> {
    let validation = baseline(VALIDATION_SEED)?;
    let mut best = (f64::NEG_INFINITY, settings[0]);
    for &setting in settings {
        let score = play(setting, VALIDATION_SEED, &validation, "validation (seed 77,000)")?;
        if score > best.0 {
            best = (score, setting);
        }
    }
    play(best.1, eval_seed, &baseline(eval_seed)?, &format!("evaluation (seed {eval_seed})"))?;
    Ok(())
}
