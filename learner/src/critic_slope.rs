//! `learner critic-slope`: does the critic's slope in a bodyguard's own movement, which is all
//! the deterministic policy gradient takes from it, point where the return improves?
//!
//! `critic-check` asks whether Q fits the return; a critic can fit well and still slope the
//! wrong way in the action, and then the actor climbs the wrong way. Here the world answers
//! directly. At every step `t < T` of held-out episodes (played like `critic-check`'s: the
//! checkpoint's policy with the training exploration, `tail` steps past `T`), one bodyguard
//! (`t mod A`) has its movement pushed by `±ε` along x and along y in a copy of every world,
//! and each copy plays on to the episode's end with the same policy. The central difference of
//! that bodyguard's discounted return (the reward as the critic was trained on it, split into
//! the team's threat term and its own) is the world's slope; the central difference of its
//! critic's Q at the same step, teammates' actions held, is the critic's.
//!
//! One continuation's slope is the slope for one draw of the future exploration noise, and
//! the critic estimates the mean over draws. So every slope is measured twice, with two noise
//! draws (the `±` copies of a draw share it, so a draw's difference is exact for it): the
//! agreement between the two draws is how much of a single measured slope is signal, and bounds
//! what any critic could agree with.

use crate::critic_check::{batch_of, scoring_scenario, Step};
use crate::maddpg::Maddpg;
use actor::eval::MetricSummary;
use actor::policy::mlp::{Exploration, MlpPolicy};
use actor::policy::Policy as _;
use actor::progress::Progress;
use actor::rng::{mix, Rng};
use actor::vec_env::VecEnv;
use rand::SeedableRng as _;
use serde::Serialize;
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// The two movement directions pushed: `±ε` moves `a1 − a2` (x) or `a3 − a4` (y) by `±ε`, the
/// force by `±sensitivity·ε`, half on each of the pair so the movement's sum is kept.
const DIRECTIONS: [[f32; 5]; 2] = [[0.0, 0.5, -0.5, 0.0, 0.0], [0.0, 0.0, 0.0, 0.5, -0.5]];

/// Agreement of the critic's slope with the world's, over the scored (state, direction) pairs.
#[derive(Debug, Clone, Serialize)]
pub struct SlopeFit {
    /// Which return the world's slope is of: `total` (what the critic is trained on),
    /// `threat` (the team's term), `own` (ring and speaking), or `step` (the pushed step's
    /// reward alone, which depends on nothing but the state and the actions).
    pub term: &'static str,
    /// Pearson correlation of the critic's slope with the world's (first noise draw).
    pub correlation: f64,
    /// Fraction of pairs where the two slopes have the same sign (of those where neither is 0).
    pub sign_agreement: f64,
    /// Mean cosine between the critic's 2-d slope and the world's, per state: the share of
    /// the best possible first-order gain a step along the critic's slope would make.
    pub cosine: f64,
    /// 95% interval half-width of `cosine` over states.
    pub cosine_ci95: f64,
    /// Standard deviation of the world's slope (return per unit of `a1 − a2`).
    pub world_std: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CriticSlope {
    pub episodes: u64,
    pub epsilon: f32,
    /// States scored (one bodyguard each); each gives two directions.
    pub states: usize,
    /// Standard deviation of the critic's slope.
    pub critic_std: f64,
    pub fits: Vec<SlopeFit>,
    /// The slope one step ahead, the world's pushed step and then the critic
    /// (`r + γ Q(o', a')`), against the world's total slope (the other noise draw): whether the
    /// critic's slope in the *state* carries what its slope in the action lacks.
    pub lookahead: SlopeFit,
    /// Correlation of the world's total slope between the two noise draws: how much of one
    /// measured slope is the mean slope. A critic that knew the mean slope exactly would
    /// correlate with one draw's by about its square root.
    pub draw_correlation: f64,
    /// Mean cosine between the two draws' 2-d total slopes.
    pub draw_cosine: f64,
    /// `draw_correlation` against a draw that also plays another future of the world (the
    /// bystanders' later dwell times and errands): how much of one measured slope the present
    /// state decides, which is all a policy or a critic can act on.
    pub future_correlation: f64,
    /// Mean cosine against that draw.
    pub future_cosine: f64,
}

impl CriticSlope {
    pub fn table(&self) -> String {
        let mut out = format!(
            "critic's slope in the own movement against the world's: {} episodes, {} states × 2 directions, ε = {}\n",
            self.episodes, self.states, self.epsilon
        );
        out += &format!(
            "{:<8} {:>11} {:>9} {:>16} {:>11}\n",
            "return", "correlation", "same sign", "cosine (2-d)", "world std"
        );
        for f in &self.fits {
            out += &format!(
                "{:<8} {:>11.3} {:>8.1}% {:>8.3} ± {:.3} {:>11.4}\n",
                f.term,
                f.correlation,
                100.0 * f.sign_agreement,
                f.cosine,
                f.cosine_ci95,
                f.world_std
            );
        }
        let f = &self.lookahead;
        out +=
            &format!(
            "{:<8} {:>11.3} {:>8.1}% {:>8.3} ± {:.3} {:>11.4}   (one step in the world, then the critic)\n",
            "ahead", f.correlation, 100.0 * f.sign_agreement, f.cosine, f.cosine_ci95, f.world_std
        );
        out += &format!(
            "critic slope std {:.4}; the world's total slope, one noise draw against another: correlation {:.3}, cosine {:.3}\n",
            self.critic_std, self.draw_correlation, self.draw_cosine
        );
        out += &format!(
            "the same, against a draw in another future of the world (what the present state decides): correlation {:.3}, cosine {:.3}\n",
            self.future_correlation, self.future_cosine
        );
        out
    }
}

/// The parts of a bodyguard's return the world's slope is taken of: the discounted threat and
/// own terms to the episode's end, the same two of the pushed step's own reward, and `γ` times
/// the critic's Q of the step after (the world one step ahead, then the critic).
pub(crate) const PARTS: usize = 5;
pub(crate) type Parts = [f64; PARTS];

/// Noise draws per push: two of the exploration in the same future of the world, and one in
/// another future too.
const DRAWS: usize = 3;

/// One scored state's slopes, per direction: the critic's, and the world's per part for each
/// noise draw.
struct Slopes {
    critic: [f64; 2],
    world: [[Parts; 2]; DRAWS], // [draw][direction]
}

/// Measures the slopes of the run in `run_dir` on `episodes` episodes of seed `seed`.
pub fn check(run_dir: &Path, episodes: u64, seed: u64, epsilon: f32) -> anyhow::Result<CriticSlope> {
    anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
    anyhow::ensure!(epsilon > 0.0 && epsilon <= 0.5, "--epsilon must be in (0, 0.5], not {epsilon}");
    let restored = crate::checkpoint::load(&run_dir.join("checkpoint"), Device::Cpu)?;
    let (config, learner) = (restored.config, restored.learner);
    let gamma = learner.config().gamma;
    let (scenario, limit) = scoring_scenario(&config.scenario, gamma);
    let weights = learner.export_trained(0);
    let scale = config.actor.exploration_noise;
    let explorer = |stream: u64| {
        let exploration = Exploration::Gumbel { rng: Rng::seed_from_u64(mix(seed, stream)), scale };
        MlpPolicy::new(&weights, &scenario, &config.policy, exploration)
    };

    let mut envs = VecEnv::new(scenario.clone(), episodes as usize, seed, true).with_episode_limit(episodes);
    let mut policy = explorer(0x5107e)?;
    let (agents, act_dim) = (learner.agents, learner.act_dim);
    let mut actions = vec![0.0f32; envs.len() * agents * act_dim];
    let mut scored = Vec::new();
    // Every step plays 8 copies of the worlds to the end: a bar, or a line every few seconds.
    let mut progress = Progress::new("critic-slope", limit as u64, "steps");
    for t in 0..limit {
        if !envs.any_active() {
            break;
        }
        progress.set(t as u64, || format!("{} states", scored.len()));
        policy.act(&envs, &mut actions);
        let agent = t % agents;
        let active: Vec<usize> = (0..envs.len()).filter(|&e| envs.is_active(e)).collect();
        let push = Push { envs: &envs, actions: &actions, agent, epsilon };
        let critic = push.critic_slopes(&learner, &active);
        // The third draw also plays another future of the world.
        let measured = (0..DRAWS as u64)
            .map(|draw| {
                push.world_slopes(&learner, gamma, &explorer, mix(mix(0xd1ff, t as u64), draw), draw == 2)
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        scored.extend(
            active
                .iter()
                .zip(critic)
                .map(|(&e, critic)| Slopes { critic, world: std::array::from_fn(|draw| measured[draw][e]) }),
        );
        envs.step(&actions);
    }
    progress.finish(limit as u64, "done");
    Ok(summarise(&scored, episodes, epsilon))
}

/// One bodyguard's movement pushed at one step of every world: the worlds, the team's actions
/// there, the bodyguard, and by how much.
pub(crate) struct Push<'a> {
    pub(crate) envs: &'a VecEnv,
    pub(crate) actions: &'a [f32],
    pub(crate) agent: usize,
    pub(crate) epsilon: f32,
}

impl Push<'_> {
    /// The actions, the bodyguard's moved by `sign · ε` along `DIRECTIONS[direction]` in
    /// every world.
    pub(crate) fn actions(&self, learner: &Maddpg, direction: usize, sign: f32) -> Vec<f32> {
        let mut pushed = self.actions.to_vec();
        for team in pushed.chunks_exact_mut(learner.agents * learner.act_dim) {
            let own = &mut team[self.agent * learner.act_dim..];
            for (a, d) in own.iter_mut().zip(&DIRECTIONS[direction]) {
                *a += sign * self.epsilon * d;
            }
        }
        pushed
    }

    /// The world's central difference of the bodyguard's return parts, per env (zero where it
    /// is done) and direction: the `±` copies play on with `explorer(stream)`, one draw of the
    /// future exploration, and with `another_future` in another future of the world too
    /// (`VecEnv::reseed_futures`).
    pub(crate) fn world_slopes(
        &self,
        learner: &Maddpg,
        gamma: f64,
        explorer: &dyn Fn(u64) -> anyhow::Result<MlpPolicy>,
        stream: u64,
        another_future: bool,
    ) -> anyhow::Result<Vec<[Parts; 2]>> {
        let mut start = self.envs.clone();
        if another_future {
            start.reseed_futures(stream);
        }
        let mut slopes = vec![[[0.0; PARTS]; 2]; start.len()];
        for direction in 0..DIRECTIONS.len() {
            let play = |sign: f32| -> anyhow::Result<Vec<Parts>> {
                let first = self.actions(learner, direction, sign);
                Ok(continuation(learner, &start, explorer(stream)?, first, self.agent, gamma))
            };
            let (up, down) = (play(1.0)?, play(-1.0)?);
            for (e, slope) in slopes.iter_mut().enumerate() {
                slope[direction] =
                    std::array::from_fn(|p| (up[e][p] - down[e][p]) / (2.0 * self.epsilon as f64));
            }
        }
        Ok(slopes)
    }

    /// The critic's central difference of the bodyguard's Q along each direction, teammates'
    /// actions held, per env of `active`.
    fn critic_slopes(&self, learner: &Maddpg, active: &[usize]) -> Vec<[f64; 2]> {
        let (a, o, u) = (learner.agents, learner.obs_dim(), learner.act_dim);
        let rows = |values: &[f32], width: usize| -> Vec<f32> {
            active.iter().flat_map(|&e| values[e * width..(e + 1) * width].iter().copied()).collect()
        };
        let n = active.len() as i64;
        let obs = Tensor::from_slice(&rows(self.envs.observations(), a * o)).view([n, a as i64, o as i64]);
        let q_of = |act: Vec<f32>| -> Vec<f32> {
            let act = Tensor::from_slice(&rows(&act, a * u)).view([n, a as i64, u as i64]);
            agent_q(learner, &obs, &act, self.agent)
        };
        let mut slopes = vec![[0.0f64; 2]; active.len()];
        for direction in 0..DIRECTIONS.len() {
            let (up, down) =
                (q_of(self.actions(learner, direction, 1.0)), q_of(self.actions(learner, direction, -1.0)));
            for (k, slope) in slopes.iter_mut().enumerate() {
                slope[direction] = (up[k] - down[k]) as f64 / (2.0 * self.epsilon as f64);
            }
        }
        slopes
    }
}

/// Plays a copy of `envs` from this step, with `first` as this step's actions and `policy`
/// after, to every episode's end; `agent`'s discounted return per env, `[threat, own]` as
/// the critic was trained on them, then the same two of the first step alone (`Parts`; zero
/// for envs already done).
fn continuation(
    learner: &Maddpg,
    envs: &VecEnv,
    mut policy: MlpPolicy,
    first: Vec<f32>,
    agent: usize,
    gamma: f64,
) -> Vec<Parts> {
    let mut envs = envs.clone();
    let per_env = learner.agents * learner.act_dim;
    let mut live: Vec<bool> = (0..envs.len()).map(|e| envs.is_active(e)).collect();
    let mut played: Vec<Vec<Step>> = (0..envs.len()).map(|_| Vec::new()).collect();
    let mut actions = first;
    loop {
        envs.step(&actions);
        for (e, steps) in played.iter_mut().enumerate() {
            if !live[e] {
                continue;
            }
            let report = envs.report(e);
            steps.push(Step {
                obs: envs.prev_obs(e).to_vec(),
                act: actions[e * per_env..(e + 1) * per_env].to_vec(),
                alternatives: Vec::new(),
                rew: envs.rewards(e).to_vec(),
                next_obs: envs.next_obs(e).to_vec(),
                terminal: report.terminal,
            });
            live[e] = !report.ended();
        }
        if !live.iter().any(|&l| l) {
            break;
        }
        policy.act(&envs, &mut actions);
    }
    let mut returns = vec![[0.0f64; PARTS]; envs.len()];
    if played.iter().all(Vec::is_empty) {
        return returns;
    }
    let (threat, own) = learner.training_terms(&batch_of(learner, played.iter().flatten()));
    let terms = [agent_column(&threat, agent), agent_column(&own, agent)];
    let mut row = 0;
    for (e, steps) in played.iter().enumerate() {
        let mut discount = 1.0;
        for (k, _) in steps.iter().enumerate() {
            for (sum, term) in returns[e].iter_mut().zip(&terms) {
                *sum += discount * term[row] as f64;
            }
            if k == 0 {
                returns[e][2] = terms[0][row] as f64;
                returns[e][3] = terms[1][row] as f64;
            }
            discount *= gamma;
            row += 1;
        }
    }
    // The critic one step ahead: Q_agent(o', a') of every env whose pushed step did not end it.
    let ahead: Vec<usize> =
        (0..played.len()).filter(|&e| played[e].len() > 1 && !played[e][0].terminal).collect();
    if !ahead.is_empty() {
        let next = batch_of(learner, ahead.iter().map(|&e| &played[e][1]));
        for (&e, q) in ahead.iter().zip(agent_q(learner, &next.obs, &next.act, agent)) {
            returns[e][4] = gamma * q as f64;
        }
    }
    returns
}

/// Which part of the world's slope a figure is of.
type Pick<'a> = &'a dyn Fn(&Parts) -> f64;

/// Agent `agent`'s column of a `[n, A]` tensor.
fn agent_column(t: &Tensor, agent: usize) -> Vec<f32> {
    Vec::<f32>::try_from(t.select(1, agent as i64).contiguous()).expect("f32 values")
}

/// Critic `agent`'s whole Q (its heads summed) of the team's `obs` and `act` (`[n, A, ·]`).
fn agent_q(learner: &Maddpg, obs: &Tensor, act: &Tensor, agent: usize) -> Vec<f32> {
    agent_column(&learner.q_values(obs, act).sum_dim_intlist(&[2i64][..], false, Kind::Float), agent)
}

fn summarise(scored: &[Slopes], episodes: u64, epsilon: f32) -> CriticSlope {
    let total = |w: &Parts| w[0] + w[1];
    let critic: Vec<f64> = scored.iter().flat_map(|s| s.critic).collect();
    let world_of = |draw: usize, pick: Pick| -> Vec<f64> {
        scored.iter().flat_map(|s| s.world[draw].iter().map(pick).collect::<Vec<_>>()).collect()
    };
    let terms: [(&'static str, Pick); 4] = [
        ("total", &total),
        ("threat", &|w: &Parts| w[0]),
        ("own", &|w: &Parts| w[1]),
        ("step", &|w: &Parts| w[2] + w[3]),
    ];
    let lookahead = |w: &Parts| w[2] + w[3] + w[4];
    let fits = terms.iter().map(|(term, pick)| agreement(term, &critic, &world_of(0, *pick))).collect();
    // The other draw's world, so that the lookahead's next action shares no noise with it.
    let lookahead = agreement("total", &world_of(0, &lookahead), &world_of(1, &total));
    let (first, second, future) = (world_of(0, &total), world_of(1, &total), world_of(2, &total));
    let cosines = |a: &[f64], b: &[f64]| -> f64 {
        let per_state: Vec<f64> =
            a.chunks_exact(2).zip(b.chunks_exact(2)).map(|(a, b)| cosine(a, b)).collect();
        MetricSummary::of(&per_state).mean
    };
    CriticSlope {
        episodes,
        epsilon,
        states: scored.len(),
        critic_std: std(&critic),
        fits,
        lookahead,
        draw_correlation: correlation(&first, &second),
        draw_cosine: cosines(&first, &second),
        future_correlation: correlation(&first, &future),
        future_cosine: cosines(&first, &future),
    }
}

/// How well `estimate` (a slope per state and direction) agrees with the world's slopes.
fn agreement(term: &'static str, estimate: &[f64], world: &[f64]) -> SlopeFit {
    let cosines: Vec<f64> =
        estimate.chunks_exact(2).zip(world.chunks_exact(2)).map(|(c, w)| cosine(c, w)).collect();
    let MetricSummary { mean: cosine, ci95: cosine_ci95 } = MetricSummary::of(&cosines);
    // Where either slope is exactly zero (nothing the push does reaches this return) there is
    // no sign to agree on.
    let signed: Vec<(f64, f64)> =
        estimate.iter().zip(world).filter(|(c, w)| **c != 0.0 && **w != 0.0).map(|(c, w)| (*c, *w)).collect();
    SlopeFit {
        term,
        correlation: correlation(estimate, world),
        sign_agreement: signed.iter().filter(|(c, w)| c.signum() == w.signum()).count() as f64
            / signed.len().max(1) as f64,
        cosine,
        cosine_ci95,
        world_std: std(world),
    }
}

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len().max(1) as f64
}

pub(crate) fn std(x: &[f64]) -> f64 {
    let m = mean(x);
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / x.len().max(1) as f64).sqrt()
}

pub(crate) fn correlation(x: &[f64], y: &[f64]) -> f64 {
    let (mx, my) = (mean(x), mean(y));
    let cov: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let (vx, vy): (f64, f64) =
        (x.iter().map(|a| (a - mx).powi(2)).sum(), y.iter().map(|b| (b - my).powi(2)).sum());
    if vx > 0.0 && vy > 0.0 {
        cov / (vx * vy).sqrt()
    } else {
        0.0
    }
}

/// Cosine of two 2-d vectors; 0 where either is zero (a state where nothing moves the return).
fn cosine(a: &[f64], b: &[f64]) -> f64 {
    let (na, nb) = (a[0].hypot(a[1]), b[0].hypot(b[1]));
    if na > 0.0 && nb > 0.0 {
        (a[0] * b[0] + a[1] * b[1]) / (na * nb)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_and_correlation_of_known_vectors() {
        assert!((cosine(&[1.0, 0.0], &[0.0, 2.0])).abs() < 1e-12);
        assert!((cosine(&[1.0, 1.0], &[2.0, 2.0]) - 1.0).abs() < 1e-12);
        assert_eq!(cosine(&[0.0, 0.0], &[1.0, 0.0]), 0.0);
        assert!((correlation(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]) - 1.0).abs() < 1e-12);
        assert!((correlation(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
    }

    /// Two continuations with the same actions and noise stream play the same future, another
    /// stream plays another, the state they start from is left alone, and the first step's
    /// parts are the world's own reward for the bodyguard (the default trains on it unweighted).
    #[test]
    fn a_continuation_is_reproducible_and_leaves_the_state_alone() {
        let config = proto::config::Config::parse("").unwrap();
        let learner = Maddpg::new(&Default::default(), &config.scenario, 3, Device::Cpu).unwrap();
        let (scenario, _) = scoring_scenario(&config.scenario, learner.config().gamma);
        let mut envs = VecEnv::new(scenario.clone(), 4, 9, true).with_episode_limit(4);
        let weights = learner.export_trained(0);
        let policy = |stream: u64| {
            let exploration = Exploration::Gumbel { rng: Rng::seed_from_u64(stream), scale: 1.0 };
            MlpPolicy::new(&weights, &scenario, &config.policy, exploration).unwrap()
        };
        let mut actions = vec![0.0f32; envs.len() * learner.agents * learner.act_dim];
        let mut walker = policy(7);
        for _ in 0..3 {
            walker.act(&envs, &mut actions);
            envs.step(&actions);
        }
        walker.act(&envs, &mut actions);
        let before = envs.observations().to_vec();
        let first = continuation(&learner, &envs, policy(1), actions.clone(), 1, 0.95);
        assert_eq!(first, continuation(&learner, &envs, policy(1), actions.clone(), 1, 0.95));
        assert_ne!(first, continuation(&learner, &envs, policy(2), actions.clone(), 1, 0.95));
        assert_eq!(envs.observations(), &before[..]);
        envs.step(&actions);
        for (e, parts) in first.iter().enumerate() {
            assert!((parts[2] + parts[3] - envs.rewards(e)[1] as f64).abs() < 1e-5, "env {e}: {parts:?}");
        }
    }

    #[test]
    fn a_push_changes_only_the_pushed_difference() {
        for d in DIRECTIONS {
            assert_eq!(d.iter().sum::<f32>(), 0.0);
        }
        let [x, y] = DIRECTIONS;
        assert_eq!((x[1] - x[2], x[3] - x[4]), (1.0, 0.0));
        assert_eq!((y[1] - y[2], y[3] - y[4]), (0.0, 1.0));
    }
}
