//! `learner slope-follow`: can a trained team improve by following the world's own slopes of
//! its return, with no critic at all?
//!
//! `critic-slope` found that no critic's slope in a bodyguard's movement follows the world's
//! (docs/results/notes.md, hypothesis 15). This asks the question that leaves: if the actor
//! were given the world's slope itself, would it climb? Each iteration plays `worlds` episodes
//! with the run's actor (online, with its training exploration), measures at every step one
//! bodyguard's slope by `critic-slope`'s pushes (`Push::world_slopes`, one draw), and takes
//! `updates` Adam steps of the actor on `−mean(slope · soft(actor(o)))` (the deterministic
//! policy gradient with the measured slope in place of the critic's), plus `hold` times the
//! cloning term's distance from the residual's zero correction. Every `eval_every` iterations
//! the actor is scored greedily on the evaluation's 1,000 episodes (seed 1000), paired against
//! where it started. With `dump`, every measured state is also written with a second slope
//! measured in another future of the world, for `learner/analysis/slope_ceiling.py` (how much
//! of the slope any smooth function of the state predicts: hypothesis 18).

use crate::closed_loop::{paired, EVAL_EPISODES, EVAL_SEED};
use crate::critic_check::scoring_scenario;
use crate::critic_slope::{Parts, Push};
use actor::policy::mlp::{Exploration, MlpPolicy};
use actor::policy::Policy as _;
use actor::rng::{mix, Rng};
use actor::tensor_file::write_columns;
use actor::vec_env::VecEnv;
use actor::world::EpisodeStats;
use proto::config::Config;
use proto::wire::PolicyWeights;
use rand::SeedableRng as _;
use std::path::Path;
use tch::{Device, Tensor};

/// Which reward the followed slope is of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SlopeReward {
    /// The reward the run trained on (its `train_*` keys).
    Trained,
    /// The paper's reward, the judge's (`[scenario.reward]`).
    Paper,
}

/// What `slope-follow` does, beside the run it starts from.
#[derive(Debug, Clone, clap::Args)]
pub struct Options {
    #[arg(long, default_value_t = 40)]
    pub iterations: u64,
    /// Episodes played side by side per iteration; every step of each is measured.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..))]
    pub worlds: u64,
    /// The push, in units of the movement difference a1 − a2 (or a3 − a4), as in `critic-slope`.
    #[arg(long, default_value_t = 0.1)]
    pub epsilon: f32,
    /// Weight of the pull toward the residual's zero correction.
    #[arg(long, default_value_t = 0.0)]
    pub hold: f64,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Adam steps per iteration, each on all of the iteration's states.
    #[arg(long, default_value_t = 5)]
    pub updates: u64,
    /// Discount of the measured return (default: the run's γ).
    #[arg(long)]
    pub gamma: Option<f64>,
    /// The reward whose slope is followed.
    #[arg(long, value_enum, default_value = "paper")]
    pub reward: SlopeReward,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Score against the start on the evaluation's 1,000 episodes every this many iterations
    /// (0: only at the end).
    #[arg(long, default_value_t = 10)]
    pub eval_every: u64,
    /// Also write every measured state with a second slope measured in another future of the
    /// world (`slopes.safetensors`, for learner/analysis/slope_ceiling.py).
    #[arg(long)]
    pub dump: bool,
}

/// Follows the world's slopes from the run in `run_dir`; writes `policy.bin` (and with
/// `dump`, `slopes.safetensors`) to `out`.
pub fn train(run_dir: &Path, out: &Path, opt: &Options) -> anyhow::Result<()> {
    anyhow::ensure!(opt.worlds > 0, "--worlds must be at least 1");
    anyhow::ensure!(
        opt.epsilon > 0.0 && opt.epsilon <= 0.5,
        "--epsilon must be in (0, 0.5], not {}",
        opt.epsilon
    );
    anyhow::ensure!(opt.gamma.is_none_or(|g| g > 0.0 && g < 1.0), "--gamma must be in (0, 1)");
    anyhow::ensure!(opt.lr > 0.0 && opt.lr.is_finite(), "--lr must be positive, not {}", opt.lr);
    anyhow::ensure!(
        opt.hold >= 0.0 && opt.hold.is_finite(),
        "--hold must be zero or positive, not {}",
        opt.hold
    );
    // The work is the worlds' on this thread; libtorch's small batches only contend with it.
    tch::set_num_threads(1);
    let restored = crate::checkpoint::load(&run_dir.join("checkpoint"), Device::Cpu)?;
    let (config, mut learner) = (restored.config, restored.learner);
    if opt.reward == SlopeReward::Paper {
        let hp = &mut learner.hp;
        (hp.train_threat_weight, hp.train_ring_weight, hp.train_blocking_weight, hp.train_smoothing) =
            (1.0, 1.0, 0.0, 0.0);
    }
    let gamma = opt.gamma.unwrap_or(learner.config().gamma);
    let (scenario, limit) = scoring_scenario(&config.scenario, gamma);
    let (agents, act_dim, obs_dim) = (learner.agents, learner.act_dim, learner.obs_dim());
    std::fs::create_dir_all(out)?;
    let start = score(&config, &learner.export(0))?;
    let clock = std::time::Instant::now();
    let mut dump = Dump::default();
    let mut states_seen = 0u64;
    for iteration in 0..opt.iterations {
        let weights = learner.export(iteration);
        let scale = config.actor.exploration_noise;
        let explorer = |stream: u64| -> anyhow::Result<MlpPolicy> {
            let exploration = Exploration::Gumbel { rng: Rng::seed_from_u64(mix(opt.seed, stream)), scale };
            MlpPolicy::new(&weights, &scenario, &config.policy, exploration)
        };
        let mut envs =
            VecEnv::new(scenario.clone(), opt.worlds as usize, mix(opt.seed, 1000 + iteration), true)
                .with_episode_limit(opt.worlds);
        let mut policy = explorer(mix(0x5107e, iteration))?;
        let mut actions = vec![0.0f32; envs.len() * agents * act_dim];
        let (mut obs, mut slopes) = (Vec::new(), Vec::new());
        for t in 0..limit {
            if !envs.any_active() {
                break;
            }
            policy.act(&envs, &mut actions);
            let agent = (t + iteration as usize) % agents;
            let push = Push { envs: &envs, actions: &actions, agent, epsilon: opt.epsilon };
            let stream = mix(mix(0xd1ff, t as u64), iteration);
            let measured = push.world_slopes(&learner, gamma, &explorer, stream, false)?;
            let other = if opt.dump {
                Some(push.world_slopes(&learner, gamma, &explorer, mix(stream, 1), true)?)
            } else {
                None
            };
            for e in (0..envs.len()).filter(|&e| envs.is_active(e)) {
                let team = e * agents * obs_dim..(e + 1) * agents * obs_dim;
                obs.extend_from_slice(&envs.observations()[team]);
                // ∂R/∂a as the gradient whose product with each push direction (±½ on a pair:
                // `critic_slope`'s DIRECTIONS) is the slope measured along it.
                let [x, y] = measured[e].map(|p| total(&p) as f32);
                let mut row = vec![0.0f32; agents * act_dim];
                row[agent * act_dim + 1..agent * act_dim + 5].copy_from_slice(&[x, -x, y, -y]);
                slopes.extend(row);
                if let Some(other) = &other {
                    dump.add(&envs, &actions, e, agent, [x, y], other[e].map(|p| total(&p) as f32));
                }
            }
            envs.step(&actions);
        }
        let n = (obs.len() / (agents * obs_dim)) as i64;
        let shape = |width: usize| [n, agents as i64, width as i64];
        let (obs, slopes) =
            (Tensor::from_slice(&obs).view(shape(obs_dim)), Tensor::from_slice(&slopes).view(shape(act_dim)));
        let mut losses = (0.0, 0.0);
        for _ in 0..opt.updates {
            losses = learner.follow_slopes(&obs, &slopes, n, opt.hold, opt.lr);
        }
        states_seen += n as u64;
        let elapsed = clock.elapsed().as_secs_f64();
        let eta = elapsed / (iteration + 1) as f64 * (opt.iterations - iteration - 1) as f64;
        eprintln!(
            "slope-follow: iteration {}/{}, {n} states, surrogate {:.4}, hold {:.5}; {:.0} states/s, ETA {eta:.0} s",
            iteration + 1,
            opt.iterations,
            losses.0,
            losses.1,
            states_seen as f64 / elapsed.max(1e-9)
        );
        let last = iteration + 1 == opt.iterations;
        if last || (opt.eval_every > 0 && (iteration + 1) % opt.eval_every == 0) {
            let now = score(&config, &learner.export(0))?;
            eprintln!(
                "slope-follow: after {} iterations, against the start: {}",
                iteration + 1,
                paired(&now, &start)
            );
        }
    }
    let bytes = proto::envelope::encode(&learner.export(opt.iterations), config.fingerprint());
    std::fs::write(out.join("policy.bin"), bytes)?;
    if opt.dump {
        dump.write(&out.join("slopes.safetensors"), agents, obs_dim, act_dim)?;
    }
    Ok(())
}

/// The return a slope is taken of: its threat and own parts (`critic_slope::Parts`).
fn total(parts: &Parts) -> f64 {
    parts[0] + parts[1]
}

/// The evaluation's episodes played greedily by `weights`.
pub(crate) fn score(config: &Config, weights: &PolicyWeights) -> anyhow::Result<Vec<EpisodeStats>> {
    let mut policy = MlpPolicy::new(weights, &config.scenario, &config.policy, Exploration::Greedy)?;
    actor::eval::play_built(config, &mut policy, EVAL_EPISODES, EVAL_SEED)
}

/// The measured states, for `learner/analysis/slope_ceiling.py`: the team's observations and
/// actions with the pushed bodyguard first (its teammates after it in order), its slope, and
/// the same slope measured in another future of the world.
#[derive(Default)]
struct Dump {
    obs: Vec<f32>,
    act: Vec<f32>,
    slope: Vec<f32>,
    other_future: Vec<f32>,
}

impl Dump {
    fn add(
        &mut self,
        envs: &VecEnv,
        actions: &[f32],
        e: usize,
        agent: usize,
        slope: [f32; 2],
        other: [f32; 2],
    ) {
        let (agents, o, u) = (envs.guards(), envs.obs_dim(), envs.act_dim());
        for k in 0..agents {
            let row = e * agents + (agent + k) % agents;
            self.obs.extend_from_slice(&envs.observations()[row * o..(row + 1) * o]);
            self.act.extend_from_slice(&actions[row * u..(row + 1) * u]);
        }
        self.slope.extend(slope);
        self.other_future.extend(other);
    }

    fn write(self, path: &Path, agents: usize, o: usize, u: usize) -> anyhow::Result<()> {
        let m = self.slope.len() / 2;
        let columns = vec![
            ("obs", self.obs, vec![m, agents, o]),
            ("act", self.act, vec![m, agents, u]),
            ("slope", self.slope, vec![m, 2]),
            ("slope_other_future", self.other_future, vec![m, 2]),
        ];
        write_columns(path, &columns, "slope-follow")
    }
}
