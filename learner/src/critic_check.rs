//! `learner critic-check`: does a trained critic know what the team's actions are worth? Its Q
//! on held-out episodes against the discounted Monte-Carlo return, for the whole reward and for
//! each of its terms: the team's threat term and each bodyguard's own term (ring and speaking).
//!
//! The episodes are played with the checkpoint's policy (`Maddpg::export_trained`: the
//! target actor with `export_target_actor`, which is also the policy the critic's TD target
//! bootstraps with; with `[learner] validation_episodes`, `policy.bin` may be an earlier one) and the training exploration (Gumbel sampling), or with
//! another run's (`--episodes-of`), so that two runs' critics are scored on the same
//! episodes: each run's own team plays different states, and their fits do not compare
//! state for state. The critic's Monte-Carlo targets are then another team's returns, which
//! is off-policy for it: a measure of how well it knows that team, not its own. They run
//! `tail` steps past the episode limit T so that the return of each of the first T steps is
//! complete up to `γ^tail` (the learner bootstraps through truncation, so its Q of a step near T
//! includes what follows T). Only those first T steps are scored.
//!
//! A critic with one output has no threat head; its threat figure is `Q − G_own` against
//! `G_threat` (the part of Q not explained by the true own-term return), which is how well it
//! resolves the threat term inside the sum.

use crate::maddpg::Maddpg;
use crate::replay::Batch;
use actor::policy::mlp::{Exploration, MlpPolicy};
use actor::policy::PolicySpec;
use actor::rng::{mix, Rng};
use actor::rollout::Rollout;
use actor::tensor_file::write_columns;
use actor::vec_env::VecEnv;
use proto::config::Scenario;
use rand::SeedableRng as _;
use serde::Serialize;
use std::path::Path;
use std::sync::Arc;
use tch::{Device, Kind, Tensor};

/// How well Q fits the Monte-Carlo return of one reward term over the scored steps.
#[derive(Debug, Clone, Serialize)]
pub struct TermFit {
    pub term: &'static str,
    pub q_mean: f64,
    pub return_mean: f64,
    /// Standard deviation of the return over steps: what there is to explain.
    pub return_std: f64,
    pub rmse: f64,
    /// `1 − mean((Q − G)²)/var(G)`: the fraction of the return's variance Q accounts for.
    pub explained: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CriticCheck {
    pub episodes: u64,
    /// Bodyguard-steps scored.
    pub samples: usize,
    /// Whether the learner values each reward term apart (`reward_heads`, or a local critic of
    /// the own term), so that each term's fit is its own value's.
    pub per_term_values: bool,
    pub fits: Vec<TermFit>,
    /// The critic's value of other teams' actions in the same states: does it know better
    /// actions when it sees them? (The policy's own actions first.)
    pub actions: Vec<ActionValue>,
}

/// Mean Q (summed over heads) of one team's actions in the scored states.
#[derive(Debug, Clone, Serialize)]
pub struct ActionValue {
    pub policy: String,
    pub q_mean: f64,
    /// Fraction of bodyguard-steps where the critic values these actions above the policy's.
    pub above_own: f64,
}

impl CriticCheck {
    pub fn table(&self) -> String {
        let mut out = format!(
            "critic against Monte-Carlo returns: {} episodes, {} bodyguard-steps ({})\n",
            self.episodes,
            self.samples,
            if self.per_term_values { "one value per term" } else { "one value: threat is Q − G_own" }
        );
        out += &format!(
            "{:<8} {:>9} {:>9} {:>9} {:>9} {:>10}\n",
            "term", "Q mean", "G mean", "G std", "RMSE", "explained"
        );
        for f in &self.fits {
            out += &format!(
                "{:<8} {:>9.4} {:>9.4} {:>9.4} {:>9.4} {:>9.1}%\n",
                f.term,
                f.q_mean,
                f.return_mean,
                f.return_std,
                f.rmse,
                100.0 * f.explained
            );
        }
        out +=
            "the critic's value of each team's actions in the policy's states (one step, then the policy):\n";
        for a in &self.actions {
            out += &format!(
                "  {:<14} Q mean {:>8.4}   above the policy's own on {:>5.1}%\n",
                a.policy,
                a.q_mean,
                100.0 * a.above_own
            );
        }
        out
    }
}

/// The scripted teams whose actions the critic is also asked to value.
const TEACHERS: [(&str, PolicySpec); 2] = [("shield", PolicySpec::Shield), ("circle", PolicySpec::Circle)];

/// One step of one env: what the critic is asked about, and what it was paid.
pub(crate) struct Step {
    pub(crate) obs: Vec<f32>,
    pub(crate) act: Vec<f32>,
    /// What each scripted team (`TEACHERS`) would have done in this state.
    pub(crate) alternatives: Vec<Vec<f32>>,
    pub(crate) rew: Vec<f32>,
    pub(crate) next_obs: Vec<f32>,
    pub(crate) terminal: bool,
}

/// The scenario the scored episodes are played in, and the episode limit `T` whose steps are
/// scored: episodes run `tail` steps past `T`, so that the return of every scored step is
/// complete up to `γ^tail` (the learner bootstraps through truncation, so its Q of a step near
/// `T` includes what follows `T`).
pub(crate) fn scoring_scenario(scenario: &Scenario, gamma: f64) -> (Arc<Scenario>, usize) {
    let limit = scenario.episode_steps as usize;
    let tail = if gamma < 1.0 { (1e-3f64.ln() / gamma.ln()).ceil() as usize } else { 200 };
    let mut long = scenario.clone();
    long.episode_steps = (limit + tail) as u32;
    (Arc::new(long), limit)
}

/// The steps as one replay-shaped batch, in order (`[n, A, ·]`).
pub(crate) fn batch_of<'a>(learner: &Maddpg, steps: impl Iterator<Item = &'a Step> + Clone) -> Batch {
    let flat = |pick: fn(&Step) -> &[f32]| -> Vec<f32> { steps.clone().flat_map(pick).copied().collect() };
    let n = steps.clone().count() as i64;
    let (a, o, u) = (learner.agents as i64, learner.obs_dim() as i64, learner.act_dim as i64);
    Batch {
        obs: Tensor::from_slice(&flat(|s| &s.obs)).view([n, a, o]),
        act: Tensor::from_slice(&flat(|s| &s.act)).view([n, a, u]),
        rew: Tensor::from_slice(&flat(|s| &s.rew)).view([n, a]),
        next_obs: Tensor::from_slice(&flat(|s| &s.next_obs)).view([n, a, o]),
        done: Tensor::from_slice(&steps.map(|s| s.terminal as u8 as f32).collect::<Vec<_>>()),
        ahead: None,
    }
}

/// Checks the critic of the run in `run_dir` on `episodes` episodes of evaluation seed `seed`,
/// played by that run's team or by the team of the run in `episodes_of` (same scenario), and
/// writes the scored steps to `dump` when given (`write_dump`).
pub fn check(
    run_dir: &Path,
    episodes: u64,
    seed: u64,
    dump: Option<&Path>,
    episodes_of: Option<&Path>,
) -> anyhow::Result<CriticCheck> {
    anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
    let restored = crate::checkpoint::load(&run_dir.join("checkpoint"), Device::Cpu)?;
    let (config, learner) = (restored.config, restored.learner);
    let gamma = learner.config().gamma;
    let (scenario, limit) = scoring_scenario(&config.scenario, gamma);
    // The team that plays the episodes: its policy, its shape and its exploration.
    let other = match episodes_of {
        None => None,
        Some(path) => {
            let other = crate::checkpoint::load(&path.join("checkpoint"), Device::Cpu)?;
            anyhow::ensure!(
                other.config.scenario == config.scenario,
                "--episodes-of {}: its scenario differs from {}'s, so its episodes are not this critic's world",
                path.display(),
                run_dir.display()
            );
            Some(other)
        }
    };
    let (player_learner, player) = other.as_ref().map_or((&learner, &config), |o| (&o.learner, &o.config));
    let weights = player_learner.export_trained(0);

    let envs = VecEnv::new(Arc::clone(&scenario), episodes.min(64) as usize, seed, true)
        .with_episode_limit(episodes);
    let mut rollout = Rollout::new(envs);
    let rng = Rng::seed_from_u64(mix(seed, 0xc1_7c));
    let exploration = Exploration::Gumbel { rng, scale: player.actor.exploration_noise };
    let mut policy = MlpPolicy::new(&weights, &scenario, &player.policy, exploration)?;
    let mut open: Vec<Vec<Step>> = (0..rollout.envs().len()).map(|_| Vec::new()).collect();
    let mut played: Vec<Vec<Step>> = Vec::new();
    let mut teachers: Vec<Box<dyn actor::policy::Policy>> =
        TEACHERS.iter().map(|(_, spec)| spec.build(&config, seed)).collect::<anyhow::Result<_>>()?;
    let mut proposals = vec![vec![0.0f32; rollout.actions().len()]; TEACHERS.len()];
    while rollout.envs().any_active() {
        for (teacher, out) in teachers.iter_mut().zip(&mut proposals) {
            teacher.act(rollout.envs(), out);
        }
        let per_env = rollout.actions().len() / rollout.envs().len();
        rollout.step(&mut policy);
        let envs = rollout.envs();
        for (e, steps) in open.iter_mut().enumerate() {
            if !envs.is_active(e) && !envs.finished().iter().any(|f| f.env == e) {
                continue;
            }
            let report = envs.report(e);
            steps.push(Step {
                obs: envs.prev_obs(e).to_vec(),
                act: rollout.actions_of(e).to_vec(),
                alternatives: proposals.iter().map(|p| p[e * per_env..(e + 1) * per_env].to_vec()).collect(),
                rew: envs.rewards(e).to_vec(),
                next_obs: envs.next_obs(e).to_vec(),
                terminal: report.terminal,
            });
            if report.ended() {
                played.push(std::mem::take(steps));
            }
        }
    }
    score(&learner, &played, limit, gamma, episodes, dump)
}

/// Q and the discounted returns of every step `t < limit` of every episode, compared per term.
fn score(
    learner: &Maddpg,
    played: &[Vec<Step>],
    limit: usize,
    gamma: f64,
    episodes: u64,
    dump: Option<&Path>,
) -> anyhow::Result<CriticCheck> {
    let batch = batch_of(learner, played.iter().flatten());
    let n = batch.obs.size()[0];
    let (a, u) = (learner.agents as i64, learner.act_dim as i64);
    // Rewards as the critic was trained on them, per term: [n, a] each.
    let terms = learner.training_terms(&batch);
    let terms = [terms.0, terms.1];
    let q = learner.q_values(&batch.obs, &batch.act); // [n, a, heads]

    // Returns, episode by episode, backwards: G_t = r_t + γ·G_{t+1} (0 past a terminal).
    let returns = |r: &Tensor| -> Vec<f32> {
        let r = Vec::<f32>::try_from(r.flatten(0, -1)).expect("f32 rewards");
        let mut g = vec![0.0f32; r.len()];
        let mut start = 0;
        for ep in played {
            let mut next = vec![0.0f32; a as usize];
            for t in (0..ep.len()).rev() {
                for (i, later) in next.iter_mut().enumerate() {
                    let k = (start + t) * a as usize + i;
                    *later = r[k] + gamma as f32 * *later;
                    g[k] = *later;
                }
            }
            start += ep.len();
        }
        g
    };
    let scored: Vec<bool> = played
        .iter()
        .flat_map(|ep| (0..ep.len()).map(move |t| t < limit))
        .flat_map(|keep| std::iter::repeat_n(keep, a as usize))
        .collect();
    let (g_threat, g_own) = (returns(&terms[0]), returns(&terms[1]));
    let g_total: Vec<f32> = g_threat.iter().zip(&g_own).map(|(x, y)| x + y).collect();
    let heads = q.size()[2];
    let q_total = column(&q.sum_dim_intlist(&[2i64][..], false, Kind::Float));
    let (q_threat, q_own) = if heads == 2 {
        (column(&q.select(2, 0)), column(&q.select(2, 1)))
    } else {
        (q_total.iter().zip(&g_own).map(|(q, g)| q - g).collect(), q_total.clone())
    };
    if let Some(path) = dump {
        let columns = Dump { played, batch: &batch, g_threat: &g_threat, g_own: &g_own, q: &q_total, limit };
        write_dump(path, &columns)?;
    }
    let mut fits =
        vec![fit("total", &q_total, &g_total, &scored), fit("threat", &q_threat, &g_threat, &scored)];
    if heads == 2 {
        fits.push(fit("own", &q_own, &g_own, &scored));
    }
    let mean_q = |q: &[f32]| {
        let kept: Vec<f64> = q.iter().zip(&scored).filter(|(_, &k)| k).map(|(&q, _)| q as f64).collect();
        kept.iter().sum::<f64>() / kept.len().max(1) as f64
    };
    let mut actions =
        vec![ActionValue { policy: "trained".into(), q_mean: mean_q(&q_total), above_own: 0.0 }];
    for (t, (name, _)) in TEACHERS.iter().enumerate() {
        let act = Tensor::from_slice(
            &played.iter().flatten().flat_map(|s| s.alternatives[t].clone()).collect::<Vec<_>>(),
        )
        .view([n, a, u]);
        let q = column(&learner.q_values(&batch.obs, &act).sum_dim_intlist(&[2i64][..], false, Kind::Float));
        let pairs = q.iter().zip(&q_total).zip(&scored).filter(|(_, &k)| k);
        let above =
            pairs.clone().filter(|((q, own), _)| q > own).count() as f64 / pairs.count().max(1) as f64;
        actions.push(ActionValue { policy: name.to_string(), q_mean: mean_q(&q), above_own: above });
    }
    Ok(CriticCheck {
        episodes,
        samples: scored.iter().filter(|&&k| k).count(),
        per_term_values: heads == 2,
        fits,
        actions,
    })
}

/// What `write_dump` writes: the played steps and their per-term returns, bodyguard-major
/// within a step as everywhere (`[n, A]` flattened).
struct Dump<'a> {
    played: &'a [Vec<Step>],
    batch: &'a Batch,
    g_threat: &'a [f32],
    g_own: &'a [f32],
    q: &'a [f32],
    limit: usize,
}

/// The scored steps (`t < limit` of each episode) as a safetensors file, for fitting other
/// value functions to the same returns offline (what can any critic explain of them?):
/// `obs [m, A, o]`, `act [m, A, u]`, the discounted returns `g_threat`, `g_own` and the
/// critic's `q` (its whole Q) `[m, A]`, and each step's `episode` and `step` `[m]` (f32).
fn write_dump(path: &Path, d: &Dump) -> anyhow::Result<()> {
    let rows: Vec<(usize, usize)> =
        d.played.iter().enumerate().flat_map(|(e, ep)| (0..ep.len()).map(move |t| (e, t))).collect();
    let keep: Vec<usize> = (0..rows.len()).filter(|&k| rows[k].1 < d.limit).collect();
    let per_row = |values: &[f32], width: usize| -> Vec<f32> {
        keep.iter().flat_map(|&k| values[k * width..(k + 1) * width].iter().copied()).collect()
    };
    let size = d.batch.obs.size();
    let (a, o, u) = (size[1] as usize, size[2] as usize, d.batch.act.size()[2] as usize);
    let m = keep.len();
    let columns: Vec<(&str, Vec<f32>, Vec<usize>)> = vec![
        ("obs", per_row(&column(&d.batch.obs), a * o), vec![m, a, o]),
        ("act", per_row(&column(&d.batch.act), a * u), vec![m, a, u]),
        ("g_threat", per_row(d.g_threat, a), vec![m, a]),
        ("g_own", per_row(d.g_own, a), vec![m, a]),
        ("q", per_row(d.q, a), vec![m, a]),
        ("episode", keep.iter().map(|&k| rows[k].0 as f32).collect(), vec![m]),
        ("step", keep.iter().map(|&k| rows[k].1 as f32).collect(), vec![m]),
    ];
    write_columns(path, &columns, "critic-check")
}

/// A tensor's values in order.
fn column(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.contiguous().flatten(0, -1)).expect("f32 values")
}

fn fit(term: &'static str, q: &[f32], g: &[f32], keep: &[bool]) -> TermFit {
    let pairs: Vec<(f64, f64)> =
        q.iter().zip(g).zip(keep).filter(|(_, &k)| k).map(|((&q, &g), _)| (q as f64, g as f64)).collect();
    let n = pairs.len().max(1) as f64;
    let q_mean = pairs.iter().map(|p| p.0).sum::<f64>() / n;
    let return_mean = pairs.iter().map(|p| p.1).sum::<f64>() / n;
    let variance = pairs.iter().map(|p| (p.1 - return_mean).powi(2)).sum::<f64>() / n;
    let mse = pairs.iter().map(|p| (p.0 - p.1).powi(2)).sum::<f64>() / n;
    let explained = if variance > 0.0 { 1.0 - mse / variance } else { 0.0 };
    TermFit { term, q_mean, return_mean, return_std: variance.sqrt(), rmse: mse.sqrt(), explained }
}

#[cfg(test)]
mod tests {
    use super::{check, fit};
    use crate::maddpg::Maddpg;
    use crate::replay::ReplayBuffer;
    use proto::config::Config;
    use std::path::PathBuf;
    use tch::Device;

    /// A run directory holding an untrained learner's checkpoint under `config`.
    fn run_dir(name: &str, config: &str) -> PathBuf {
        let config = Config::parse(config).unwrap();
        let dir = std::env::temp_dir().join(format!("bodyguard-critic-check-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let learner = Maddpg::from_config(&config, Device::Cpu).unwrap();
        let s = &config.scenario;
        let replay = ReplayBuffer::new(8, s.bodyguards, s.obs_dim(), s.act_dim()).unwrap();
        crate::checkpoint::save(&dir.join("checkpoint"), &config, &learner, &replay, false, 0).unwrap();
        dir
    }

    /// `--episodes-of` plays the episodes with the other run's team: the returns scored are the
    /// ones that team's own check scores, the values are the checked critic's, and its own team
    /// is the default. A run of another scenario is refused in one line.
    #[test]
    fn another_runs_team_plays_the_episodes_and_this_critic_values_them() {
        let small = "[maddpg]\nbatch_size = 8\nreplay_capacity = 8\nwarmup_transitions = 8\n";
        let (one, two) = (
            run_dir("one", &format!("[run]\nseed = 1\n{small}")),
            run_dir("two", &format!("[run]\nseed = 2\n{small}")),
        );
        let returns =
            |c: &super::CriticCheck| c.fits.iter().map(|f| (f.return_mean, f.return_std)).collect::<Vec<_>>();
        let values = |c: &super::CriticCheck| c.fits.iter().map(|f| f.q_mean).collect::<Vec<_>>();
        let own = check(&one, 3, 7, None, None).unwrap();
        let own_named = check(&one, 3, 7, None, Some(&one)).unwrap();
        assert_eq!((returns(&own), values(&own)), (returns(&own_named), values(&own_named)));
        let on_two = check(&one, 3, 7, None, Some(&two)).unwrap();
        let two_own = check(&two, 3, 7, None, None).unwrap();
        assert_eq!(returns(&on_two), returns(&two_own), "not the other team's episodes");
        assert_ne!(returns(&on_two), returns(&own), "the other team played as this one");
        assert_ne!(values(&on_two), values(&two_own), "not this critic's values");
        let elsewhere =
            run_dir("elsewhere", &format!("[run]\nseed = 1\n[scenario.vip]\npreferred_speed = 0.2\n{small}"));
        let err = check(&one, 3, 7, None, Some(&elsewhere)).unwrap_err().to_string();
        assert!(err.contains("scenario differs") && !err.contains('\n'), "{err}");
        for dir in [one, two, elsewhere] {
            std::fs::remove_dir_all(dir).unwrap();
        }
    }

    /// The explained fraction is 1 for a Q equal to the returns, 0 for one that knows only their
    /// mean, below 0 for one worse than the mean, and steps outside the scored horizon count
    /// for nothing.
    #[test]
    fn the_explained_fraction_is_one_minus_the_error_over_the_returns_variance() {
        let g = [1.0f32, 3.0, -2.0, 6.0];
        let keep = [true, true, true, true];
        assert!((fit("t", &g, &g, &keep).explained - 1.0).abs() < 1e-12);
        let mean = [2.0f32; 4];
        let at_mean = fit("t", &mean, &g, &keep);
        assert!(at_mean.explained.abs() < 1e-12, "{}", at_mean.explained);
        assert!((at_mean.return_std - 8.5f64.sqrt()).abs() < 1e-9);
        assert!(fit("t", &[5.0f32, -1.0, 2.0, -2.0], &g, &keep).explained < 0.0);
        let scored = [true, true, true, false];
        let wrong_unscored = [1.0f32, 3.0, -2.0, 100.0];
        assert!((fit("t", &wrong_unscored, &g, &scored).explained - 1.0).abs() < 1e-12);
    }
}
