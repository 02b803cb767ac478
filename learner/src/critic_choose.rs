//! `learner critic-choose`: do the trained critics know *which way*, where their slope in the
//! action does not (docs/results/notes.md, hypothesis 26)?
//!
//! The policy gradient takes only the critic's slope, and that slope is uncorrelated with the
//! world's (hypothesis 15). Yet the same critics rank whole actions that differ a lot: a
//! critic trained without cloning values `shield`'s action above its own drifted team's in 98%
//! of states, and is right to. A critic may rank the planner's candidates (large, discrete
//! moves) where it cannot slope. So this plays the run's own team with one change: at each
//! step, bodyguard by bodyguard (its teammates' choices as they stand), the team's action is
//! compared by the critics with the same action whose movement is each of the planner's
//! `CANDIDATES`, and the best candidate replaces it where it is valued above it by more than
//! a margin. The value of a team action is the mean over bodyguards of every bodyguard's Q:
//! a global critic (MADDPG) sees what one bodyguard's move does for its teammates' returns, a
//! local one (DDPG) only for its own, which is the paper's difference put to a direct test.
//!
//! With `[policy] residual`, the candidate replaces the advice the network adds to, and the
//! network's own correction is kept: the critic is asked about actions written as it saw them
//! in training. The margin is chosen on validation episodes (seed 77,000) and scored on the
//! evaluation's, paired by episode against the run's own team and against `shield`.

use crate::closed_loop::{paired, validate_then_evaluate, EVAL_EPISODES, EVAL_SEED};
use crate::maddpg::Maddpg;
use actor::eval::play_built;
use actor::policy::planner::CANDIDATES;
use actor::policy::scripted::write_movement;
use actor::policy::{Policy, PolicySpec};
use actor::vec_env::VecEnv;
use actor::world::EpisodeStats;
use proto::config::{Config, MOVE_CHOICES};
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// The run's team, each bodyguard's movement replaced where the critics value a candidate
/// more.
pub struct CriticChooser {
    team: Box<dyn Policy>,
    learner: Maddpg,
    /// With `[policy] residual`: where the advice sits in a bodyguard's observation.
    advice_at: Option<usize>,
    /// How much more (in the critics' Q, the mean over bodyguards) a candidate must be worth.
    pub margin: f32,
    pub decisions: u64,
    pub departures: u64,
}

impl CriticChooser {
    /// The team and critics of the run in `run_dir` (its `policy.bin` and `checkpoint`).
    pub fn load(run_dir: &Path, margin: f32) -> anyhow::Result<(Config, CriticChooser)> {
        let restored = crate::checkpoint::load(&run_dir.join("checkpoint"), Device::Cpu)?;
        let config = restored.config;
        let team = PolicySpec::Weights(run_dir.join("policy.bin")).build(&config, 0)?;
        let advice_at =
            config.scenario.residual_advice_at(config.policy.residual).map_err(anyhow::Error::msg)?;
        let chooser =
            CriticChooser { team, learner: restored.learner, advice_at, margin, decisions: 0, departures: 0 };
        Ok((config, chooser))
    }

    /// The share of bodyguard-decisions that left the team's own movement.
    pub fn departure_share(&self) -> f64 {
        self.departures as f64 / self.decisions.max(1) as f64
    }
}

impl Policy for CriticChooser {
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]) {
        self.team.act(envs, actions);
        let (a, o, u) = (self.learner.agents, self.learner.obs_dim(), self.learner.act_dim);
        let active: Vec<usize> = (0..envs.len()).filter(|&e| envs.is_active(e)).collect();
        if active.is_empty() {
            return;
        }
        // Row 0 of each env is the team's action as it stands, rows 1.. one candidate each.
        let options = 1 + CANDIDATES.len();
        let (n, rows) = (active.len() as i64, (active.len() * options) as i64);
        let all_obs = envs.observations();
        let obs_of = |e: usize| &all_obs[e * a * o..(e + 1) * a * o];
        let obs: Vec<f32> = active.iter().flat_map(|&e| obs_of(e).iter().copied()).collect();
        let obs = Tensor::from_slice(&obs)
            .view([n, 1, a as i64, o as i64])
            .expand([n, options as i64, a as i64, o as i64], false)
            .reshape([rows, a as i64, o as i64]);
        let mut trial = vec![0.0f32; active.len() * options * a * u];
        for guard in 0..a {
            for (row, &e) in active.iter().enumerate() {
                let team = &actions[e * a * u..(e + 1) * a * u];
                let own_obs = &obs_of(e)[guard * o..(guard + 1) * o];
                for k in 0..options {
                    let at = (row * options + k) * a * u;
                    trial[at..at + a * u].copy_from_slice(team);
                    if k > 0 {
                        let own = &mut trial[at + guard * u..at + (guard + 1) * u];
                        with_movement(self.advice_at, own, own_obs, CANDIDATES[k - 1]);
                    }
                }
            }
            let act = Tensor::from_slice(&trial).view([rows, a as i64, u as i64]);
            // Each bodyguard's Q is the sum of its heads (`reward_heads`); the team's, their mean.
            let q = self.learner.q_values(&obs, &act).sum_dim_intlist(&[2i64][..], false, Kind::Float);
            let q = q.mean_dim(&[1i64][..], false, Kind::Float);
            let q = Vec::<f32>::try_from(q).expect("a float tensor");
            for (row, &e) in active.iter().enumerate() {
                let values = &q[row * options..(row + 1) * options];
                let mut best = (values[0] + self.margin, None);
                for (k, &value) in values.iter().enumerate().skip(1) {
                    if value > best.0 {
                        best = (value, Some(k));
                    }
                }
                self.decisions += 1;
                if let Some(k) = best.1 {
                    self.departures += 1;
                    let from = (row * options + k) * a * u + guard * u;
                    let to = e * a * u + guard * u;
                    actions[to..to + u].copy_from_slice(&trial[from..from + u]);
                }
            }
        }
    }
}

/// `own` (one bodyguard's action) with its movement made `candidate`: in place of the advice
/// at `advice_at` in its observation `obs` for a residual team (the network's correction
/// kept), else outright.
fn with_movement(advice_at: Option<usize>, own: &mut [f32], obs: &[f32], candidate: [f32; 2]) {
    let movement = &mut own[..MOVE_CHOICES];
    let mut written = [0.0; MOVE_CHOICES];
    write_movement(candidate[0], candidate[1], &mut written);
    match advice_at {
        Some(at) => {
            let mut advice = [0.0; MOVE_CHOICES];
            write_movement(obs[at], obs[at + 1], &mut advice);
            for ((m, w), a) in movement.iter_mut().zip(written).zip(advice) {
                *m += w - a;
            }
        }
        None => movement.copy_from_slice(&written),
    }
}

/// Plays the run in `run_dir` with the critics choosing, at each margin on validation
/// episodes and at the best margin there on the evaluation's (seed 1000 unless `eval_seed`
/// says otherwise); prints each against the run's own team and `shield`, paired by episode.
pub fn eval(
    run_dir: &Path,
    margins: &[f32],
    episodes: Option<u64>,
    eval_seed: Option<u64>,
) -> anyhow::Result<()> {
    anyhow::ensure!(!margins.is_empty(), "--margin: give at least one");
    anyhow::ensure!(
        margins.iter().all(|m| m.is_finite() && *m >= 0.0),
        "--margin must be ≥ 0, not {margins:?}"
    );
    let episodes = episodes.unwrap_or(EVAL_EPISODES);
    anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
    tch::set_num_threads(1);
    let (config, mut chooser) = CriticChooser::load(run_dir, margins[0])?;
    let run_team = PolicySpec::Weights(run_dir.join("policy.bin"));
    let baselines = |seed: u64| -> anyhow::Result<[Vec<EpisodeStats>; 2]> {
        let on = |spec: &PolicySpec| play_built(&config, spec.build(&config, 0)?.as_mut(), episodes, seed);
        Ok([on(&run_team)?, on(&PolicySpec::Shield)?])
    };
    let play = |margin: f32, seed: u64, base: &[Vec<EpisodeStats>; 2], what: &str| -> anyhow::Result<f64> {
        (chooser.margin, chooser.decisions, chooser.departures) = (margin, 0, 0);
        let clock = std::time::Instant::now();
        let now = play_built(&config, &mut chooser, episodes, seed)?;
        println!(
            "{what}, margin {margin}: leaves the team's movement on {:.2}% of decisions ({:.0} episodes/s)\n  against the run's team: {}\n  against shield: {}",
            100.0 * chooser.departure_share(),
            episodes as f64 / clock.elapsed().as_secs_f64().max(1e-9),
            paired(&now, &base[0]),
            paired(&now, &base[1]),
        );
        Ok(now.iter().map(|e| e.return_mean).sum::<f64>() / now.len() as f64)
    };
    validate_then_evaluate(margins, eval_seed.unwrap_or(EVAL_SEED), baselines, play)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The force a movement applies, in units of the sensitivity: `(a1 − a2, a3 − a4)`.
    fn force(movement: &[f32]) -> [f32; 2] {
        [movement[1] - movement[2], movement[3] - movement[4]]
    }

    #[test]
    fn a_residual_candidate_replaces_the_advice_and_keeps_the_correction() {
        // Advice (0.3, −0.2) at observation offset 1; the network's correction (0.1, 0.05).
        let obs = [9.0, 0.3, -0.2];
        let mut advice = [0.0; MOVE_CHOICES];
        write_movement(0.3, -0.2, &mut advice);
        let mut own = vec![0.0f32; MOVE_CHOICES + 2];
        let correction = [0.85, 0.1, 0.0, 0.05, 0.0];
        for ((o, a), c) in own.iter_mut().zip(advice).zip(correction) {
            *o = a + c;
        }
        own[MOVE_CHOICES..].copy_from_slice(&[0.25, 0.75]);
        let before = own.clone();

        with_movement(Some(1), &mut own, &obs, [-0.5, 0.5]);
        let f = force(&own);
        assert!((f[0] - (-0.5 + 0.1)).abs() < 1e-6 && (f[1] - (0.5 + 0.05)).abs() < 1e-6, "{f:?}");
        let sum = |m: &[f32]| m[..MOVE_CHOICES].iter().sum::<f32>();
        assert!((sum(&own) - sum(&before)).abs() < 1e-6, "the movement's sum changed");
        assert_eq!(own[MOVE_CHOICES..], before[MOVE_CHOICES..], "the utterance changed");

        // The advice itself as the candidate gives the action back.
        let mut again = before.clone();
        with_movement(Some(1), &mut again, &obs, [0.3, -0.2]);
        assert!(again.iter().zip(&before).all(|(a, b)| (a - b).abs() < 1e-6), "{again:?}");
    }

    fn chooser_of_shield(margin: f32) -> (VecEnv, CriticChooser) {
        let config = Config::parse("").unwrap();
        let learner = Maddpg::new(&Default::default(), &config.scenario, 3, Device::Cpu).unwrap();
        let team = PolicySpec::Shield.build(&config, 0).unwrap();
        let envs = VecEnv::new(std::sync::Arc::new(config.scenario.clone()), 4, 7, true);
        (envs, CriticChooser { team, learner, advice_at: None, margin, decisions: 0, departures: 0 })
    }

    #[test]
    fn beyond_any_margin_the_team_plays_as_it_is() {
        let (envs, mut chooser) = chooser_of_shield(f32::INFINITY);
        let mut chosen = vec![0.0f32; envs.len() * envs.guards() * envs.act_dim()];
        chooser.act(&envs, &mut chosen);
        let mut own = vec![0.0f32; chosen.len()];
        PolicySpec::Shield.build(&Config::parse("").unwrap(), 0).unwrap().act(&envs, &mut own);
        assert_eq!(chosen, own);
        assert_eq!((chooser.decisions, chooser.departures), ((envs.len() * envs.guards()) as u64, 0));
    }

    #[test]
    fn below_any_margin_every_movement_is_a_candidate() {
        let (envs, mut chooser) = chooser_of_shield(f32::NEG_INFINITY);
        let mut chosen = vec![0.0f32; envs.len() * envs.guards() * envs.act_dim()];
        chooser.act(&envs, &mut chosen);
        assert_eq!(chooser.departures, chooser.decisions);
        for own in chosen.chunks_exact(envs.act_dim()) {
            let f = force(own);
            assert!(
                CANDIDATES.iter().any(|c| (c[0] - f[0]).abs() < 1e-6 && (c[1] - f[1]).abs() < 1e-6),
                "{f:?}"
            );
        }
    }

    #[test]
    fn without_advice_the_candidate_is_the_movement() {
        let mut own = vec![0.2f32; MOVE_CHOICES + 1];
        with_movement(None, &mut own, &[], [0.0, -1.0]);
        assert_eq!(own, [0.0, 0.0, 0.0, 0.0, 1.0, 0.2]);
    }
}
