//! Figures that describe what a team does, beyond how well it scores: does it turn toward the
//! threat, does it stand in the threat's way? Measured after every step of evaluation
//! episodes, for any policy (`actor eval` reports them beside the threat metrics).

use crate::eval::play_episodes_measured;
use crate::policy::PolicySpec;
use crate::world::{threat, World};
use proto::config::Config;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Behaviour {
    /// Steps (of all episodes) with a bystander within the safe distance of the VIP.
    pub threatened_steps: u64,
    /// On those steps: the angle, seen from the VIP, between the nearest bystander and the
    /// bodyguard closest to it in angle, degrees (mean). Evenly spread bodyguards that ignore
    /// the crowd average `180/(2N)` (30° for three).
    pub angle_to_threat_deg: f64,
    /// On those steps: the nearest bystander's sight line is blocked (fraction).
    pub threat_blocked: f64,
    /// Mean distance of the bodyguards from the VIP, over all steps.
    pub guard_distance: f64,
}

/// One episode's sums, from which the figures are ratios.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EpisodeBehaviour {
    pub steps: u32,
    pub threatened_steps: u32,
    /// Σ over threatened steps of the angle to the threat, degrees.
    pub angle_sum: f64,
    pub blocked_steps: u32,
    /// Σ over steps of the bodyguards' mean distance from the VIP.
    pub distance_sum: f64,
}

impl EpisodeBehaviour {
    /// Adds the step `world` has just taken.
    pub fn record(&mut self, world: &World) {
        let s = world.scenario();
        let vip = world.vip_position();
        let guards = world.guard_positions();
        self.steps += 1;
        self.distance_sum +=
            guards.iter().map(|g| (g - vip).norm() as f64).sum::<f64>() / guards.len() as f64;
        let nearest = world
            .bystander_positions()
            .iter()
            .map(|&b| (b, (b - vip).norm_squared()))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        let Some((threat_at, d2)) = nearest else { return };
        if d2 > s.threat.safe_distance * s.threat.safe_distance {
            return;
        }
        self.threatened_steps += 1;
        // The closest angle is the largest cosine: one arc cosine per step, not one per guard.
        let to_threat = (threat_at - vip).normalize();
        let cos = guards.iter().map(|g| (g - vip).normalize().dot(&to_threat)).fold(-1.0f32, |a, c| {
            if c.is_nan() {
                a
            } else {
                a.max(c)
            }
        });
        self.angle_sum += (cos.clamp(-1.0, 1.0).acos() as f64).to_degrees();
        // Blocked as the threat metric has it (ghost bodyguards block nothing).
        let blocked = world.guards_present()
            && guards.iter().any(|&g| threat::disc_cuts_segment(g, s.bodyguard.size, threat_at, vip));
        self.blocked_steps += blocked as u32;
    }
}

/// `Σ numerator / Σ denominator` over episodes, with the half-width of its 95% confidence
/// interval by the ratio estimator (episodes as clusters): `1.96·√(m/(m−1)·Σ(xᵢ − R·nᵢ)²)/Σnᵢ`.
/// NaN when the denominators sum to zero.
pub fn pooled_ratio(pairs: impl Iterator<Item = (f64, f64)> + Clone) -> (f64, f64) {
    let (x, n, m) = pairs.clone().fold((0.0, 0.0, 0usize), |(x, n, m), (a, b)| (x + a, n + b, m + 1));
    if n <= 0.0 {
        return (f64::NAN, f64::NAN);
    }
    let ratio = x / n;
    if m < 2 {
        return (ratio, 0.0);
    }
    let spread: f64 = pairs.map(|(a, b)| (a - ratio * b).powi(2)).sum();
    (ratio, 1.96 * (m as f64 / (m as f64 - 1.0) * spread).sqrt() / n)
}

/// The figures of a set of episodes, pooled over their steps.
pub fn summarise(episodes: &[EpisodeBehaviour]) -> Behaviour {
    let ratio = |f: fn(&EpisodeBehaviour) -> (f64, f64)| pooled_ratio(episodes.iter().map(f)).0;
    Behaviour {
        threatened_steps: episodes.iter().map(|e| e.threatened_steps as u64).sum(),
        angle_to_threat_deg: ratio(|e| (e.angle_sum, e.threatened_steps as f64)),
        threat_blocked: ratio(|e| (e.blocked_steps as f64, e.threatened_steps as f64)),
        guard_distance: ratio(|e| (e.distance_sum, e.steps as f64)),
    }
}

/// Plays episodes `0..episodes` of `seed` under `policy` and measures them.
pub fn measure(config: &Config, policy: &PolicySpec, episodes: u64, seed: u64) -> anyhow::Result<Behaviour> {
    let played = play_episodes_measured(config, policy, episodes, seed, false)?;
    let behaviours: Vec<EpisodeBehaviour> = played.iter().map(|(_, b)| *b).collect();
    Ok(summarise(&behaviours))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threat_vector_turns_toward_the_threat_more_than_circle() {
        let config = Config::parse("").unwrap();
        let circle = measure(&config, &PolicySpec::Circle, 200, 1).unwrap();
        let tv = measure(&config, &PolicySpec::ThreatVector, 200, 1).unwrap();
        assert!(circle.threatened_steps > 100);
        assert!(
            (circle.guard_distance - 0.3).abs() < 0.05,
            "circle holds the ring's middle: {}",
            circle.guard_distance
        );
        assert!(tv.angle_to_threat_deg < circle.angle_to_threat_deg, "{tv:?} vs {circle:?}");
        assert!(tv.threat_blocked > circle.threat_blocked);
    }

    #[test]
    fn pooled_ratio_of_known_episodes() {
        // Two episodes: 1 of 2 and 3 of 4 steps → 4/6; residuals −1/3 and 1/3.
        let (ratio, ci) = pooled_ratio([(1.0, 2.0), (3.0, 4.0)].into_iter());
        assert!((ratio - 4.0 / 6.0).abs() < 1e-12);
        let expected = 1.96 * (2.0 * (1.0f64 / 9.0 + 1.0 / 9.0)).sqrt() / 6.0;
        assert!((ci - expected).abs() < 1e-12, "{ci} vs {expected}");
        assert!(pooled_ratio([(0.0, 0.0)].into_iter()).0.is_nan());
    }

    #[test]
    fn the_nearest_threat_blocked_agrees_with_the_threat_metric() {
        let config = Config::parse("").unwrap();
        let scenario = std::sync::Arc::new(config.scenario.clone());
        let mut flags = Vec::new();
        let (mut checked, mut blocked_seen) = (0, 0);
        for seed in 0..40 {
            let mut world = World::new(scenario.clone(), true, seed);
            let mut rewards = vec![0.0; scenario.bodyguards];
            let still: Vec<f32> =
                (0..scenario.bodyguards).flat_map(|_| [1.0, 0., 0., 0., 0., 1., 0., 0., 0.]).collect();
            for _ in 0..20 {
                world.step(&still, &mut rewards);
                let mut episode = EpisodeBehaviour::default();
                episode.record(&world);
                if episode.threatened_steps == 0 {
                    continue;
                }
                world.assess_threat(Some(&mut flags));
                let vip = world.vip_position();
                let nearest = (0..flags.len())
                    .min_by(|&a, &b| {
                        let d = |i: usize| (world.bystander_positions()[i] - vip).norm_squared();
                        d(a).total_cmp(&d(b))
                    })
                    .unwrap();
                assert_eq!(episode.blocked_steps == 1, flags[nearest]);
                checked += 1;
                blocked_seen += episode.blocked_steps;
            }
        }
        assert!(checked > 50 && blocked_seen > 0, "exercised: {checked} steps, {blocked_seen} blocked");
    }
}
