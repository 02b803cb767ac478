//! Many worlds side by side: E independent malls stepped together, each auto-resetting when
//! its episode ends. Episode `k` (counted over the whole batch, in the order episodes start)
//! plays the world of seed `mix(base_seed, k)`, so an evaluation of N episodes sees the same N
//! episodes whatever E is.

use crate::rng::mix;
use crate::world::{EpisodeStats, StepReport, World};
use proto::config::Scenario;
use std::sync::Arc;

/// An episode that ended during the last step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FinishedEpisode {
    pub env: usize,
    /// The global episode index `k` (its seed is `mix(base_seed, k)`).
    pub index: u64,
    pub stats: EpisodeStats,
}

/// Cloning copies every world, random streams included: a clone steps exactly as the original
/// would (what `learner critic-slope` uses to try two actions from one state).
#[derive(Clone)]
pub struct VecEnv {
    worlds: Vec<World>,
    base_seed: u64,
    next_episode: u64,
    /// With a limit, envs whose episode ends once the limit is reached stop (are inactive).
    episode_limit: Option<u64>,
    active: Vec<bool>,
    /// The episode each env plays now, and the one its last step belonged to.
    episode_index: Vec<u64>,
    stepped_episode: Vec<u64>,
    obs_dim: usize,
    act_dim: usize,
    guards: usize,
    obs: Vec<f32>,
    prev_obs: Vec<f32>,
    final_obs: Vec<f32>,
    rewards: Vec<f32>,
    reports: Vec<StepReport>,
    finished: Vec<FinishedEpisode>,
}

impl VecEnv {
    /// `envs` worlds of `scenario`; see `World::new` for `guards_present`.
    pub fn new(scenario: Arc<Scenario>, envs: usize, base_seed: u64, guards_present: bool) -> VecEnv {
        let (obs_dim, act_dim, guards) = (scenario.obs_dim(), scenario.act_dim(), scenario.bodyguards);
        let worlds: Vec<World> = (0..envs as u64)
            .map(|k| World::new(Arc::clone(&scenario), guards_present, mix(base_seed, k)))
            .collect();
        let rows = envs * guards * obs_dim;
        let mut env = VecEnv {
            worlds,
            base_seed,
            next_episode: envs as u64,
            episode_limit: None,
            active: vec![true; envs],
            episode_index: (0..envs as u64).collect(),
            stepped_episode: (0..envs as u64).collect(),
            obs_dim,
            act_dim,
            guards,
            obs: vec![0.0; rows],
            prev_obs: vec![0.0; rows],
            final_obs: vec![0.0; rows],
            rewards: vec![0.0; envs * guards],
            reports: vec![StepReport::default(); envs],
            finished: Vec::new(),
        };
        for e in 0..envs {
            let row = env.row(e);
            env.worlds[e].observe(&mut env.obs[row]);
        }
        env
    }

    /// Stop starting episodes once `limit` have started; envs go inactive as theirs end.
    pub fn with_episode_limit(mut self, limit: u64) -> VecEnv {
        self.episode_limit = Some(limit);
        for e in 0..self.worlds.len() {
            self.active[e] = self.episode_index[e] < limit;
        }
        self
    }

    fn row(&self, env: usize) -> std::ops::Range<usize> {
        let len = self.guards * self.obs_dim;
        env * len..(env + 1) * len
    }

    /// Steps every active env with `actions` (`envs × guards × act_dim`; inactive envs'
    /// actions are ignored), then resets the envs whose episode ended.
    pub fn step(&mut self, actions: &[f32]) {
        self.step_observed(actions, |_, _| {});
    }

    /// `step`, calling `stepped(e, world)` for every env stepped, as its world stands right
    /// after the step (before a reset replaces an ended episode).
    pub fn step_observed(&mut self, actions: &[f32], mut stepped: impl FnMut(usize, &World)) {
        assert_eq!(
            actions.len(),
            self.worlds.len() * self.guards * self.act_dim,
            "actions have the wrong size"
        );
        std::mem::swap(&mut self.obs, &mut self.prev_obs);
        self.finished.clear();
        let per_env = self.guards * self.act_dim;
        for e in 0..self.worlds.len() {
            if !self.active[e] {
                continue;
            }
            let (row, rewards) = (self.row(e), e * self.guards..(e + 1) * self.guards);
            let report =
                self.worlds[e].step(&actions[e * per_env..(e + 1) * per_env], &mut self.rewards[rewards]);
            self.worlds[e].observe(&mut self.obs[row.clone()]);
            stepped(e, &self.worlds[e]);
            self.reports[e] = report;
            self.stepped_episode[e] = self.episode_index[e];
            if report.ended() {
                self.final_obs[row.clone()].copy_from_slice(&self.obs[row.clone()]);
                self.finished.push(FinishedEpisode {
                    env: e,
                    index: self.episode_index[e],
                    stats: *self.worlds[e].stats(),
                });
                if self.episode_limit.is_some_and(|limit| self.next_episode >= limit) {
                    self.active[e] = false;
                    continue;
                }
                self.episode_index[e] = self.next_episode;
                self.worlds[e].reset(mix(self.base_seed, self.next_episode));
                self.next_episode += 1;
                self.worlds[e].observe(&mut self.obs[row]);
            }
        }
    }

    /// `World::reseed_future` for every world.
    pub fn reseed_futures(&mut self, seed: u64) {
        self.worlds.iter_mut().for_each(|w| w.reseed_future(seed));
    }

    /// Turns on per-stage time accounting in every world (see `World::enable_stage_timing`).
    pub fn enable_stage_timing(&mut self) {
        self.worlds.iter_mut().for_each(World::enable_stage_timing);
    }

    pub fn len(&self) -> usize {
        self.worlds.len()
    }
    pub fn is_empty(&self) -> bool {
        self.worlds.is_empty()
    }
    pub fn worlds(&self) -> &[World] {
        &self.worlds
    }
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }
    pub fn guards(&self) -> usize {
        self.guards
    }
    /// Current observations of every env, `envs × guards × obs_dim`.
    pub fn observations(&self) -> &[f32] {
        &self.obs
    }
    /// Whether env `e` still plays (always, without an episode limit).
    pub fn is_active(&self, e: usize) -> bool {
        self.active[e]
    }
    pub fn any_active(&self) -> bool {
        self.active.iter().any(|&a| a)
    }

    // What the last `step` did, per env (meaningful for envs active during it).

    /// The observations env `e`'s bodyguards acted on.
    pub fn prev_obs(&self, e: usize) -> &[f32] {
        &self.prev_obs[self.row(e)]
    }
    /// The observations the step led to (before any reset).
    pub fn next_obs(&self, e: usize) -> &[f32] {
        if self.reports[e].ended() {
            &self.final_obs[self.row(e)]
        } else {
            &self.obs[self.row(e)]
        }
    }
    pub fn rewards(&self, e: usize) -> &[f32] {
        &self.rewards[e * self.guards..(e + 1) * self.guards]
    }
    pub fn report(&self, e: usize) -> &StepReport {
        &self.reports[e]
    }
    /// The global index of the episode env `e`'s last step belonged to.
    pub fn stepped_episode(&self, e: usize) -> u64 {
        self.stepped_episode[e]
    }
    /// Episodes that ended in the last step.
    pub fn finished(&self) -> &[FinishedEpisode] {
        &self.finished
    }
}
