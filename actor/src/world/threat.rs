//! Bhatia et al.'s threat metric (SPEC §3.5): per-bystander threat level, line-of-sight
//! blocking by bodyguard discs, and the residual and total threat of one step.

use super::Vec2;
use proto::config::Threat;

/// `TL(VIP, b) = exp(−A·dist/B)` within the safe distance B, 0 beyond, 1 on contact.
pub fn threat_level(dist: f32, contact_dist: f32, params: &Threat) -> f32 {
    if dist <= contact_dist {
        1.0
    } else if dist <= params.safe_distance {
        (-params.decay * dist / params.safe_distance).exp()
    } else {
        0.0
    }
}

/// Whether a disc (`centre`, `radius`) cuts the segment from `a` to `b`.
pub fn disc_cuts_segment(centre: Vec2, radius: f32, a: Vec2, b: Vec2) -> bool {
    let ab = b - a;
    let len2 = ab.norm_squared();
    let t = if len2 > 0.0 { ((centre - a).dot(&ab) / len2).clamp(0.0, 1.0) } else { 0.0 };
    let closest = a + ab * t;
    (centre - closest).norm_squared() <= radius * radius
}

/// One step's threat to the VIP.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepThreat {
    /// `1 − Π_{unblocked b}(1 − TL)`: what the bodyguards let through.
    pub residual: f32,
    /// `1 − Π_b(1 − TL)`: what the VIP would face unprotected.
    pub total: f32,
    /// Bystanders touching the VIP.
    pub contacts: u32,
}

/// Where everyone stands, as the threat metric sees it. `guards` are the bodyguards that
/// physically exist (none for the `none` baseline).
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    pub vip: Vec2,
    pub vip_size: f32,
    pub bystanders: &'a [Vec2],
    pub bystander_size: f32,
    pub guards: &'a [Vec2],
    pub guard_size: f32,
}

/// The threat of one step; `blocked`, if given, receives each bystander's blocked flag.
pub fn assess(scene: &Scene, params: &Threat, mut blocked: Option<&mut Vec<bool>>) -> StepThreat {
    let Scene { vip, vip_size, bystanders, bystander_size, guards, guard_size } = *scene;
    let contact_dist = vip_size + bystander_size;
    let mut unblocked_safety = 1.0f32;
    let mut total_safety = 1.0f32;
    let mut contacts = 0;
    if let Some(flags) = blocked.as_deref_mut() {
        flags.clear();
    }
    for &b in bystanders {
        let dist = (b - vip).norm();
        let tl = threat_level(dist, contact_dist, params);
        contacts += (dist <= contact_dist) as u32;
        let is_blocked = tl > 0.0 && guards.iter().any(|&g| disc_cuts_segment(g, guard_size, b, vip));
        total_safety *= 1.0 - tl;
        if !is_blocked {
            unblocked_safety *= 1.0 - tl;
        }
        if let Some(flags) = blocked.as_deref_mut() {
            flags.push(is_blocked);
        }
    }
    StepThreat { residual: 1.0 - unblocked_safety, total: 1.0 - total_safety, contacts }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> Threat {
        Threat::default()
    }

    fn scene<'a>(bystanders: &'a [Vec2], guards: &'a [Vec2]) -> Scene<'a> {
        Scene {
            vip: Vec2::zeros(),
            vip_size: 0.05,
            bystanders,
            bystander_size: 0.05,
            guards,
            guard_size: 0.08,
        }
    }

    fn assess_simple(bystanders: &[Vec2], guards: &[Vec2]) -> StepThreat {
        assess(&scene(bystanders, guards), &params(), None)
    }

    #[test]
    fn beyond_the_safe_distance_is_no_threat() {
        assert_eq!(threat_level(0.41, 0.1, &params()), 0.0);
        let t = assess_simple(&[Vec2::new(0.0, 0.7)], &[]);
        assert_eq!((t.residual, t.total), (0.0, 0.0));
    }

    #[test]
    fn contact_is_full_threat() {
        assert_eq!(threat_level(0.1, 0.1, &params()), 1.0);
        let t = assess_simple(&[Vec2::new(0.06, 0.0)], &[]);
        assert_eq!((t.residual, t.total, t.contacts), (1.0, 1.0, 1));
    }

    #[test]
    fn threat_at_the_safe_distance_is_one_percent() {
        assert!((threat_level(0.4, 0.1, &params()) - 0.01).abs() < 1e-7);
        // dist 0.2: exp(−ln100·0.5) = 0.1
        assert!((threat_level(0.2, 0.1, &params()) - 0.1).abs() < 1e-7);
    }

    #[test]
    fn a_bodyguard_exactly_between_blocks() {
        let t = assess_simple(&[Vec2::new(0.2, 0.0)], &[Vec2::new(0.1, 0.0)]);
        assert_eq!(t.residual, 0.0);
        assert!((t.total - 0.1).abs() < 1e-7);
    }

    #[test]
    fn a_bodyguard_beside_the_line_does_not_block() {
        // 0.09 off the segment, more than its radius 0.08.
        let t = assess_simple(&[Vec2::new(0.2, 0.0)], &[Vec2::new(0.1, 0.09)]);
        assert!((t.residual - 0.1).abs() < 1e-7);
        // 0.07 off: the disc cuts the segment.
        let t = assess_simple(&[Vec2::new(0.2, 0.0)], &[Vec2::new(0.1, 0.07)]);
        assert_eq!(t.residual, 0.0);
    }

    #[test]
    fn a_bodyguard_behind_the_vip_does_not_block() {
        let t = assess_simple(&[Vec2::new(0.2, 0.0)], &[Vec2::new(-0.15, 0.0)]);
        assert!((t.residual - 0.1).abs() < 1e-7);
    }

    /// Two bystanders at TL 0.1 and 0.01: total = 1 − 0.9·0.99 = 0.109; blocking the first
    /// leaves 1 − 0.99 = 0.01.
    #[test]
    fn threats_combine_as_a_product_over_bystanders() {
        let bystanders = [Vec2::new(0.2, 0.0), Vec2::new(0.0, -0.4)];
        let t = assess_simple(&bystanders, &[]);
        assert!((t.total - 0.109).abs() < 1e-6 && (t.residual - 0.109).abs() < 1e-6);
        let mut flags = Vec::new();
        let t = assess(&scene(&bystanders, &[Vec2::new(0.1, 0.0)]), &params(), Some(&mut flags));
        assert!((t.residual - 0.01).abs() < 1e-6 && (t.total - 0.109).abs() < 1e-6);
        assert_eq!(flags, [true, false]);
    }
}
