//! Each bodyguard's own share of the team's protection, read off its next observation: how
//! much higher the residual threat would have been without its disc in the way,
//! `c_i = threat_{−i} − threat ≥ 0` (a *difference reward*, Wolpert & Tumer). The team threat
//! is mostly exogenous (bystanders walk where they walk), so in `−threat` the little a
//! bodyguard changes is buried in what nobody changes; `c_i` is that little, alone.
//!
//! The geometry is `actor::world::threat` (TL, line of sight through bodyguard discs) redone
//! on tensors, from what the observation holds: the VIP, the other bodyguards and the K
//! nearest bystanders, all relative to the bodyguard. With K below the number of bystanders the
//! unobserved ones (the farthest from the VIP) are left out; with `nearest_to = "bodyguard"`
//! those could be near the VIP, so `MaddpgConfig::validate_for` then asks for every bystander.
//! A test checks `threat` against the world's own on real rollouts.

use proto::config::Scenario;
use tch::{Kind, Tensor};

/// Where the observation keeps what the threat needs, and the sizes and constants of the threat.
#[derive(Debug, Clone)]
pub(crate) struct ThreatGeometry {
    others: i64,
    bystanders: i64,
    contact_dist: f64,
    guard_size: f64,
    safe_distance: f64,
    decay: f64,
}

impl ThreatGeometry {
    pub(crate) fn new(scenario: &Scenario) -> ThreatGeometry {
        ThreatGeometry {
            others: scenario.bodyguards as i64 - 1,
            bystanders: scenario.observation.nearest_bystanders.min(scenario.bystanders) as i64,
            contact_dist: (scenario.vip.size + scenario.bystander.size) as f64,
            guard_size: scenario.bodyguard.size as f64,
            safe_distance: scenario.threat.safe_distance as f64,
            decay: scenario.threat.decay as f64,
        }
    }

    /// From next observations `[B, A, obs_dim]`: the residual threat with every bodyguard and
    /// without bodyguard i, as bodyguard i sees the scene, both `[B, A]`.
    pub(crate) fn threat_with_and_without(&self, obs: &Tensor) -> (Tensor, Tensor) {
        self.threat(obs, None)
    }

    /// The residual threat with every bodyguard, its blocking smoothed over `width`
    /// (`train_smoothing`): a function of the bodyguards' positions with a slope everywhere
    /// near a line of sight, where the world's is a step. `[B, A]`.
    pub(crate) fn smooth_threat(&self, obs: &Tensor, width: f64) -> Tensor {
        self.threat(obs, Some(width)).0
    }

    /// `threat_with_and_without`, or with `smooth` the smoothed threat twice.
    fn threat(&self, obs: &Tensor, smooth: Option<f64>) -> (Tensor, Tensor) {
        let (b, a) = (obs.size()[0], obs.size()[1]);
        let own_minus_vip = obs.narrow(2, actor::world::observe::OWN_MINUS_VIP as i64, 2);
        let vip = -&own_minus_vip; // relative to the bodyguard, who is at the origin
        let others = obs.narrow(2, 8, 2 * self.others).view([b, a, self.others, 2]);
        let crowd = obs.narrow(2, 8 + 2 * self.others, 4 * self.bystanders).view([b, a, self.bystanders, 4]);
        let bystanders = crowd.narrow(3, 0, 2); // [B, A, K, 2]
        let vip = vip.unsqueeze(2); // [B, A, 1, 2]

        let to_vip = &bystanders - &vip;
        let dist = to_vip.square().sum_dim_intlist(&[3i64][..], false, Kind::Float).sqrt(); // [B, A, K]
        let level = (&dist * (-self.decay / self.safe_distance)).exp();
        let level = level.where_self(&dist.le(self.safe_distance), &dist.zeros_like());
        let level = level.ones_like().where_self(&dist.le(self.contact_dist), &level);
        let threatened = level.gt(0.0);

        // The squared distance from a disc at `g` to the segment from bystander `p` to the VIP
        // `v`: it cuts the segment within `guard_size`.
        let gap2 = |g: &Tensor| -> Tensor {
            // g: [B, A, G, 2] → [B, A, G, K]
            let (p, v) = (bystanders.unsqueeze(2), vip.unsqueeze(2)); // [B, A, 1, K|1, 2]
            let g = g.unsqueeze(3); // [B, A, G, 1, 2]
            let pv = &v - &p;
            let len2 = pv.square().sum_dim_intlist(&[4i64][..], true, Kind::Float);
            let t = ((&g - &p) * &pv).sum_dim_intlist(&[4i64][..], true, Kind::Float) / len2.clamp_min(1e-30);
            let t = t.clamp(0.0, 1.0).where_self(&len2.gt(0.0), &len2.zeros_like());
            let closest = &p + &pv * t;
            (g - closest).square().sum_dim_intlist(&[4i64][..], false, Kind::Float)
        };
        let me_at = Tensor::zeros([b, a, 1, 2], (Kind::Float, obs.device()));
        if let Some(width) = smooth {
            // Each disc blocks by `σ((guard_size − gap)/width)`, the team by the chance that
            // any disc does, and the threat is the world's with that share let through.
            let guards = if self.others > 0 { Tensor::cat(&[me_at, others], 2) } else { me_at };
            let cover = ((gap2(&guards).sqrt() * -1.0 + self.guard_size) / width).sigmoid(); // [B, A, G, K]
            let open = (-cover + 1.0).prod_dim_int(2, false, Kind::Float);
            let safety: Tensor = 1.0 - &level * open;
            let residual: Tensor = 1.0 - safety.prod_dim_int(2, false, Kind::Float);
            return (residual.shallow_clone(), residual);
        }
        let cuts = |g: &Tensor| gap2(g).le(self.guard_size * self.guard_size);
        let me = cuts(&me_at).squeeze_dim(2);
        let by_others = if self.others > 0 { cuts(&others).any_dim(2, false) } else { me.zeros_like() };
        let residual = |blocked: &Tensor| -> Tensor {
            let open = blocked.logical_and(&threatened).logical_not().to_kind(Kind::Float);
            let safety: Tensor = 1.0 - &level * open;
            1.0 - safety.prod_dim_int(2, false, Kind::Float)
        };
        (residual(&me.logical_or(&by_others)), residual(&by_others))
    }
}
