//! Evaluation: N fixed episodes under a policy, summarised as mean ± 95% CI per metric.
//! Episode `k` of seed `S` is always the world of seed `mix(S, k)`, so every policy is scored
//! on the same episodes.

use crate::behaviour::{self, EpisodeBehaviour};
use crate::policy::{Policy, PolicySpec};
use crate::progress::Progress;
use crate::rng::mix;
use crate::rollout::Rollout;
use crate::vec_env::VecEnv;
use crate::world::EpisodeStats;
use proto::config::Config;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Worlds stepped side by side during evaluation (results do not depend on it).
const EVAL_ENVS: u64 = 16;

/// Mean and half-width of the normal-approximation 95% confidence interval, `1.96·s/√n`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MetricSummary {
    pub mean: f64,
    pub ci95: f64,
}

impl MetricSummary {
    pub fn of(values: &[f64]) -> MetricSummary {
        let n = values.len() as f64;
        if values.is_empty() {
            return MetricSummary { mean: f64::NAN, ci95: f64::NAN };
        }
        let mean = values.iter().sum::<f64>() / n;
        if values.len() < 2 {
            return MetricSummary { mean, ci95: 0.0 };
        }
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
        MetricSummary { mean, ci95: 1.96 * (var / n).sqrt() }
    }

    /// Mean and 95% Student-t interval, `t(n−1)·s/√n`: for a few values that are themselves
    /// means (one per training seed), where the normal approximation of `of` is too narrow.
    pub fn of_few(values: &[f64]) -> MetricSummary {
        let normal = MetricSummary::of(values);
        if values.len() < 2 {
            return normal;
        }
        MetricSummary { mean: normal.mean, ci95: normal.ci95 / 1.96 * student_t95(values.len() - 1) }
    }
}

/// The two-sided 95% quantile of Student's t with `df` degrees of freedom (exact to the
/// table's three decimals up to 30; beyond, within 0.003 of the true value).
fn student_t95(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => TABLE[df - 1],
        _ => 1.96 + 2.46 / df as f64,
    }
}

/// Per-episode figures of an evaluation (threats are cumulative sums over the episode), and
/// how the team behaved (see `behaviour`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    pub policy: String,
    pub episodes: u64,
    pub seed: u64,
    pub residual_threat: MetricSummary,
    pub total_threat: MetricSummary,
    #[serde(rename = "return")]
    pub return_: MetricSummary,
    pub ring_violations: MetricSummary,
    pub contacts: MetricSummary,
    pub goal_reached: MetricSummary,
    /// The behaviour figures are pooled over steps, not averaged over episodes: the angle
    /// (degrees) between the nearest threatening bystander and the bodyguard closest to it in
    /// angle, and whether that bystander is blocked (a fraction), over every threatened step
    /// of every episode; the bodyguards' distance from the VIP over every step. Their `ci95`
    /// treats episodes as clusters (`behaviour::pooled_ratio`). Absent from summaries made of
    /// episode statistics alone (`EvalSummary::of`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_to_threat_deg: Option<MetricSummary>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threat_blocked: Option<MetricSummary>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guard_distance: Option<MetricSummary>,
    /// With a teacher (`actor eval --teacher`, `teacher_gap`): how far the policy's movements
    /// are from the teacher's in the states the policy visits.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher_gap: Option<MetricSummary>,
    /// With a baseline (`actor eval --against`): the figures' differences from it, paired by
    /// episode, which resolve gains far smaller than the intervals above.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub against: Option<PairedDifference>,
}

/// This policy's figures minus a baseline's on the same episodes: per episode, then mean ±
/// 95% CI of the differences.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedDifference {
    pub policy: String,
    #[serde(rename = "return")]
    pub return_: MetricSummary,
    pub residual_threat: MetricSummary,
    pub ring_violations: MetricSummary,
}

impl PairedDifference {
    /// `played` minus `baseline`, episode by episode (both in episode order, the same episodes).
    pub fn of(baseline: &str, played: &[EpisodeStats], base: &[EpisodeStats]) -> PairedDifference {
        assert_eq!(played.len(), base.len(), "paired figures need the same episodes");
        let difference = |f: fn(&EpisodeStats) -> f64| {
            MetricSummary::of(&played.iter().zip(base).map(|(a, b)| f(a) - f(b)).collect::<Vec<_>>())
        };
        PairedDifference {
            policy: baseline.into(),
            return_: difference(|e| e.return_mean),
            residual_threat: difference(|e| e.residual_threat),
            ring_violations: difference(|e| e.ring_violations as f64),
        }
    }
}

impl EvalSummary {
    pub fn of(policy: &str, seed: u64, episodes: &[EpisodeStats]) -> EvalSummary {
        let metric =
            |f: fn(&EpisodeStats) -> f64| MetricSummary::of(&episodes.iter().map(f).collect::<Vec<_>>());
        EvalSummary {
            policy: policy.into(),
            episodes: episodes.len() as u64,
            seed,
            residual_threat: metric(|e| e.residual_threat),
            total_threat: metric(|e| e.total_threat),
            return_: metric(|e| e.return_mean),
            ring_violations: metric(|e| e.ring_violations as f64),
            contacts: metric(|e| e.contacts as f64),
            goal_reached: metric(|e| e.goal_reached as u8 as f64),
            angle_to_threat_deg: None,
            threat_blocked: None,
            guard_distance: None,
            teacher_gap: None,
            against: None,
        }
    }

    /// `of`, with the behaviour figures of the same episodes.
    pub fn measured(policy: &str, seed: u64, episodes: &[(EpisodeStats, EpisodeBehaviour)]) -> EvalSummary {
        let stats: Vec<EpisodeStats> = episodes.iter().map(|(s, _)| *s).collect();
        let ratio = |f: fn(&EpisodeBehaviour) -> (f64, f64)| {
            let (mean, ci95) = behaviour::pooled_ratio(episodes.iter().map(|(_, b)| f(b)));
            Some(MetricSummary { mean, ci95 })
        };
        EvalSummary {
            angle_to_threat_deg: ratio(|b| (b.angle_sum, b.threatened_steps as f64)),
            threat_blocked: ratio(|b| (b.blocked_steps as f64, b.threatened_steps as f64)),
            guard_distance: ratio(|b| (b.distance_sum, b.steps as f64)),
            ..EvalSummary::of(policy, seed, &stats)
        }
    }

    /// The rows of the human-readable table: name, summary.
    pub fn rows(&self) -> Vec<(&'static str, MetricSummary)> {
        let mut rows = vec![
            ("residual_threat", self.residual_threat),
            ("total_threat", self.total_threat),
            ("return", self.return_),
            ("ring_violations", self.ring_violations),
            ("contacts", self.contacts),
            ("goal_reached", self.goal_reached),
        ];
        let behaviour = [
            ("angle_to_threat_deg", self.angle_to_threat_deg),
            ("threat_blocked", self.threat_blocked),
            ("guard_distance", self.guard_distance),
            ("teacher_gap", self.teacher_gap),
        ];
        rows.extend(behaviour.into_iter().filter_map(|(name, m)| Some((name, m?))));
        rows
    }

    pub fn table(&self) -> String {
        let mut out = format!("policy {}: {} episodes, seed {}\n", self.policy, self.episodes, self.seed);
        out += &format!("{:<20} {:>10} {:>10}\n", "metric", "mean", "±95% CI");
        for (name, m) in self.rows() {
            out += &format!("{name:<20} {:>10.4} {:>10.4}\n", m.mean, m.ci95);
        }
        if let Some(d) = &self.against {
            out += &format!("minus {}, paired by episode:\n", d.policy);
            for (name, m) in [
                ("return", d.return_),
                ("residual_threat", d.residual_threat),
                ("ring_violations", d.ring_violations),
            ] {
                out += &format!("{name:<20} {:>+10.4} {:>10.4}\n", m.mean, m.ci95);
            }
        }
        out
    }
}

/// Plays episodes `0..episodes` of `seed` under `policy` and summarises them, behaviour
/// included.
pub fn evaluate(
    config: &Config,
    policy: &PolicySpec,
    episodes: u64,
    seed: u64,
    show_progress: bool,
) -> anyhow::Result<EvalSummary> {
    evaluate_against(config, policy, None, episodes, seed, show_progress)
}

/// `evaluate`, and with a `baseline` its figures' paired differences from the baseline's on
/// the same episodes.
pub fn evaluate_against(
    config: &Config,
    policy: &PolicySpec,
    baseline: Option<&PolicySpec>,
    episodes: u64,
    seed: u64,
    show_progress: bool,
) -> anyhow::Result<EvalSummary> {
    let played = play_episodes_measured(config, policy, episodes, seed, show_progress)?;
    let mut summary = EvalSummary::measured(&policy.name(), seed, &played);
    if let Some(baseline) = baseline {
        let base = play_episodes(config, baseline, episodes, seed, show_progress)?;
        let stats: Vec<EpisodeStats> = played.iter().map(|(s, _)| *s).collect();
        summary.against = Some(PairedDifference::of(&baseline.name(), &stats, &base));
    }
    Ok(summary)
}

/// How far `policy` is from `teacher` on its own episodes `0..episodes` of `seed`: per
/// episode, the mean over bodyguard-steps of `‖f − f_teacher‖²`, `f = (a1 − a2, a3 − a4)` the
/// force a movement makes (what the cloning term compares, less the utterance), the teacher
/// asked in the state the policy acts in. Cloning is judged on the states the demonstrations
/// and labels hold; this judges it where the delivered team goes.
pub fn teacher_gap(
    config: &Config,
    policy: &PolicySpec,
    teacher: &PolicySpec,
    episodes: u64,
    seed: u64,
) -> anyhow::Result<MetricSummary> {
    let (mut rollout, mut acting) = episodes_of(config, policy, episodes, seed)?;
    let act_dim = rollout.envs().act_dim();
    let mut asked = teacher.build(config, mix(seed, u64::MAX))?;
    let mut proposed = vec![0f32; rollout.actions().len()];
    let (mut sums, mut counts) = (vec![0f64; rollout.envs().len()], vec![0u64; rollout.envs().len()]);
    let mut gaps = vec![f64::NAN; episodes as usize];
    let force = |a: &[f32]| [a[1] - a[2], a[3] - a[4]];
    while rollout.envs().any_active() {
        asked.act(rollout.envs(), &mut proposed);
        let mut stepped = Vec::new();
        rollout.step_observed(acting.as_mut(), |e, _| stepped.push(e));
        let per_env = rollout.actions().len() / rollout.envs().len();
        for e in stepped {
            let (mine, theirs) = (rollout.actions_of(e), &proposed[e * per_env..(e + 1) * per_env]);
            for (m, t) in mine.chunks_exact(act_dim).zip(theirs.chunks_exact(act_dim)) {
                let (fm, ft) = (force(m), force(t));
                sums[e] += ((fm[0] - ft[0]).powi(2) + (fm[1] - ft[1]).powi(2)) as f64;
                counts[e] += 1;
            }
        }
        for f in rollout.envs().finished() {
            gaps[f.index as usize] = sums[f.env] / counts[f.env].max(1) as f64;
            (sums[f.env], counts[f.env]) = (0.0, 0);
        }
    }
    Ok(MetricSummary::of(&gaps))
}

/// Episodes `0..episodes` of `seed` ready to play, and `policy` built on its evaluation
/// stream: every evaluation starts here, so they all score the same episodes.
fn episodes_of(
    config: &Config,
    policy: &PolicySpec,
    episodes: u64,
    seed: u64,
) -> anyhow::Result<(Rollout, Box<dyn Policy>)> {
    let worlds = episode_worlds(config, episodes, seed, policy.guards_present())?;
    Ok((worlds, policy.build(config, mix(seed, u64::MAX))?))
}

fn episode_worlds(
    config: &Config,
    episodes: u64,
    seed: u64,
    guards_present: bool,
) -> anyhow::Result<Rollout> {
    anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
    let scenario = Arc::new(config.scenario.clone());
    let envs = VecEnv::new(scenario, EVAL_ENVS.min(episodes) as usize, seed, guards_present)
        .with_episode_limit(episodes);
    Ok(Rollout::new(envs))
}

/// `play_episodes` for a policy already built (a learner's current weights, say) of a team
/// that is present (not `none`): the same episodes `0..episodes` of `seed` as every other
/// evaluation, without progress or behaviour.
pub fn play_built(
    config: &Config,
    policy: &mut dyn Policy,
    episodes: u64,
    seed: u64,
) -> anyhow::Result<Vec<EpisodeStats>> {
    let mut rollout = episode_worlds(config, episodes, seed, true)?;
    let mut finished = Vec::with_capacity(episodes as usize);
    while rollout.envs().any_active() {
        rollout.step(policy);
        finished.extend(rollout.envs().finished().iter().map(|f| (f.index, f.stats)));
    }
    finished.sort_by_key(|(index, _)| *index);
    Ok(finished.into_iter().map(|(_, stats)| stats).collect())
}

/// The figures of episodes `0..episodes` of `seed`, in episode order.
pub fn play_episodes(
    config: &Config,
    policy: &PolicySpec,
    episodes: u64,
    seed: u64,
    show_progress: bool,
) -> anyhow::Result<Vec<EpisodeStats>> {
    let played = play(config, policy, episodes, seed, show_progress, false)?;
    Ok(played.into_iter().map(|(stats, _)| stats).collect())
}

/// `play_episodes`, with each episode's behaviour (measured after every step).
pub fn play_episodes_measured(
    config: &Config,
    policy: &PolicySpec,
    episodes: u64,
    seed: u64,
    show_progress: bool,
) -> anyhow::Result<Vec<(EpisodeStats, EpisodeBehaviour)>> {
    play(config, policy, episodes, seed, show_progress, true)
}

fn play(
    config: &Config,
    policy: &PolicySpec,
    episodes: u64,
    seed: u64,
    show_progress: bool,
    measure: bool,
) -> anyhow::Result<Vec<(EpisodeStats, EpisodeBehaviour)>> {
    let (mut rollout, mut acting) = episodes_of(config, policy, episodes, seed)?;
    let mut current = vec![EpisodeBehaviour::default(); rollout.envs().len()];
    let mut finished: Vec<(u64, EpisodeStats, EpisodeBehaviour)> = Vec::with_capacity(episodes as usize);
    let mut progress =
        show_progress.then(|| Progress::new(&format!("eval {}", policy.name()), episodes, "episodes"));
    while rollout.envs().any_active() {
        if measure {
            rollout.step_observed(acting.as_mut(), |e, world| current[e].record(world));
        } else {
            rollout.step(acting.as_mut());
        }
        for f in rollout.envs().finished() {
            finished.push((f.index, f.stats, std::mem::take(&mut current[f.env])));
        }
        if let Some(p) = progress.as_mut() {
            p.set(finished.len() as u64, String::new);
        }
    }
    if let Some(p) = progress.as_mut() {
        p.finish(finished.len() as u64, "done");
    }
    finished.sort_by_key(|(index, _, _)| *index);
    Ok(finished.into_iter().map(|(_, stats, behaviour)| (stats, behaviour)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confidence_interval_of_known_values() {
        let m = MetricSummary::of(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(m.mean, 2.5);
        // s = √(5/3), ci = 1.96·s/2
        assert!((m.ci95 - 1.96 * (5.0f64 / 3.0).sqrt() / 2.0).abs() < 1e-12);
    }

    #[test]
    fn few_values_get_the_student_t_interval() {
        // Three seeds' means: s = 1, so the half-width is t(2)·1/√3.
        let m = MetricSummary::of_few(&[1.0, 2.0, 3.0]);
        assert_eq!(m.mean, 2.0);
        assert!((m.ci95 - 4.303 / 3f64.sqrt()).abs() < 1e-12, "{}", m.ci95);
        assert!(m.ci95 > MetricSummary::of(&[1.0, 2.0, 3.0]).ci95);
        // Far from the table the quantile meets the normal one.
        assert!((student_t95(30) - (1.96 + 2.46 / 30.0)).abs() < 0.003);
        assert!((student_t95(120) - 1.980).abs() < 0.003);
    }

    #[test]
    fn a_policy_is_its_own_teacher_and_circle_is_not_shield() {
        let config = Config::parse("").unwrap();
        let own = teacher_gap(&config, &PolicySpec::Shield, &PolicySpec::Shield, 8, 2).unwrap();
        assert_eq!(own.mean, 0.0);
        let other = teacher_gap(&config, &PolicySpec::Circle, &PolicySpec::Shield, 8, 2).unwrap();
        assert!(other.mean > 0.01, "{other:?}");
    }

    #[test]
    fn a_built_policy_plays_the_same_episodes_as_its_spec() {
        let config = Config::parse("").unwrap();
        let mut built = PolicySpec::Shield.build(&config, 0).unwrap();
        let from_built = play_built(&config, built.as_mut(), 20, 4).unwrap();
        assert_eq!(from_built, play_episodes(&config, &PolicySpec::Shield, 20, 4, false).unwrap());
    }

    #[test]
    fn evaluation_is_reproducible_and_independent_of_batching() {
        let config = Config::parse("").unwrap();
        let a = evaluate(&config, &PolicySpec::Circle, 20, 3, false).unwrap();
        let b = evaluate(&config, &PolicySpec::Circle, 20, 3, false).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.episodes, 20);
        // 5 episodes play side by side in 5 envs, 20 in 16 envs: the first 5 are the same.
        let five = play_episodes(&config, &PolicySpec::Circle, 5, 3, false).unwrap();
        let twenty = play_episodes(&config, &PolicySpec::Circle, 20, 3, false).unwrap();
        assert_eq!(five[..], twenty[..5]);
        assert_ne!(twenty[0], twenty[1]);
    }

    #[test]
    fn a_paired_difference_is_per_episode_and_zero_against_itself() {
        let config = Config::parse("").unwrap();
        let own =
            evaluate_against(&config, &PolicySpec::Shield, Some(&PolicySpec::Shield), 12, 5, false).unwrap();
        let d = own.against.as_ref().unwrap();
        assert_eq!((d.policy.as_str(), d.return_.mean, d.return_.ci95), ("shield", 0.0, 0.0));
        let circle = evaluate(&config, &PolicySpec::Circle, 12, 5, false).unwrap();
        let shield =
            evaluate_against(&config, &PolicySpec::Shield, Some(&PolicySpec::Circle), 12, 5, false).unwrap();
        let d = shield.against.as_ref().unwrap();
        assert!((d.return_.mean - (shield.return_.mean - circle.return_.mean)).abs() < 1e-9);
        assert!(d.return_.ci95 > 0.0);
        assert!(shield.table().contains("minus circle, paired by episode"));
    }

    #[test]
    fn protecting_beats_not_protecting() {
        let config = Config::parse("").unwrap();
        let none = evaluate(&config, &PolicySpec::None, 200, 1, false).unwrap();
        let tv = evaluate(&config, &PolicySpec::ThreatVector, 200, 1, false).unwrap();
        assert!(
            tv.residual_threat.mean < none.residual_threat.mean,
            "{} vs {}",
            tv.residual_threat.mean,
            none.residual_threat.mean
        );
        assert!(
            (none.residual_threat.mean - none.total_threat.mean).abs() < 1e-9,
            "nobody blocks for `none`"
        );
    }
}
