//! The one rollout loop: a policy acts in every env, then every env steps. Training actors,
//! the in-process trainer, evaluation, tracing and benchmarks all drive this same loop and
//! read what they need from the `VecEnv` afterwards.

use crate::policy::Policy;
use crate::vec_env::VecEnv;
use crate::world::World;

pub struct Rollout {
    envs: VecEnv,
    actions: Vec<f32>,
}

impl Rollout {
    pub fn new(envs: VecEnv) -> Rollout {
        let actions = vec![0.0; envs.len() * envs.guards() * envs.act_dim()];
        Rollout { envs, actions }
    }

    /// One step of every env under `policy`.
    pub fn step(&mut self, policy: &mut dyn Policy) {
        policy.act(&self.envs, &mut self.actions);
        self.envs.step(&self.actions);
    }

    /// `step`, calling `stepped(e, world)` for every env stepped, right after its step (see
    /// `VecEnv::step_observed`).
    pub fn step_observed(&mut self, policy: &mut dyn Policy, stepped: impl FnMut(usize, &World)) {
        policy.act(&self.envs, &mut self.actions);
        self.envs.step_observed(&self.actions, stepped);
    }

    pub fn envs(&self) -> &VecEnv {
        &self.envs
    }

    /// The actions of the last step, `envs × guards × act_dim`.
    pub fn actions(&self) -> &[f32] {
        &self.actions
    }

    /// Env `e`'s actions in the last step.
    pub fn actions_of(&self, e: usize) -> &[f32] {
        let per_env = self.envs.guards() * self.envs.act_dim();
        &self.actions[e * per_env..(e + 1) * per_env]
    }
}
