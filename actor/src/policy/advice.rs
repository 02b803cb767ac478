//! `advice`: the team that plays the movement each bodyguard observes as its advice, `shield`'s
//! or, with `[scenario.observation] advice_chooser`, the distilled chooser's. It is what a
//! residual policy adds to, so it is the team a learner imitates (`label_policy`,
//! `demonstration_policy`) without naming the advice twice or computing it again. Where the
//! scenario observes no advice, the advice is `shield`'s, and this plays `shield`.

use super::planner::write_team;
use super::Policy;
use crate::vec_env::VecEnv;

/// Plays the observation's advice (its last two values), silent; plays `shield` itself in a
/// scenario that does not observe the advice, whose advice that would be.
pub enum Advice {
    Observed { advice_at: usize },
    Shield(super::shield::Shield),
}

impl Advice {
    pub fn new(scenario: &proto::config::Scenario) -> Advice {
        match scenario.shield_advice_offset() {
            Some(advice_at) => Advice::Observed { advice_at },
            None => Advice::Shield(Default::default()),
        }
    }
}

impl Policy for Advice {
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]) {
        match self {
            Advice::Observed { advice_at: at } => {
                let at = *at;
                let team: Vec<[f32; 2]> =
                    envs.observations().chunks_exact(envs.obs_dim()).map(|o| [o[at], o[at + 1]]).collect();
                write_team(&team, envs.act_dim(), actions);
            }
            Advice::Shield(shield) => shield.act(envs, actions),
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::policy::PolicySpec;
    use proto::config::Config;

    #[test]
    fn the_advice_of_shield_is_shield_observed_or_not() {
        for text in ["[scenario.observation]\nshield_advice = true\n", ""] {
            let config = Config::parse(text).unwrap();
            let play = |name: &str| {
                let mut policy = PolicySpec::parse(name).unwrap().build(&config, 0).unwrap();
                crate::eval::play_built(&config, policy.as_mut(), 6, 7).unwrap()
            };
            for (a, b) in play("advice").iter().zip(&play("shield")) {
                assert_eq!(
                    (a.return_mean, a.residual_threat),
                    (b.return_mean, b.residual_threat),
                    "{text:?}"
                );
            }
        }
    }
}
