//! `planner` and `planner-guess`: `shield`, improved at every step by trying each bodyguard's
//! alternatives in copies of the world. They measure how much a team could still gain on
//! `shield` by deciding differently in the present step alone (docs/results/notes.md,
//! hypothesis 21).
//!
//! At each step, bodyguard by bodyguard (its teammates' choices as they stand), shield's
//! movement and each of `CANDIDATES` is played in `futures` copies of the world, each reseeded
//! into another future of the crowd (`World::reseed_future`), with `shield` after it for
//! `horizon − 1` steps. A candidate replaces the movement only where its mean team return
//! over the copies beats it by more than `margin`. `planner`'s copies know what the
//! observation does not show, each bystander's errand (where it walks, how fast, how long it
//! will stand), though not the crowd's later random draws: no robot could run it, and it is a
//! measurement and a privileged teacher, not a team. `planner-guess`'s copies replace the
//! errands by an onlooker's guess (`World::guess_errands`), so it decides on what the
//! observation shows and the crowd's steering, which the scenario defines.

use super::scripted::{silent, write_movement};
use super::shield::{movement_of, Plan, Scene, Tuning};
use super::Policy;
use crate::rng::mix;
use crate::vec_env::VecEnv;
use crate::world::World;
use proto::config::MOVE_CHOICES;

/// The movements tried besides shield's: standing still and the eight compass directions at
/// full force (`|x| + |y| = 1`, as large as a soft one-hot movement says).
pub const CANDIDATES: [[f32; 2]; 9] = [
    [0.0, 0.0],
    [1.0, 0.0],
    [-1.0, 0.0],
    [0.0, 1.0],
    [0.0, -1.0],
    [0.5, 0.5],
    [0.5, -0.5],
    [-0.5, 0.5],
    [-0.5, -0.5],
];

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Planner {
    /// Steps each candidate is played for, its own first.
    pub horizon: u32,
    /// Futures of the crowd each candidate is played in.
    pub futures: u32,
    /// How much more team return (over the horizon) a candidate must promise to replace the
    /// movement: above 0, the planner leaves shield only where it expects a clear gain.
    pub margin: f32,
    /// Plan with the bystanders' errands guessed from their motion, not known.
    pub guess_errands: bool,
}

impl Default for Planner {
    /// 8 steps, one future (two scored the same, at twice the cost), no margin.
    fn default() -> Planner {
        Planner { horizon: 8, futures: 1, margin: 0.0, guess_errands: false }
    }
}

impl Planner {
    /// Whether `name` names a planner (a weights file may be called `planner.bin`).
    pub fn names(name: &str) -> bool {
        matches!(name.split_once(':').map_or(name, |(kind, _)| kind), "planner" | "planner-guess")
    }

    /// `planner` or `planner-guess`, optionally followed by `:HORIZON:FUTURES[:MARGIN]`, as a
    /// policy is named on the command line and in configs.
    pub fn parse(name: &str) -> Result<Planner, String> {
        let (kind, settings) = name.split_once(':').unwrap_or((name, ""));
        let guess_errands = match kind {
            "planner" => false,
            "planner-guess" => true,
            _ => return Err(format!("{name:?} is not a planner")),
        };
        let default = Planner { guess_errands, ..Planner::default() };
        if settings.is_empty() && !name.contains(':') {
            return Ok(default);
        }
        let fields: Vec<&str> = settings.split(':').collect();
        let count = |text: &str| text.parse::<u32>().ok().filter(|&n| n >= 1);
        let margin = |text: &str| text.parse::<f32>().ok().filter(|m| m.is_finite() && *m >= 0.0);
        let planned = match fields[..] {
            [h, f] => count(h).zip(count(f)).map(|(horizon, futures)| (horizon, futures, 0.0)),
            [h, f, m] => count(h).zip(count(f)).zip(margin(m)).map(|((h, f), m)| (h, f, m)),
            _ => None,
        };
        let (horizon, futures, margin) = planned.ok_or_else(|| {
            format!(
                "{name:?}: expected {kind}:HORIZON:FUTURES[:MARGIN], counts at least 1 and a margin of 0 or more (e.g. {kind}:8:1:0.05)"
            )
        })?;
        Ok(Planner { horizon, futures, margin, ..default })
    }

    pub fn name(&self) -> String {
        let kind = if self.guess_errands { "planner-guess" } else { "planner" };
        let Planner { horizon, futures, margin, guess_errands } = *self;
        if *self == (Planner { guess_errands, ..Planner::default() }) {
            kind.into()
        } else if margin == 0.0 {
            format!("{kind}:{horizon}:{futures}")
        } else {
            format!("{kind}:{horizon}:{futures}:{margin}")
        }
    }

    /// Replaces each bodyguard's movement in turn by the best candidate, where one beats it
    /// by more than the margin.
    fn improve(&self, world: &World, chosen: &mut [[f32; 2]]) {
        for guard in 0..chosen.len() {
            let gains = self.gains(world, chosen, guard);
            let mut best = (f64::from(self.margin), None);
            for (k, &gain) in gains.iter().enumerate() {
                if gain > best.0 {
                    best = (gain, Some(k));
                }
            }
            if let Some(k) = best.1 {
                chosen[guard] = CANDIDATES[k];
            }
        }
    }

    /// What each of `CANDIDATES` in `guard`'s place would add to the value of `team`.
    pub fn gains(&self, world: &World, team: &[[f32; 2]], guard: usize) -> [f64; CANDIDATES.len()] {
        let base = self.value(world, team);
        std::array::from_fn(|k| {
            let mut trial = team.to_vec();
            trial[guard] = CANDIDATES[k];
            self.value(world, &trial) - base
        })
    }

    /// The team's mean return over `horizon` steps from `first`, shield after it, averaged
    /// over `futures` copies in other futures of the crowd (the same ones for every candidate).
    fn value(&self, world: &World, first: &[[f32; 2]]) -> f64 {
        let s = world.scenario();
        let (guards, act_dim) = (s.bodyguards, s.act_dim());
        let mut actions = vec![0.0f32; guards * act_dim];
        let mut rewards = vec![0.0f32; guards];
        // One plan for every step of every copy: a rollout allocates nothing per step.
        let mut plan = Plan::default();
        let mut total = 0.0;
        for future in 0..self.futures {
            let mut copy = world.clone();
            copy.reseed_future(mix(u64::from(world.t()), u64::from(future)));
            if self.guess_errands {
                copy.guess_errands();
            }
            write_team(first, act_dim, &mut actions);
            for _ in 0..self.horizon {
                let report = copy.step(&actions, &mut rewards);
                total += rewards.iter().map(|&r| r as f64).sum::<f64>() / guards as f64;
                if report.ended() {
                    break;
                }
                plan.make(&Scene::of(&copy), s, &Tuning::default());
                plan.write_actions(s, &mut actions);
            }
        }
        total / self.futures as f64
    }
}

impl Policy for Planner {
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]) {
        let per_env = envs.guards() * envs.act_dim();
        for (e, (world, out)) in envs.worlds().iter().zip(actions.chunks_exact_mut(per_env)).enumerate() {
            let mut chosen = shield_movements(world);
            if envs.is_active(e) {
                self.improve(world, &mut chosen);
            }
            write_team(&chosen, envs.act_dim(), out);
        }
    }
}

/// Shield's movement for every bodyguard of `world`, as `(x, y)` in units of the largest.
/// (A world's own `shield_plan` is of its last observation, which a stepped copy has not made.)
pub fn shield_movements(world: &World) -> Vec<[f32; 2]> {
    let s = world.scenario();
    let mut plan = Plan::default();
    plan.make(&Scene::of(world), s, &Tuning::default());
    plan.forces.iter().map(|&force| movement_of(force, s)).collect()
}

/// Writes each bodyguard's movement, `(x, y)` in units of the largest, and silence.
pub fn write_team(movements: &[[f32; 2]], act_dim: usize, out: &mut [f32]) {
    for (&[x, y], a) in movements.iter().zip(out.chunks_exact_mut(act_dim)) {
        let (movement, utterance) = a.split_at_mut(MOVE_CHOICES);
        write_movement(x, y, movement);
        silent(utterance);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::PolicySpec;
    use proto::config::Config;
    use std::sync::Arc;

    #[test]
    fn names_parse_and_bad_ones_are_refused() {
        assert_eq!(PolicySpec::parse("planner"), Ok(PolicySpec::Planner(Planner::default())));
        let guessing = Planner { guess_errands: true, ..Planner::default() };
        assert_eq!(PolicySpec::parse("planner-guess"), Ok(PolicySpec::Planner(guessing)));
        for planner in [
            Planner { horizon: 4, futures: 2, ..Planner::default() },
            Planner { horizon: 4, futures: 1, margin: 0.05, ..guessing },
        ] {
            assert_eq!(PolicySpec::parse(&planner.name()), Ok(PolicySpec::Planner(planner)));
        }
        assert_eq!(Planner { horizon: 4, futures: 2, ..guessing }.name(), "planner-guess:4:2");
        assert_eq!(Planner::default().name(), "planner");
        let bad = [
            "planner:0:1",
            "planner:4",
            "planner:4:1:-1",
            "planner:4:1:0:1",
            "planner:x:1",
            "planner:",
            "planners",
        ];
        for bad in bad {
            assert!(PolicySpec::parse(bad).is_err(), "{bad} was accepted");
        }
    }

    #[test]
    fn the_chosen_team_is_worth_at_least_shields_own() {
        let config = Config::parse("").unwrap();
        let planner = Planner { horizon: 4, ..Planner::default() };
        let mut world = World::new(Arc::new(config.scenario.clone()), true, 3);
        let mut rewards = vec![0.0; config.scenario.bodyguards];
        let mut actions = vec![0.0; config.scenario.bodyguards * config.scenario.act_dim()];
        let mut changed = 0;
        for _ in 0..12 {
            let shield = shield_movements(&world);
            let mut chosen = shield.clone();
            planner.improve(&world, &mut chosen);
            assert!(planner.value(&world, &chosen) >= planner.value(&world, &shield));
            changed += usize::from(chosen != shield);
            write_team(&chosen, config.scenario.act_dim(), &mut actions);
            world.step(&actions, &mut rewards);
        }
        assert!(changed > 0, "the planner never left shield");
    }

    #[test]
    fn a_candidate_equal_to_the_teams_own_movement_gains_nothing() {
        let config = Config::parse("").unwrap();
        let world = World::new(Arc::new(config.scenario.clone()), true, 8);
        let planner = Planner { horizon: 5, futures: 2, ..Planner::default() };
        let mut team = shield_movements(&world);
        team[1] = CANDIDATES[3];
        assert_eq!(planner.gains(&world, &team, 1)[3], 0.0);
        assert!(planner.gains(&world, &team, 1).iter().any(|&g| g != 0.0), "no candidate changes anything");
    }

    #[test]
    fn the_planner_protects_better_than_shield() {
        let config = Config::parse("").unwrap();
        let run = |p| crate::eval::evaluate(&config, &p, 20, 1, false).unwrap();
        let shield = run(PolicySpec::Shield);
        for guess_errands in [false, true] {
            let planner = run(PolicySpec::Planner(Planner { guess_errands, ..Planner::default() }));
            let (ours, theirs) = (planner.return_.mean, shield.return_.mean);
            assert!(ours > theirs + 0.1, "guessing {guess_errands}: {ours} vs {theirs}");
        }
    }
}
