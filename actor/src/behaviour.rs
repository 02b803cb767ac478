//! Figures that describe what a team does, beyond how well it scores: does it turn toward the
//! threat? Measured over evaluation episodes, for any policy.

use crate::eval::play_episodes_observed;
use crate::policy::PolicySpec;
use crate::world::World;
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

/// One step's contribution: `(angle°, blocked)` when a bystander threatens, and the mean distance.
fn measure_step(world: &World, blocked: &mut Vec<bool>) -> (Option<(f64, bool)>, f64) {
    let s = world.scenario();
    let vip = world.vip_position();
    let guards = world.guard_positions();
    let distance = guards.iter().map(|g| (g - vip).norm() as f64).sum::<f64>() / guards.len() as f64;
    let nearest = world
        .bystander_positions()
        .iter()
        .enumerate()
        .map(|(i, b)| (i, (b - vip).norm()))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    let threat = nearest.filter(|(_, d)| *d <= s.threat.safe_distance).map(|(i, _)| {
        let to_threat = world.bystander_positions()[i] - vip;
        let angle = guards
            .iter()
            .map(|g| (g - vip).angle(&to_threat).to_degrees() as f64)
            .fold(f64::INFINITY, f64::min);
        world.assess_threat(Some(blocked));
        (angle, blocked[i])
    });
    (threat, distance)
}

/// Plays episodes `0..episodes` of `seed` under `policy` and measures them.
pub fn measure(config: &Config, policy: &PolicySpec, episodes: u64, seed: u64) -> anyhow::Result<Behaviour> {
    let (mut angles, mut blocked_steps, mut distance, mut steps) = (0.0, 0u64, 0.0, 0u64);
    let mut threatened = 0u64;
    let mut scratch = Vec::new();
    play_episodes_observed(config, policy, episodes, seed, false, |envs| {
        for (e, world) in envs.worlds().iter().enumerate() {
            if !envs.is_active(e) && !envs.finished().iter().any(|f| f.env == e) {
                continue;
            }
            let (threat, d) = measure_step(world, &mut scratch);
            distance += d;
            steps += 1;
            if let Some((angle, blocked)) = threat {
                threatened += 1;
                angles += angle;
                blocked_steps += blocked as u64;
            }
        }
    })?;
    let per = |x: f64, n: u64| if n > 0 { x / n as f64 } else { f64::NAN };
    Ok(Behaviour {
        threatened_steps: threatened,
        angle_to_threat_deg: per(angles, threatened),
        threat_blocked: per(blocked_steps as f64, threatened),
        guard_distance: per(distance, steps),
    })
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
}
