//! `learner planner-dump`: can the planner's decisions be told from the observation?
//!
//! The planner (`actor::policy::planner`) improves on `shield` by rare, large decisions, and
//! an actor imitating it learns none of them (docs/results/notes.md, hypotheses 21 and 22).
//! This plays a team (`shield`, or for DAgger rounds the distilled chooser itself, whose states
//! are the ones it meets when it acts) and, at every step, asks the planner what each of its
//! candidate movements would add in each bodyguard's place (teammates at shield's), and writes
//! every bodyguard's observation with those gains for the scripts in `learner/analysis/`
//! (`planner_ceiling.py`, `planner_distil.py`, `planner_regress.py`, `planner_score.py`), which
//! fit choosers from the observation to the planner's decisions and score them.

use actor::policy::planner::{shield_movements, Planner, CANDIDATES};
use actor::policy::PolicySpec;
use actor::tensor_file::write_columns;
use actor::vec_env::VecEnv;
use proto::config::Config;
use std::path::Path;
use std::sync::Arc;

/// Plays `episodes` of `seed` with `player` and writes `planner.safetensors` to `out`: `obs`
/// (each bodyguard's observation) and `gain` (each candidate's gain in its place, the
/// teammates at shield's movements whoever plays, as the chooser's labels are defined).
pub fn dump(
    config: &Config,
    planner: &Planner,
    player: &PolicySpec,
    episodes: u64,
    seed: u64,
    out: &Path,
) -> anyhow::Result<()> {
    anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
    // Learned weights and `advice` read the config's own advice, which these observations
    // (shield's advice) do not carry; a chooser plays as `distilled:NET@THRESHOLD`.
    anyhow::ensure!(
        !matches!(player, PolicySpec::Advice | PolicySpec::Weights(_)),
        "--policy {}: the dump's observations carry shield's advice; play a scripted team, a planner or distilled:NET@THRESHOLD",
        player.name()
    );
    std::fs::create_dir_all(out)?;
    // One world at a time, so that the file holds whole episodes in order and its last fifth
    // is episodes the fit never saw.
    // The observations with shield's own advice, as a chooser is fitted and reads them, even
    // where the config takes its advice from one.
    let mut scenario = config.scenario.clone();
    scenario.observation.advice_chooser.clear();
    let mut envs = VecEnv::new(Arc::new(scenario), 1, seed, true).with_episode_limit(episodes);
    let mut player = player.build(config, 0)?;
    let (guards, obs_dim) = (envs.guards(), envs.obs_dim());
    let mut actions = vec![0.0f32; guards * envs.act_dim()];
    let (mut obs, mut gains) = (Vec::new(), Vec::new());
    let (clock, mut finished) = (std::time::Instant::now(), 0u64);
    while envs.any_active() {
        let world = &envs.worlds()[0];
        let team = shield_movements(world);
        for guard in 0..guards {
            obs.extend_from_slice(&envs.observations()[guard * obs_dim..(guard + 1) * obs_dim]);
            gains.extend(planner.gains(world, &team, guard).map(|g| g as f32));
        }
        player.act(&envs, &mut actions);
        envs.step(&actions);
        if !envs.finished().is_empty() {
            finished += 1;
            if finished % 50 == 0 || finished == episodes {
                let rate = finished as f64 / clock.elapsed().as_secs_f64().max(1e-9);
                eprintln!(
                    "planner-dump: {finished}/{episodes} episodes, {rate:.1} episodes/s, ETA {:.0} s",
                    (episodes - finished) as f64 / rate
                );
            }
        }
    }
    let m = gains.len() / CANDIDATES.len();
    let columns = vec![("obs", obs, vec![m, obs_dim]), ("gain", gains, vec![m, CANDIDATES.len()])];
    write_columns(&out.join("planner.safetensors"), &columns, "planner-dump")
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::SafeTensors;

    /// Every bodyguard-step of the episodes is a row of its observation and the planner's
    /// gains, finite and not all zero.
    #[test]
    fn every_bodyguard_step_is_written_with_its_gains() {
        let config = Config::parse("").unwrap();
        let out = std::env::temp_dir().join(format!("bodyguard-planner-dump-{}", std::process::id()));
        let planner = Planner { horizon: 3, ..Planner::default() };
        dump(&config, &planner, &PolicySpec::Shield, 2, 5, &out).unwrap();
        let bytes = std::fs::read(out.join("planner.safetensors")).unwrap();
        let file = SafeTensors::deserialize(&bytes).unwrap();
        let (obs, gain) = (file.tensor("obs").unwrap(), file.tensor("gain").unwrap());
        let steps = 2 * config.scenario.episode_steps as usize * config.scenario.bodyguards;
        assert!(obs.shape()[0] <= steps && obs.shape()[0] > 0, "{:?}", obs.shape());
        assert_eq!(obs.shape()[1], config.scenario.obs_dim());
        assert_eq!(gain.shape(), [obs.shape()[0], CANDIDATES.len()]);
        let gains: &[f32] = bytemuck::cast_slice(gain.data());
        assert!(gains.iter().all(|g| g.is_finite()) && gains.iter().any(|&g| g != 0.0));
        std::fs::remove_dir_all(out).unwrap();
    }

    /// The team given plays the episodes: the same seed played by `circle` visits other
    /// states than played by `shield` (their first steps, before anyone has moved, agree).
    #[test]
    fn the_states_are_the_playing_teams() {
        let config = Config::parse("").unwrap();
        let planner = Planner { horizon: 2, ..Planner::default() };
        let obs_of = |player: &PolicySpec| {
            let out = std::env::temp_dir().join(format!(
                "bodyguard-planner-dump-{}-{}",
                std::process::id(),
                player.name()
            ));
            dump(&config, &planner, player, 1, 7, &out).unwrap();
            let bytes = std::fs::read(out.join("planner.safetensors")).unwrap();
            std::fs::remove_dir_all(&out).unwrap();
            let file = SafeTensors::deserialize(&bytes).unwrap();
            bytemuck::cast_slice::<u8, f32>(file.tensor("obs").unwrap().data()).to_vec()
        };
        let (shield, circle) = (obs_of(&PolicySpec::Shield), obs_of(&PolicySpec::Circle));
        let first_step = config.scenario.bodyguards * config.scenario.obs_dim();
        assert_eq!(shield[..first_step], circle[..first_step]);
        assert_ne!(shield, circle);
    }

    /// A team that reads the config's own advice would misread these observations: refused.
    #[test]
    fn a_team_that_reads_the_configs_advice_is_refused() {
        let config = Config::parse("").unwrap();
        let out = std::env::temp_dir().join(format!("bodyguard-planner-dump-refused-{}", std::process::id()));
        let error = dump(&config, &Planner::default(), &PolicySpec::Advice, 1, 7, &out).unwrap_err();
        assert!(error.to_string().contains("distilled:NET@THRESHOLD"), "{error}");
        assert!(!out.exists());
    }
}
