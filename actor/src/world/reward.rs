//! The paper's reward (equation 1): `r_i = −1 + Π_unblocked(1 − TL) + D_i + p_i`, which is
//! `−residual_threat + D_i + p_i` (with `threat_weight` w: `−w·residual_threat + D_i + p_i`).

use super::Vec2;
use proto::config::Reward;

/// `D_i`: 0 inside the ring `m ≤ |x_i − VIP| ≤ d`, −1 outside.
pub fn ring_term(guard: Vec2, vip: Vec2, params: &Reward) -> f32 {
    let dist = (guard - vip).norm();
    if (params.ring_min..=params.ring_max).contains(&dist) {
        0.0
    } else {
        -1.0
    }
}

/// `p_i = −p·(1 − c_i[0])`: symbol 0 is silence.
pub fn speaking_term(utterance: &[f32], params: &Reward) -> f32 {
    -params.speak_penalty * (1.0 - utterance[0])
}

/// One bodyguard's reward for a step.
pub fn reward(residual_threat: f32, guard: Vec2, vip: Vec2, utterance: &[f32], params: &Reward) -> f32 {
    -params.threat_weight * residual_threat + ring_term(guard, vip, params) + speaking_term(utterance, params)
}

#[cfg(test)]
mod tests {
    use super::*;

    const SILENT: [f32; 4] = [1.0, 0.0, 0.0, 0.0];

    #[test]
    fn inside_the_ring_only_the_threat_counts() {
        let r = reward(0.25, Vec2::new(0.3, 0.0), Vec2::zeros(), &SILENT, &Reward::default());
        assert!((r + 0.25).abs() < 1e-7);
        // The ring is closed at both ends.
        assert_eq!(ring_term(Vec2::new(0.0, 0.4), Vec2::zeros(), &Reward::default()), 0.0);
    }

    #[test]
    fn too_close_or_too_far_costs_one() {
        let p = Reward::default();
        assert_eq!(reward(0.0, Vec2::new(0.1, 0.0), Vec2::zeros(), &SILENT, &p), -1.0);
        assert_eq!(reward(0.0, Vec2::new(0.5, 0.2), Vec2::new(0.0, 0.2), &SILENT, &p), -1.0);
    }

    #[test]
    fn the_threat_weight_scales_only_the_threat() {
        let p = Reward { threat_weight: 4.0, ..Reward::default() };
        let r = reward(0.25, Vec2::new(0.1, 0.0), Vec2::zeros(), &SILENT, &p);
        assert!((r - (-1.0 - 1.0)).abs() < 1e-6);
    }

    #[test]
    fn speaking_costs_a_hundredth_scaled_by_how_loud() {
        let p = Reward::default();
        let r = reward(0.0, Vec2::new(0.3, 0.0), Vec2::zeros(), &[0.0, 1.0, 0.0, 0.0], &p);
        assert!((r + 0.01).abs() < 1e-7);
        let r = reward(0.0, Vec2::new(0.3, 0.0), Vec2::zeros(), &[0.5, 0.5, 0.0, 0.0], &p);
        assert!((r + 0.005).abs() < 1e-7);
    }
}
