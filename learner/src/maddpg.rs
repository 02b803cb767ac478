//! MADDPG (Lowe et al. 2017) and the paper's DDPG baseline, as the reference implementation
//! (`openai/maddpg`, `maddpg/trainer/maddpg.py`) does them. The file reads top to bottom:
//! 1. the hyperparameters, 2. the networks, 3. the update round, 4. export.
//!
//! The agents are independent networks, stacked along a leading agent axis (one batched matmul
//! per layer for the whole team, `stack.rs`, which also holds the hand-written backward pass and
//! Adam) and summed into one loss per role; since agent i's parameters reach only agent i's loss,
//! the gradients are exactly the per-agent ones. `tests.rs` checks the stacked round against a
//! naive per-agent one written with autograd.
//!
//! Where this departs from the reference, and why:
//! - One minibatch per round, shared by every agent (the reference draws a fresh index set per
//!   agent): the round of SPEC §4, one gather instead of N.
//! - The target actions `a'_j` are computed once per round, from the targets as they stand
//!   before any of them moves, and shared by every critic. The reference recomputes them inside
//!   each agent's update, with fresh noise and after the earlier agents' Polyak steps, so agent 2
//!   sees targets 1% (one τ step) fresher. Computing them once makes the agents independent within
//!   a round, which is what lets them be stacked, and saves N−1 target-actor passes.
//! - Adam uses PyTorch's bias correction (TF's Adam, which the reference used, scales ε
//!   differently).

use anyhow::{anyhow, ensure};
use proto::config::{Config, NearestTo, Reward, Scenario, MOVE_CHOICES};
use proto::wire::{Layer, MlpWeights, PolicyWeights};
use rand::{RngCore as _, SeedableRng as _};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};
use tch::{Device, Kind, Tensor};

use crate::priority::Priorities;
use crate::replay::{Batch, ReplayBuffer};
use blocking::ThreatGeometry;
use crowd::CrowdView;
use stack::{backward, forward, Input, Layout, Nets, Pass, Stacking};
use symmetry::{Symmetries, TurnedFrame};
use team_view::{own_action_columns, TeamView, TeammateBlocks};

mod blocking;
mod crowd;
pub(crate) mod stack;
mod symmetry;
mod team_view;
#[cfg(test)]
mod tests;

// ------------------------------------------------------------------------------------------
// 1. Hyperparameters: the `[maddpg]` table of the config file.
// ------------------------------------------------------------------------------------------

/// What each agent's critic sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CriticKind {
    /// MADDPG: critic i sees every agent's observation and action (centralised training).
    Global,
    /// DDPG, the paper's baseline: critic i sees only agent i's observation and action.
    Local,
}

/// What a global critic reads of each teammate's observation. Two parts of a teammate's
/// observation are not in its critic's own agent's: the teammate's velocity, and the agent's
/// own last utterance as the teammate heard it. The rest (with the teammates observed, no
/// advice, and every observer seeing the same bystanders, nearest the VIP) is the same VIP,
/// crowd and team seen from the teammate's position, a function of the agent's own observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TeammateObservations {
    /// All of it (MADDPG).
    Whole,
    /// Only what the agent's own observation determines: the teammate's velocity and the
    /// agent's own utterance in it, zeroed.
    OwnDerivable,
    /// None of it: in its place the agent's own observation again, so the critic reads its
    /// own observation once per bodyguard, nothing rearranged.
    OwnCopies,
    /// "own-copies", but in each teammate's place the bystanders' positions are the
    /// teammate's (relative to it): of "own-derivable"'s rearrangement, the crowd's part.
    CopiesWithBystanderOffsets,
    /// "own-copies", but in each teammate's place its position from the VIP and its
    /// teammates' positions are the teammate's: of "own-derivable"'s rearrangement, the team's
    /// part.
    CopiesWithTeamOffsets,
    /// "own-copies" with both: each teammate's place holds the crowd and the team seen from
    /// it, and the agent's own velocity and utterances, so it differs from "own-derivable" in
    /// those columns alone.
    CopiesWithOffsets,
    /// "own-copies" with the velocity zeroed in every teammate's place, as "own-derivable"
    /// zeroes it: whether the copies lose the edge by reading the agent's velocity in every
    /// block.
    CopiesWithoutVelocities,
}

impl TeammateObservations {
    fn name(self) -> &'static str {
        match self {
            TeammateObservations::Whole => "whole",
            TeammateObservations::OwnDerivable => "own-derivable",
            TeammateObservations::OwnCopies => "own-copies",
            TeammateObservations::CopiesWithBystanderOffsets => "copies-with-bystander-offsets",
            TeammateObservations::CopiesWithTeamOffsets => "copies-with-team-offsets",
            TeammateObservations::CopiesWithOffsets => "copies-with-offsets",
            TeammateObservations::CopiesWithoutVelocities => "copies-without-velocities",
        }
    }

    /// Whether a critic reads some columns of a teammate's own observation, which must then
    /// follow from its own agent's.
    fn reads_teammates(self) -> bool {
        !matches!(
            self,
            TeammateObservations::Whole
                | TeammateObservations::OwnCopies
                | TeammateObservations::CopiesWithoutVelocities
        )
    }
}

/// How a critic reads its inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CriticArchitecture {
    /// The reference's: one MLP over the concatenated observations and actions.
    Mlp,
    /// Each observed bystander through one network, summed, then the rest (`crowd.rs`).
    DeepSets,
}

/// What a critic reads of a bodyguard's action. The information is the same in each (the
/// advice is in the observation, the target actor a function of it); what differs is how much
/// of the action input is a function of the state. In the replay the whole action is mostly
/// the policy's (and with `[policy] residual` the advice's) response to the state, so a critic
/// can fit state structure through its action input, and its slope in the action, which is all
/// the policy gradient takes from it, need not follow the world's (`learner critic-slope`
/// measures that).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CriticAction {
    /// The action the world applies (the reference's).
    Whole,
    /// The residual actor's own part: the action less the observed advice.
    Correction,
    /// The action less the target actor's noise-free action in the same observation (plus the
    /// advice, residual): what exploration added, nearly independent of the state.
    Deviation,
}

/// Which teammates' actions a global critic is asked about in the policy gradient, where
/// agent i's own action is the actor's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TeammateActions {
    /// The replay's: what the teammates did when the transition was recorded, with that step's
    /// exploration and an older policy's choices (Lowe et al.'s `maddpg.py`).
    Replayed,
    /// The current actors' samples in the same states, the ones each teammate's own term of
    /// this round draws, held fixed: the slope in agent i's action is taken at the joint
    /// action the team now plays, where FACMAC's centralised policy gradient (Peng et al.
    /// 2021) takes it. FACMAC differentiates one mixed critic through every agent's action;
    /// here each critic still moves only its own agent's actor.
    Current,
    /// The current ones, and every critic moves every actor: agent j's actor climbs
    /// `Σ_i Q_i(o, a_1..a_N)` through its own `a_j`, every critic's slope in it summed, as
    /// FACMAC's gradient climbs a sum-mixed `Q_tot` (VDN's mixer; here each critic keeps its
    /// own heads and targets). A team term that every critic values is then climbed once per
    /// critic, an agent's own term once, and the Q term weighs more against `logits_l2` and
    /// the cloning term. Not with a global deep-sets critic.
    Differentiated,
    /// No teammate's action at all: critic i reads every agent's observation and agent i's
    /// action alone, `Q_i(o_1..o_N, a_i)`, in its fit, its target and the policy gradient. The teammates'
    /// actions, each with its step's exploration noise, are averaged over as the replay's
    /// policies played them instead of read: global in the state, local in the action.
    /// Measured with the own term split off (docs/results/notes.md, hypothesis 67): it closes
    /// 6.7 of the 11.1 points by which the global critic fitted the team's term worse than the
    /// local one with six bodyguards, and its team protects no better, with six, with three
    /// or on `configs/mall.toml`. With one critic per bodyguard (hypothesis 68), the global
    /// critic's edge over DDPG with six bodyguards and twice the noise holds without the
    /// teammates' actions. Not with a deep-sets critic.
    Unread,
}

/// Which critic values a bodyguard's own reward term (ring and speaking).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OwnTermCritic {
    /// The one critic of `critic`'s view values the whole reward (the reference's).
    Same,
    /// A second, local critic per agent values the own term, and the critic of `critic`'s view
    /// only the team's (threat) term; the policy gradient climbs their sum. With `critic =
    /// "global"`, centralised where the term is the team's and decentralised where it is the
    /// bodyguard's own; with `critic = "local"`, DDPG's critic split the same way.
    Local,
}

/// Every learning hyperparameter, with the reference's value as its default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MaddpgConfig {
    /// "global" (MADDPG) or "local" (DDPG). (default: global)
    pub critic: CriticKind,
    /// Actor hidden widths. Not a `[maddpg]` key: it is `[policy] hidden`, which actors share.
    /// (default: [64, 64], the reference's `num_units`)
    #[serde(skip)]
    pub actor_hidden: Vec<usize>,
    /// A residual actor: its movement is the observation's `shield_advice` plus the network's.
    /// Not a `[maddpg]` key either: it is `[policy] residual`, which actors share. (default: false)
    #[serde(skip)]
    pub residual: bool,
    /// Actors in the goal frame (`actor::policy::frame`). Not a `[maddpg]` key: it is `[policy]
    /// goal_frame`, which actors share. (default: false)
    #[serde(skip)]
    pub goal_frame: bool,
    /// Critic hidden widths. (default: [64, 64])
    pub critic_hidden: Vec<usize>,
    /// "mlp" (the reference's) or "deep-sets": the crowd read as a set, each bystander through
    /// one network `φ` and summed, then `ρ` over the sum and the rest (`crowd.rs`; every layer
    /// `critic_hidden[0]` wide). Through autograd, so slower; not with `twin_critics`,
    /// `cloning_q_filter` or `threat_features`. (default: "mlp")
    pub critic_architecture: CriticArchitecture,
    /// What the critics read of each bodyguard's action (`CriticAction`): "whole" (the
    /// reference's), "correction" (with `[policy] residual`: less the observed advice) or
    /// "deviation" (less the target actor's own noise-free action: the exploration's part).
    /// Not with `cloning_q_filter`. (default: "whole")
    pub critic_action: CriticAction,
    /// What a global critic reads of the teammates' actions in the policy gradient
    /// (`TeammateActions`): "replayed" (the reference's), "current", the teammates' own
    /// samples of the same pass, held fixed, or "differentiated", the same samples not held;
    /// or "unread", none at all, in the policy gradient or the critic's fit.
    /// A local critic reads none, so DDPG is the same under each. The actor loss the learner
    /// reports is −Q at whichever joint action it reads, so it does not compare across them.
    /// Measured with three and six bodyguards and on `configs/mall.toml` (docs/results/notes.md,
    /// hypotheses 62 and 63): "current" moved no team's residual threat and with three gave
    /// up some of the ring (+0.25 ± 0.23 violations); "differentiated" moved none with three
    /// or on `configs/mall.toml`, and with six it put the residual threat below DDPG's
    /// (−0.057 ± 0.022) at 2 ring violations an episode and −0.28 of return against DDPG;
    /// weighing the team's term once per critic in both critics' trained reward moved the
    /// teams far more. "unread" (hypotheses 67 and 68) moved no team's residual threat either,
    /// and with three bodyguards, one critic each, it gave up some of the ring (+0.20 ± 0.13
    /// violations, −0.069 ± 0.048 of return). (default: "replayed")
    pub teammate_actions: TeammateActions,
    /// A local critic that also reads each teammate's velocity, taken from the team's
    /// observations (teammates in cyclic order from its own agent on): `Q_i(o_i, v_{−i}, a_i)`.
    /// With every bystander nearest the VIP observed and no advice, the velocities are what a
    /// global critic reads in its teammates' observations that a bodyguard's own does not
    /// carry, besides its own last utterance (the rest is the same crowd and team from another
    /// origin), and a velocity carries its bodyguard's recent moves, exploration included.
    /// Measured with six bodyguards at twice the noise (docs/results/notes.md, hypothesis 69):
    /// DDPG with it trains a team no different from DDPG's (+0.000 ± 0.014 of residual threat
    /// over forty seeds), and the global critic's edge over it stays whole. Only with `critic = "local"` (a
    /// global critic reads them already) and the MLP critic. (default: false)
    pub teammate_velocities: bool,
    /// A control, not a lever: a global critic that reads every teammate's observation and
    /// action from another sample of its minibatch (the one before it, in its slice), its own
    /// agent's from its own. The same network, its first layer initialised alike (in
    /// distribution: the rotated view puts critic i's teammates' columns in another order
    /// than MADDPG's joint one), fed nothing about the teammates it is valuing: what a global
    /// critic's edge owes to its shape rather than to what it reads. The decoys are a real
    /// transition of another state, so the target reads them at its next observation.
    /// Measured with six bodyguards at twice the noise (hypothesis 70): it loses most of the
    /// global critic's edge (+0.017 ± 0.014 of residual threat against MADDPG, −0.007 ± 0.015
    /// against DDPG, forty seeds). Only with `critic = "global"`, the MLP critic and the
    /// replayed teammates' actions. (default: false)
    pub decoy_teammates: bool,
    /// A control, like `decoy_teammates`: what a global critic reads of each teammate's
    /// observation (`TeammateObservations`): "whole" (MADDPG), "own-derivable", which leaves
    /// nothing in the teammates' observations that its own agent's observation does not
    /// determine, only another arrangement of it, or "own-copies", its own agent's
    /// observation in every teammate's place: the same information, not rearranged, read by a
    /// first layer whose A blocks of weights all act on it. The teammates' actions are read as
    /// `teammate_actions` says. The same network, initialised alike in distribution (as
    /// `decoy_teammates`'). Measured with six bodyguards at twice the noise
    /// (docs/results/notes.md, hypothesis 71, forty seeds): "own-derivable" with
    /// `teammate_actions = "unread"`, DDPG's information in this layout, trains a team with
    /// less residual threat than DDPG's (−0.026 ± 0.014), not resolved from MADDPG's
    /// (−0.002 ± 0.012); "own-copies" with "unread" shows no edge by the point estimate
    /// (+0.003 ± 0.017). Both are linear in the agent's own observation, so each is a
    /// reparametrisation of a local critic's first layer. Hypothesis 72 asks what of
    /// "own-derivable" the copies lack: "copies-with-bystander-offsets" and
    /// "copies-with-team-offsets" are the copies with one part of its rearrangement each,
    /// "copies-with-offsets" with both (hypothesis 73), and "copies-without-velocities" the
    /// copies with the velocity zeroed in every teammate's place, as "own-derivable" zeroes
    /// it. Measured with "unread" (thirty seeds), the three one-part arms are each within
    /// 0.005 of the copies' residual threat by the point estimate, and worse than
    /// "own-derivable" with "unread" (+0.022 to +0.029). "copies-with-offsets" with
    /// "unread" (hypothesis 73, forty seeds) is below the copies by −0.018 ± 0.015, three
    /// fifths of "own-derivable"'s −0.029 ± 0.017 by the point estimate, and not resolved
    /// from it (+0.011 ± 0.013) nor from DDPG (−0.015 ± 0.016). Only with
    /// `critic = "global"`, the MLP critic, and teammates' actions "replayed" or "unread";
    /// the options that read a teammate's columns ("own-derivable" and the offsets) also need
    /// the teammates observed, no advice and the bystanders nearest the VIP.
    /// (default: "whole")
    pub teammate_observations: TeammateObservations,
    /// Adam learning rate of actors and critics. (default: 0.01)
    pub lr: f64,
    /// Adam β1, β2. (default: [0.9, 0.999], TF's and PyTorch's)
    pub adam_betas: [f64; 2],
    /// Adam ε. (default: 1e-8)
    pub adam_eps: f64,
    /// Discount γ. (default: 0.95)
    pub gamma: f64,
    /// Polyak step of the target networks, `θ' ← (1 − τ)θ' + τθ`. (default: 0.01)
    pub tau: f64,
    /// Transitions per minibatch. (default: 1024)
    pub batch_size: usize,
    /// Replay buffer size in transitions. (default: 1,000,000)
    pub replay_capacity: usize,
    /// Transitions in the buffer before the first round; the reference's `batch_size ·
    /// max_episode_len`. (default: 25,600)
    pub warmup_transitions: usize,
    /// Environment steps (summed over envs) per update round. (default: 100)
    pub env_steps_per_round: usize,
    /// Each parameter tensor's gradient is scaled to at most this L2 norm (TF `clip_by_norm`
    /// per gradient, the reference's `grad_norm_clipping`). (default: 0.5)
    pub grad_clip: f64,
    /// Weight of `mean(logits²)` in the actor loss. (default: 1e-3)
    pub logits_l2: f64,
    /// Gumbel-softmax temperature. (default: 1.0)
    pub gumbel_temperature: f64,

    // Beyond the reference (each off by default; `configs/mall.toml` says which it turns on).
    /// Critics with one output per reward term, each with its own TD target: the team's threat
    /// term (`−threat_t`, the same for every bodyguard, small and sparse) and the bodyguard's
    /// own term (ring `D_i` and speaking `p_i`, dense). The policy ascends their sum, so the
    /// objective is unchanged; what changes is that the threat term's value is no longer
    /// fitted inside the ring term's much larger error. (default: false)
    pub reward_heads: bool,
    /// Which critic values each bodyguard's own term (`OwnTermCritic`): "same", the critic of
    /// `critic`'s view, or "local", a second critic per agent that sees only the bodyguard's
    /// own observation and action (`critic_hidden` wide), the first then valuing the team's
    /// term alone. The own term is dense and a function of the bodyguard's own position, which
    /// a global critic has to find among every teammate's inputs: with six bodyguards at
    /// ×4 threat its team came to the ring more slowly, a lag that one output per term
    /// (`reward_heads`) removed (docs/results/notes.md, hypothesis 64). Measured
    /// (hypothesis 65): split, the global critic's six-bodyguard team leaves the ring less than
    /// DDPG's at threat weights ×4 to ×8, so it wins on the paper's return with the ring
    /// (+0.565 ± 0.245 at ×4), but it has no edge on residual threat at any weight from ×1 to
    /// ×8, the threat weight no longer buys protection, and on `configs/mall.toml` no
    /// difference leaves its interval. Not with `reward_heads` (the split already has one
    /// value per term), `twin_critics`, `cloning_q_filter` or prioritised replay; with the
    /// deep-sets critic, that critic values the team's term. (default: "same")
    pub own_term_critic: OwnTermCritic,
    /// One actor and one critic for the whole team (the bodyguards are identical): each network
    /// trains on every bodyguard's samples, three times the data per network. Kept as tied
    /// copies on the agent axis of the stack, updated with the mean of the agents' gradients.
    /// A shared global critic reads the team starting from the bodyguard it values (agent i
    /// sees `o_i, o_{i+1}, …` cyclically, actions likewise), so its own ring term always sits
    /// in the same inputs; the actor needs nothing (its observation is relative to itself).
    /// (default: false)
    pub share_parameters: bool,
    /// Weight of the threat term in the reward the learner trains on. The judge stays the
    /// paper's reward (`[scenario.reward]`): this only reshapes what is optimised, as the
    /// authors' code did (`−2·threat`). (default: 1)
    pub train_threat_weight: f64,
    /// Weight of the ring term `D_i` in the reward the learner trains on (the authors' code:
    /// 0.5). (default: 1)
    pub train_ring_weight: f64,
    /// Where the threat weight starts: it moves linearly from this to `train_threat_weight`
    /// over the first `train_threat_schedule_rounds` rounds, then stays there, so that a team
    /// can find blocking before the ring weighs as much again. Measured with six bodyguards
    /// from ×6 to ×1 (docs/results/notes.md, hypothesis 64): the local critic's team returns
    /// to the ring and the global critic's lags behind it, with no more blocking than a
    /// constant weight gives. Needs `train_threat_schedule_rounds`. (default: none, the
    /// weight is `train_threat_weight` from the first round)
    pub train_threat_weight_initial: Option<f64>,
    /// Rounds over which the threat weight moves from `train_threat_weight_initial` to
    /// `train_threat_weight`; 0: no schedule. (default: 0)
    pub train_threat_schedule_rounds: u64,
    /// Twin critics (TD3's clipped double Q, as MATD3 does it for MADDPG): a second critic per
    /// agent, trained on the same target, which is taken from whichever of the two target
    /// critics values the next step lower. The actor follows the first critic. Counters the
    /// critic's overestimation. (default: false)
    pub twin_critics: bool,
    /// n-step targets: `y = Σ_{k<n} γ^k r_{t+k} + γ^n Q'(o_{t+n}, a'_{t+n})`, the steps
    /// followed through the replay's links within the sample's episode (shorter where the
    /// episode ended: a terminal bootstraps nothing, a truncation from its last observation).
    /// The steps are the behaviour policy's, uncorrected (as Ape-X and D4PG use them): less
    /// bias from the bootstrap, which near `shield` is most of the critic's error, for some
    /// off-policy error. Each step's reward is split and reweighted as the one step's is.
    /// (default: 1, the reference's one-step target)
    pub n_step: usize,
    /// Prioritised replay's α (Schaul et al. 2016, proportional): minibatches draw each
    /// transition in proportion to `(|TD error| + ε)^α`, its error at its last draw (the mean
    /// over the agents' critics), new ones at the largest priority so far; 0 draws uniformly,
    /// as the reference does. The threat term is rare and small, so a uniform minibatch holds
    /// few of the steps where the critic is most wrong about it. Not with the deep-sets critic;
    /// a resumed run restarts every priority at the largest (`priority.rs`). (default: 0)
    pub prioritised_replay_alpha: f64,
    /// Prioritised replay's β: the critic loss weighs each sample by `(len · P(i))^−β`, the
    /// largest in the minibatch 1, undoing the draw's bias in full at 1. (default: 0.4,
    /// Schaul et al.'s start)
    pub prioritised_replay_beta: f64,
    /// Weight of each bodyguard's own share of the protection in the reward it trains on: how
    /// much higher the residual threat would be without its disc (`blocking.rs`, a difference
    /// reward), added to its own term. The team threat is mostly what bystanders do on their
    /// own; this is the part one bodyguard's position changes, without that noise. (default: 0)
    pub train_blocking_weight: f64,
    /// Width over which the trained reward's steps are smoothed (0: not smoothed). The paper's
    /// reward is a step function of the bodyguards' positions: a disc blocks a line of sight
    /// or does not, a bodyguard is in its ring or is not. So the return's slope in a
    /// bodyguard's movement is zero almost everywhere and a jump where it is not (`learner
    /// critic-slope`), and no critic's slope in the action generalises. Smoothed, each disc
    /// blocks by `σ((size − gap)/width)` (`blocking.rs`), and the ring term is
    /// `−σ((ring_min − d)/width) − σ((d − ring_max)/width)`, both read off the next
    /// observation. (default: 0)
    pub train_smoothing: f64,
    /// The learning rate falls linearly from `lr` to `lr_final` over the first
    /// `lr_decay_rounds` rounds, then stays there: large steps find the ring, small ones refine
    /// what is worth a few hundredths per step. 0 rounds: constant `lr`. (default: 0)
    pub lr_decay_rounds: u64,
    /// Where the decay ends. (default: 0.001)
    pub lr_final: f64,
    /// Weight of behaviour cloning in the actor loss: `cloning_weight · mean Σ (π(o) − a)²`
    /// over a minibatch of demonstrations (`[learner] demonstration_episodes`), `π(o)` the
    /// noiseless softmax that evaluation plays. The policy gradient alone does not leave the
    /// ring (docs/results/notes.md): the demonstrations put the actor where protection is, and
    /// the critic then judges from there (learning from demonstrations, Nair et al. 2018).
    /// (default: 0)
    pub cloning_weight: f64,
    /// The cloning term's weight on the movement, relative to the utterance's (1 = both at
    /// `cloning_weight`). A residual actor (`[policy] residual`) that clones its movement adds
    /// nothing to `shield`; at 0 its movement is the policy gradient's alone while its
    /// utterance still learns shield's silence, which the speaking penalty (0.01 a step) is too
    /// faint a signal to teach. (default: 1)
    pub cloning_movement_weight: f64,
    /// The Q-filter (Nair et al. 2018): the cloning term counts only on the demonstrations
    /// where the critic values the demonstrated action above the actor's own (agent i's action
    /// swapped, the others' as demonstrated), so the actor may leave the teacher only where
    /// its critic prefers where it went. Off in pretraining, where the critic knows nothing;
    /// with `twin_critics`, the first critic judges, the one the policy gradient follows. On
    /// `configs/mall.toml` it changed nothing, and with `cloning_movement_weight = 0.01` it
    /// made the team worse (docs/results/notes.md, hypothesis 10). (default: false)
    pub cloning_q_filter: bool,
    /// Demonstrations per cloning minibatch. Smaller is cheaper and clones worse: on
    /// `configs/mall.toml`, 256 cost 0.09 of return against 1024 (seeds 1, 2). (default: 1024)
    pub cloning_batch_size: usize,
    /// The cloning weight falls linearly to 0 over this many rounds; 0: it stays. (default: 0)
    pub cloning_decay_rounds: u64,
    /// Rounds of cloning alone (the actor only, on demonstrations) before the first update
    /// round. (default: 0)
    pub cloning_pretrain_rounds: u64,
    /// Adam learning rate of those rounds. (default: 0.001)
    pub cloning_pretrain_lr: f64,
    /// Each cloning minibatch is spread over the square's eight symmetries (quarter turns and
    /// mirrors of the whole scene, `symmetry.rs`): `shield` decides from relative geometry, so
    /// a turned demonstration is as true as the original (not so for `circle`, whose fixed
    /// formation does not turn). On `configs/mall.toml` it gained nothing over twelve seeds
    /// and one seed collapsed (docs/results/notes.md, hypothesis 7). (default: false)
    pub cloning_symmetries: bool,
    /// The policy a run delivers (`policy.bin`) is the target actors, the Polyak average of
    /// the online ones over roughly the last 1/τ rounds, instead of the online actors of the
    /// last round; actors still explore with the online ones. A round moves the online actor
    /// by the policy gradient of one minibatch, so where training stops is partly luck. On
    /// `configs/mall.toml` (7 seeds, the same trainings) the average halved the spread between
    /// seeds (return s.d. 0.067 to 0.032) and moved the means by −0.021 ± 0.041 residual threat
    /// and +0.044 ± 0.047 return (docs/results/notes.md, hypothesis 5). (default: false)
    pub export_target_actor: bool,
}

impl Default for MaddpgConfig {
    fn default() -> Self {
        Self {
            critic: CriticKind::Global,
            actor_hidden: vec![64, 64],
            residual: false,
            goal_frame: false,
            critic_hidden: vec![64, 64],
            critic_architecture: CriticArchitecture::Mlp,
            critic_action: CriticAction::Whole,
            teammate_actions: TeammateActions::Replayed,
            teammate_velocities: false,
            decoy_teammates: false,
            teammate_observations: TeammateObservations::Whole,
            lr: 0.01,
            adam_betas: [0.9, 0.999],
            adam_eps: 1e-8,
            gamma: 0.95,
            tau: 0.01,
            batch_size: 1024,
            replay_capacity: 1_000_000,
            warmup_transitions: 1024 * 25,
            env_steps_per_round: 100,
            grad_clip: 0.5,
            logits_l2: 1e-3,
            gumbel_temperature: 1.0,
            reward_heads: false,
            own_term_critic: OwnTermCritic::Same,
            share_parameters: false,
            train_threat_weight: 1.0,
            train_ring_weight: 1.0,
            train_threat_weight_initial: None,
            train_threat_schedule_rounds: 0,
            twin_critics: false,
            n_step: 1,
            prioritised_replay_alpha: 0.0,
            prioritised_replay_beta: 0.4,
            train_blocking_weight: 0.0,
            train_smoothing: 0.0,
            lr_decay_rounds: 0,
            lr_final: 0.001,
            cloning_weight: 0.0,
            cloning_batch_size: 1024,
            cloning_decay_rounds: 0,
            cloning_pretrain_rounds: 0,
            cloning_pretrain_lr: 0.001,
            cloning_movement_weight: 1.0,
            cloning_q_filter: false,
            cloning_symmetries: false,
            export_target_actor: false,
        }
    }
}

impl MaddpgConfig {
    /// How a critic reads the team's observations.
    fn team_view(&self) -> TeamView {
        match self.critic {
            CriticKind::Local if self.teammate_velocities => TeamView::OwnAndTeammateVelocities,
            CriticKind::Local => TeamView::Own,
            // Every critic its own input, its agent's first (a column order of the joint one),
            // so that the teammates' blocks can be swapped for another sample's.
            CriticKind::Global if self.decoy_teammates => TeamView::RotatedDecoys,
            // Every critic its own input, so that each can have its own columns hidden or replaced.
            CriticKind::Global if self.teammate_observations != TeammateObservations::Whole => {
                TeamView::Rotated
            }
            // One network serves every bodyguard: it must find its own agent in the same inputs.
            CriticKind::Global if self.share_parameters => TeamView::Rotated,
            CriticKind::Global => TeamView::Joint,
        }
    }

    /// How a critic reads the team's actions: as it reads their observations, or its own
    /// agent's alone (`teammate_actions = "unread"`, and every local critic).
    fn action_view(&self) -> TeamView {
        match (self.teammate_actions, self.team_view()) {
            (TeammateActions::Unread, _) | (_, TeamView::OwnAndTeammateVelocities) => TeamView::Own,
            (_, view) => view,
        }
    }

    /// Reads `[maddpg]` (unknown keys refused) and `[policy] hidden`, and validates them.
    pub fn from_config(config: &Config) -> anyhow::Result<MaddpgConfig> {
        let mut hp: MaddpgConfig = toml::Value::Table(config.maddpg.clone())
            .try_into()
            .map_err(|e: toml::de::Error| anyhow!("[maddpg]: {}", e.message().trim().replace('\n', " ")))?;
        hp.actor_hidden = config.policy.hidden.clone();
        hp.residual = config.policy.residual;
        hp.goal_frame = config.policy.goal_frame;
        hp.validate()?;
        Ok(hp)
    }

    /// What `validate` cannot check alone: the keys that need something of the scenario.
    pub fn validate_for(&self, scenario: &Scenario) -> anyhow::Result<()> {
        scenario.residual_advice_at(self.residual)?;
        ensure!(
            self.critic_action != CriticAction::Correction || self.residual,
            "maddpg.critic_action = \"correction\" needs [policy] residual: there is no advice to take off"
        );
        let extra_columns = scenario.observation.threat_features || scenario.observation.closing_speeds;
        ensure!(
            self.critic_architecture != CriticArchitecture::DeepSets || !extra_columns,
            "maddpg.critic_architecture = \"deep-sets\" does not read threat_features or closing_speeds: turn them off"
        );
        // Both redo the team's threat from each bodyguard's observed crowd, which leaves out
        // bystanders near the VIP when each observes only the ones nearest itself.
        let crowd_in_part = scenario.observation.nearest_to == NearestTo::Bodyguard
            && scenario.observation.nearest_bystanders < scenario.bystanders;
        ensure!(
            !(crowd_in_part && (self.train_blocking_weight > 0.0 || self.train_smoothing > 0.0)),
            "maddpg.train_blocking_weight and train_smoothing read the threat off each bodyguard's observed crowd: \
             with nearest_to = \"bodyguard\" observe all the bystanders"
        );
        ensure!(
            !(self.cloning_symmetries && self.goal_frame),
            "maddpg.cloning_symmetries with [policy] goal_frame: the frame turns every copy back, use one or the other"
        );
        ensure!(
            !(self.cloning_symmetries && scenario.observation.shield_advice),
            "maddpg.cloning_symmetries has not been measured with shield_advice: use one or the other"
        );
        let observation = &scenario.observation;
        ensure!(
            !self.teammate_observations.reads_teammates()
                || (observation.teammates && !observation.shield_advice && observation.nearest_to == NearestTo::Vip),
            "maddpg.teammate_observations = {:?} needs teammates = true, shield_advice = false and \
             nearest_to = \"vip\": otherwise a teammate's observation holds more than its own agent's determines",
            self.teammate_observations.name()
        );
        Ok(())
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        let positive = [
            ("lr", self.lr),
            ("lr_final", self.lr_final),
            ("cloning_pretrain_lr", self.cloning_pretrain_lr),
            ("adam_eps", self.adam_eps),
            ("grad_clip", self.grad_clip),
        ];
        for (key, v) in positive.into_iter().chain([("gumbel_temperature", self.gumbel_temperature)]) {
            ensure!(v.is_finite() && v > 0.0, "maddpg.{key} must be a positive number, got {v}");
        }
        for (key, v) in [
            ("train_threat_weight", self.train_threat_weight),
            ("train_ring_weight", self.train_ring_weight),
            ("train_threat_weight_initial", self.train_threat_weight_initial.unwrap_or(0.0)),
            ("train_blocking_weight", self.train_blocking_weight),
            ("train_smoothing", self.train_smoothing),
            ("cloning_weight", self.cloning_weight),
            ("cloning_movement_weight", self.cloning_movement_weight),
        ] {
            ensure!(v.is_finite() && v >= 0.0, "maddpg.{key} must be zero or positive, got {v}");
        }
        ensure!(
            self.train_threat_weight_initial.is_some() == (self.train_threat_schedule_rounds > 0),
            "maddpg.train_threat_weight_initial and train_threat_schedule_rounds go together: set both or neither"
        );
        for (key, v) in [("adam_betas[0]", self.adam_betas[0]), ("adam_betas[1]", self.adam_betas[1])] {
            ensure!((0.0..1.0).contains(&v), "maddpg.{key} must be in [0, 1), got {v}");
        }
        ensure!((0.0..=1.0).contains(&self.gamma), "maddpg.gamma must be in [0, 1], got {}", self.gamma);
        ensure!(
            self.critic_architecture == CriticArchitecture::Mlp
                || !(self.twin_critics || self.cloning_q_filter),
            "maddpg.critic_architecture = \"deep-sets\" has no twin critics and no Q-filter yet"
        );
        ensure!(
            self.critic_architecture == CriticArchitecture::Mlp
                || self.teammate_actions != TeammateActions::Differentiated
                || self.critic == CriticKind::Local,
            "maddpg.teammate_actions = \"differentiated\" is not written for a global deep-sets critic: use \"current\""
        );
        ensure!(
            self.critic_architecture == CriticArchitecture::Mlp || self.teammate_actions != TeammateActions::Unread,
            "maddpg.teammate_actions = \"unread\" is not written for the deep-sets critic: use critic_architecture = \"mlp\""
        );
        ensure!(
            !self.teammate_velocities
                || (self.critic == CriticKind::Local && self.critic_architecture == CriticArchitecture::Mlp),
            "maddpg.teammate_velocities is for a local MLP critic: a global critic reads every teammate's observation already"
        );
        ensure!(
            !self.decoy_teammates
                || (self.critic == CriticKind::Global
                    && self.critic_architecture == CriticArchitecture::Mlp
                    && self.teammate_actions == TeammateActions::Replayed),
            "maddpg.decoy_teammates is for a global MLP critic with the replayed teammates' actions"
        );
        ensure!(
            self.teammate_observations == TeammateObservations::Whole
                || (self.critic == CriticKind::Global
                    && self.critic_architecture == CriticArchitecture::Mlp
                    && matches!(self.teammate_actions, TeammateActions::Replayed | TeammateActions::Unread)
                    && !self.decoy_teammates),
            "maddpg.teammate_observations is for a global MLP critic with the teammates' actions replayed or unread, and no decoys"
        );
        ensure!(
            self.own_term_critic == OwnTermCritic::Same
                || !(self.reward_heads
                    || self.twin_critics
                    || self.cloning_q_filter
                    || self.prioritised_replay_alpha > 0.0),
            "maddpg.own_term_critic = \"local\" is not written with reward_heads, twin_critics, cloning_q_filter \
             or prioritised replay: turn them off"
        );
        for (key, v) in [
            ("prioritised_replay_alpha", self.prioritised_replay_alpha),
            ("prioritised_replay_beta", self.prioritised_replay_beta),
        ] {
            ensure!((0.0..=1.0).contains(&v), "maddpg.{key} must be in [0, 1], got {v}");
        }
        ensure!(
            self.critic_architecture == CriticArchitecture::Mlp || self.prioritised_replay_alpha == 0.0,
            "maddpg.critic_architecture = \"deep-sets\" has no prioritised replay yet"
        );
        ensure!(
            self.critic_action == CriticAction::Whole || !self.cloning_q_filter,
            "maddpg.critic_action other than \"whole\" has no Q-filter yet: use one or the other"
        );
        ensure!(
            !self.cloning_q_filter || self.cloning_weight > 0.0,
            "maddpg.cloning_q_filter filters the cloning term: it needs cloning_weight > 0"
        );
        ensure!(self.tau > 0.0 && self.tau <= 1.0, "maddpg.tau must be in (0, 1], got {}", self.tau);
        ensure!(
            self.logits_l2.is_finite() && self.logits_l2 >= 0.0,
            "maddpg.logits_l2 must be zero or positive"
        );
        for (key, v) in [
            ("batch_size", self.batch_size),
            ("replay_capacity", self.replay_capacity),
            ("cloning_batch_size", self.cloning_batch_size),
        ] {
            ensure!(v > 0, "maddpg.{key} must be at least 1");
        }
        ensure!(self.env_steps_per_round > 0, "maddpg.env_steps_per_round must be at least 1");
        ensure!(self.n_step > 0, "maddpg.n_step must be at least 1 (1 is the one-step target)");
        ensure!(
            self.warmup_transitions <= self.replay_capacity,
            "maddpg.warmup_transitions ({}) exceeds maddpg.replay_capacity ({}): learning would never start",
            self.warmup_transitions,
            self.replay_capacity
        );
        for (key, hidden) in
            [("maddpg.critic_hidden", &self.critic_hidden), ("policy.hidden", &self.actor_hidden)]
        {
            ensure!(
                !hidden.is_empty() && !hidden.contains(&0),
                "{key} must list non-zero widths, got {hidden:?}"
            );
        }
        Ok(())
    }
}

// ------------------------------------------------------------------------------------------
// 2. Networks: per agent an actor `o_i → 64 → 64 → logits` and a critic
//    `(o, a) → 64 → 64 → Q`, ReLU between, each with a target copy (`stack.rs`).
// ------------------------------------------------------------------------------------------

/// Per-agent figures of one round, for the learner's metrics (`losses/*`).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RoundStats {
    pub critic_loss: Vec<f32>,
    pub actor_loss: Vec<f32>,
    /// Mean Q of the batch's own actions, before the critic step.
    pub q_mean: Vec<f32>,
}

/// Wall time of each stage of the last round (exact on CPU, where tch runs synchronously;
/// on CUDA they time kernel launches unless the device is synchronised).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    pub sample: Duration,
    /// Drawing the round's uniform variates (the Gumbel noise is made from them on the device).
    pub noise: Duration,
    /// Target actors, target critics and `y`.
    pub critic_target: Duration,
    pub critic_forward_backward: Duration,
    /// Clipping and Adam.
    pub critic_step: Duration,
    pub actor_forward_backward: Duration,
    pub actor_step: Duration,
    pub target_update: Duration,
}

/// An actor stack's forward pass and its logits in the world's frame (`Maddpg::actor_forward`).
struct ActorPass {
    pass: Pass,
    logits: Tensor,
    /// With `goal_frame`: each sample's symmetry, `[S·A, B/S]`.
    turns: Option<Tensor>,
}

/// Every agent's actor and critic, their targets and optimisers. The round's random draws
/// (minibatch indices, Gumbel noise) come from streams seeded by `(seed, round)`, so the round
/// counter is the whole random state a checkpoint needs.
pub struct Maddpg {
    pub(crate) hp: MaddpgConfig,
    pub(crate) seed: u64,
    pub(crate) agents: usize,
    pub(crate) act_dim: usize,
    /// Soft one-hot groups of an action: movement choices, then utterance symbols.
    action_groups: Vec<i64>,
    /// The paper's reward, to split a stored reward into its terms (`reward_terms`).
    pub(crate) reward: Reward,
    /// What `train_blocking_weight` needs to redo the threat from an observation.
    geometry: ThreatGeometry,
    /// The cloning term's comparison of actions (`cloning_projection`), made once.
    cloning_projection: Tensor,
    /// With `cloning_symmetries`.
    symmetries: Option<Symmetries>,
    /// With `residual`: the observation column of the advice the actors' movement adds to.
    advice_at: Option<i64>,
    /// With `goal_frame`.
    goal_frame: Option<TurnedFrame>,
    /// With `critic_architecture = "deep-sets"`: what its critics read.
    crowd: Option<CrowdView>,
    /// What `teammate_observations` does to a global critic's teammates' observations.
    teammate_blocks: TeammateBlocks,
    pub(crate) device: Device,
    pub(crate) actors: Nets,
    pub(crate) critics: Nets,
    /// The second critics, with `twin_critics`.
    pub(crate) twin: Option<Nets>,
    /// The local critics of the own term, with `own_term_critic = "local"`.
    pub(crate) own_term: Option<Nets>,
    pub(crate) rounds: u64,
    /// Batch slices of the stack (see `Stacking`); `None` picks them from the thread count.
    pub(crate) slices: Option<i64>,
    /// With `prioritised_replay_alpha`: made at the first round, for the replay it is given.
    priorities: Option<Priorities>,
    pub timings: Timings,
}

impl Maddpg {
    /// Fresh networks for `scenario`'s team, seeded by `seed` (the run seed: two learners with
    /// the same seed and config are identical), on `device`. Also tunes the process's allocator
    /// for libtorch (`alloc::keep_freed_memory`), worth 8% of a CPU round.
    pub fn new(hp: &MaddpgConfig, scenario: &Scenario, seed: u64, device: Device) -> anyhow::Result<Maddpg> {
        hp.validate()?;
        ensure!(
            scenario.bodyguards > 0 && scenario.act_dim() > MOVE_CHOICES,
            "the scenario has no bodyguards to train"
        );
        hp.validate_for(scenario)?;
        let advice_at = scenario.residual_advice_at(hp.residual)?.map(|at| at as i64);
        crate::alloc::keep_freed_memory();
        let (agents, obs_dim, act_dim) = (scenario.bodyguards, scenario.obs_dim(), scenario.act_dim());
        let mut init = Xoshiro256PlusPlus::seed_from_u64(actor::rng::mix_str(seed, "learner/init"));
        let actor_layout = Layout::mlp(agents, &[("obs", obs_dim)], &hp.actor_hidden, act_dim);
        let actors = Nets::new(actor_layout, &mut init, hp, device);
        let obs_in = match hp.team_view() {
            TeamView::Joint | TeamView::Rotated | TeamView::RotatedDecoys => agents * obs_dim,
            TeamView::Own => obs_dim,
            TeamView::OwnAndTeammateVelocities => obs_dim + 2 * (agents - 1),
        };
        let act_in = match hp.action_view() {
            TeamView::Own => act_dim,
            TeamView::Joint | TeamView::Rotated | TeamView::RotatedDecoys => agents * act_dim,
            TeamView::OwnAndTeammateVelocities => unreachable!("an observation view only"),
        };
        let critic_inputs = [("obs", obs_in), ("act", act_in)];
        let heads = if hp.reward_heads { 2 } else { 1 };
        let crowd = match hp.critic_architecture {
            CriticArchitecture::Mlp => None,
            CriticArchitecture::DeepSets => Some(CrowdView::new(scenario, hp.critic == CriticKind::Global)?),
        };
        let critic_layout = match &crowd {
            Some(crowd) => crowd.layout(hp.critic_hidden[0], heads),
            None => Layout::mlp(agents, &critic_inputs, &hp.critic_hidden, heads),
        };
        let twin = hp.twin_critics.then(|| Nets::new(critic_layout.clone(), &mut init, hp, device));
        let critics = Nets::new(critic_layout, &mut init, hp, device);
        // Drawn after every other network, so that a learner without it starts as before.
        let own_term = (hp.own_term_critic == OwnTermCritic::Local).then(|| {
            let layout = Layout::mlp(agents, &[("obs", obs_dim), ("act", act_dim)], &hp.critic_hidden, 1);
            Nets::new(layout, &mut init, hp, device)
        });
        Ok(Maddpg {
            hp: hp.clone(),
            seed,
            agents,
            act_dim,
            action_groups: vec![MOVE_CHOICES as i64, (act_dim - MOVE_CHOICES) as i64],
            reward: scenario.reward.clone(),
            geometry: ThreatGeometry::new(scenario),
            cloning_projection: cloning_projection(act_dim, hp.cloning_movement_weight, device),
            symmetries: hp.cloning_symmetries.then(|| Symmetries::new(scenario, device)),
            advice_at,
            goal_frame: hp.goal_frame.then(|| TurnedFrame::new(scenario, device)),
            crowd,
            teammate_blocks: TeammateBlocks::new(hp.teammate_observations, scenario, device),
            device,
            actors,
            critics,
            twin,
            own_term,
            rounds: 0,
            slices: None,
            priorities: None,
            timings: Timings::default(),
        })
    }

    /// `new` from a whole config file: `[maddpg]`, `[policy]`, `[scenario]` and `run.seed`.
    pub fn from_config(config: &Config, device: Device) -> anyhow::Result<Maddpg> {
        Maddpg::new(&MaddpgConfig::from_config(config)?, &config.scenario, config.run.seed, device)
    }

    pub fn config(&self) -> &MaddpgConfig {
        &self.hp
    }

    /// Update rounds completed.
    pub fn rounds(&self) -> u64 {
        self.rounds
    }

    pub fn device(&self) -> Device {
        self.device
    }

    /// The random stream `name` of the coming round.
    fn stream(&self, name: &str) -> Xoshiro256PlusPlus {
        Xoshiro256PlusPlus::seed_from_u64(actor::rng::mix(actor::rng::mix_str(self.seed, name), self.rounds))
    }

    // --------------------------------------------------------------------------------------
    // 3. The update round.
    // --------------------------------------------------------------------------------------

    /// One full round: sample a minibatch from `replay` and update every agent on it.
    pub fn round(&mut self, replay: &ReplayBuffer) -> anyhow::Result<RoundStats> {
        self.round_with(replay, None)
    }

    /// `round`, with a minibatch of `demonstrations` for the cloning term when it has weight.
    pub fn round_with(
        &mut self,
        replay: &ReplayBuffer,
        demonstrations: Option<&ReplayBuffer>,
    ) -> anyhow::Result<RoundStats> {
        let start = Instant::now();
        let (n, size, device, mut rng) =
            (self.hp.n_step, self.hp.batch_size, self.device, self.stream("learner/replay"));
        let (batch, draw) = match self.prioritised(replay)? {
            Some(priorities) => {
                let draw = priorities.draw(size, replay.len(), &mut rng)?;
                (replay.batch_at(draw.rows.clone(), n, device)?, Some(draw))
            }
            None => (replay.sample_n_step(size, n, &mut rng, device)?, None),
        };
        let demo = match demonstrations.filter(|d| !d.is_empty() && self.cloning_weight() > 0.0) {
            Some(d) => Some(d.sample(
                self.hp.cloning_batch_size,
                &mut self.stream("learner/demonstrations"),
                self.device,
            )?),
            None => None,
        };
        let sample = start.elapsed();
        let weights = draw.as_ref().map(|d| Tensor::from_slice(&d.weights).to_device(self.device));
        let (stats, td_abs) = self.update_weighted(&batch, demo.as_ref(), weights.as_ref());
        if let (Some(priorities), Some(draw)) = (self.priorities.as_mut(), draw) {
            priorities.update(&draw.rows, &Vec::<f32>::try_from(td_abs.to_device(Device::Cpu))?);
        }
        self.timings.sample = sample;
        Ok(stats)
    }

    /// The priorities over `replay`'s slots, brought up to what it holds, with
    /// `prioritised_replay_alpha`; `None` samples uniformly.
    fn prioritised(&mut self, replay: &ReplayBuffer) -> anyhow::Result<Option<&Priorities>> {
        if self.hp.prioritised_replay_alpha == 0.0 {
            return Ok(None);
        }
        if self.priorities.as_ref().is_none_or(|p| p.capacity() != replay.capacity()) {
            let (alpha, beta) = (self.hp.prioritised_replay_alpha, self.hp.prioritised_replay_beta);
            self.priorities = Some(Priorities::new(replay.capacity(), alpha, beta)?);
        }
        let priorities = self.priorities.as_mut().expect("made above");
        priorities.follow(replay);
        Ok(Some(priorities))
    }

    /// `cloning_pretrain_rounds` steps of the actors on cloning alone, each on a fresh
    /// minibatch of `demonstrations`; the target actors are set to the result.
    pub fn pretrain_actors(&mut self, demonstrations: &ReplayBuffer) -> anyhow::Result<()> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(actor::rng::mix_str(self.seed, "learner/pretrain"));
        let rounds = self.hp.cloning_pretrain_rounds;
        self.actors.adam.lr = self.hp.cloning_pretrain_lr;
        for round in 0..rounds {
            let demo = demonstrations.sample(self.hp.cloning_batch_size, &mut rng, self.device)?;
            let st = Stacking::new(self.agents as i64, demo.obs.size()[0], self.device);
            let (grads, loss) = tch::no_grad(|| self.cloning_gradient(&demo, &st, 1.0, false));
            self.actors.apply(&grads, self.hp.grad_clip);
            if round == 0 || (round + 1) % 500 == 0 {
                let loss = loss.mean(Kind::Float).double_value(&[]);
                tracing::info!(
                    round = round + 1,
                    of = rounds,
                    loss = format!("{loss:.4}"),
                    "pretraining the actors"
                );
            }
        }
        self.actors.polyak(1.0);
        Ok(())
    }

    /// Updates every agent on `batch` (and cloning on `demo`), with the round's Gumbel noise.
    pub fn update(&mut self, batch: &Batch, demo: Option<&Batch>) -> RoundStats {
        self.update_weighted(batch, demo, None).0
    }

    /// `update`, each sample's critic loss weighted by `weights` (`[B]`; none: all 1). Also
    /// returns each sample's |TD error| (`[B]`, the mean over agents), what priorities need.
    fn update_weighted(
        &mut self,
        batch: &Batch,
        demo: Option<&Batch>,
        weights: Option<&Tensor>,
    ) -> (RoundStats, Tensor) {
        let start = Instant::now();
        let n = 2 * self.agents * self.act_dim * batch.obs.size()[0] as usize;
        let mut rng = self.stream("learner/gumbel");
        // Uniform in (0, 1), never 0 or 1: (k + ½)/2²³ for a 23-bit k is exact in f32. (With 24
        // bits the largest value rounds to 1.0, and −ln(−ln 1) = +∞ poisons the round.)
        let uniforms: Vec<f32> =
            (0..n).map(|_| ((rng.next_u64() >> 41) as f32 + 0.5) * (1.0 / (1u64 << 23) as f32)).collect();
        let noise = start.elapsed();
        let stats = tch::no_grad(|| self.update_with_noise(batch, demo, weights, &uniforms));
        self.timings.noise = noise;
        stats
    }

    /// The round proper. `uniforms` holds `2 × agents × act_dim × batch` values in (0, 1) for
    /// the Gumbel noise `−ln(−ln u)`, `[agent][action][sample]`: first the target actions', then
    /// the actors' own. `weights` and the result's second part are `update_weighted`'s.
    pub(crate) fn update_with_noise(
        &mut self,
        batch: &Batch,
        demo: Option<&Batch>,
        weights: Option<&Tensor>,
        uniforms: &[f32],
    ) -> (RoundStats, Tensor) {
        let hp = self.hp.clone();
        let lr = self.learning_rate();
        for nets in
            [Some(&mut self.actors), Some(&mut self.critics), self.twin.as_mut(), self.own_term.as_mut()]
                .into_iter()
                .flatten()
        {
            nets.adam.lr = lr;
        }
        let (a, b, u) = (self.agents as i64, batch.obs.size()[0], self.act_dim as i64);
        let st = match self.slices {
            // The crowd critic reads and writes the unsliced layout.
            _ if self.crowd.is_some() => Stacking::unsliced(a, b),
            Some(slices) => Stacking::sliced(a, b, slices),
            None => Stacking::new(a, b, self.device),
        };
        let mut timings = Timings::default();
        let mut clock = Instant::now();
        let mut lap = || {
            let t = clock.elapsed();
            clock = Instant::now();
            t
        };
        let noise = -(-Tensor::from_slice(uniforms).to_device(self.device).view([2, a, u, b]).log()).log();
        // Each agent's own observation and action as the critics read it, `[S·A, dim, B/S]`
        // (see `Stacking`).
        let obs = st.per_agent(&batch.obs);
        let center = self.center(&obs, &st);
        let team_act =
            self.critic_reads_team(&batch.obs, &batch.act, center.as_ref().map(|c| st.sample_major(c)));
        let act = st.per_agent(&team_act);
        let (reward, last, discount) = self.n_step_target(batch);
        let reward = st.per_agent(&reward);
        // With a local critic of the own term, the first critic values the team's term alone.
        let (reward, own_reward) = match &self.own_term {
            Some(_) => (reward.narrow(1, 0, 1), Some(reward.narrow(1, 1, 1))),
            None => (reward, None),
        };
        let (view, action_view) = (self.hp.team_view(), self.hp.action_view());
        let blocks = &self.teammate_blocks;
        let discount = st.per_agent(&discount.view([b, 1, 1]).expand([b, a, 1], false));

        // Critic target, no gradient: y_i = r_i + γ(1 − done)·Q'_i(o', a'_1..a'_N), with the
        // target actions a'_j = gumbel_softmax(target_actor_j(o'_j)) (n-step: the discounted
        // rewards of the steps taken, and γ^k from the last one's o').
        let next_obs = st.per_agent(&last.next_obs);
        let next_logits = self.actor_forward(&self.actors.target_views, &next_obs, &st).logits;
        let next_center = (hp.critic_action == CriticAction::Deviation)
            .then(|| self.plus_advice(self.softmax_groups(&next_logits, 1.0), &next_obs));
        let next_soft = self.gumbel_softmax(&next_logits, &st.columns(&noise.get(0)));
        let next_act = self.critic_reads(next_soft, &next_obs, next_center.as_ref());
        let next_inputs = || {
            vec![
                view.observations(&st, blocks, Some(&last.next_obs), &next_obs),
                action_view.input(&st, None, &next_act),
            ]
        };
        let mut next_q = match &self.crowd {
            Some(crowd) => crowd.q(&self.critics.target_views, &last.next_obs, &next_act),
            None => forward(&self.critics.target_views, next_inputs(), &st).out,
        };
        if let Some(twin) = &self.twin {
            // The pessimistic target critic, chosen per sample on its whole Q (all heads).
            let other = forward(&twin.target_views, next_inputs(), &st).out;
            let sum = |q: &Tensor| q.sum_dim_intlist(&[1i64][..], true, Kind::Float);
            next_q = other.where_self(&sum(&other).lt_tensor(&sum(&next_q)), &next_q);
        }
        let own_y = self.own_term.as_ref().zip(own_reward).map(|(own_term, own_reward)| {
            let next_q = forward(&own_term.target_views, own_inputs(&next_obs, &next_act), &st).out;
            own_reward + &discount * next_q
        });
        let y = reward + discount * next_q;
        timings.critic_target = lap();

        // Critic: minimise mean(w·(Q_i(o, a_1..a_N) − y_i)²), a_j the batch's actions, w the
        // prioritised draw's importance weights (1 for a uniform one).
        let scale = 2.0 / b as f64;
        let scale = match weights {
            Some(w) => st.per_agent(&w.view([b, 1, 1]).expand([b, a, 1], false)) * scale,
            None => Tensor::from(scale).to_device(self.device),
        };
        let critic_inputs = || {
            vec![
                view.observations(&st, blocks, Some(&batch.obs), &obs),
                action_view.input(&st, Some(&team_act), &act),
            ]
        };
        let (q, grads) = match &self.crowd {
            Some(crowd) => crowd.fit(&self.critics.views, (&batch.obs, &team_act), &y),
            None => {
                let pass = forward(&self.critics.views, critic_inputs(), &st);
                let d_q = (&pass.out - &y) * &scale;
                (pass.out.shallow_clone(), backward(&self.critics.views, &pass, d_q, &st, true, None).0)
            }
        };
        let td = &q - &y;
        let td_abs = st.sample_major(&td.sum_dim_intlist(&[1i64][..], true, Kind::Float)).abs().mean_dim(
            &[1i64, 2][..],
            false,
            Kind::Float,
        );
        // Summed over heads: the loss of each head, and Q itself, is the sum of its terms'.
        let heads = q.size()[1] as f64;
        let mut critic_loss = st.agent_mean(&td.square()) * heads;
        let mut q_mean = st.agent_mean(&q) * heads;
        timings.critic_forward_backward = lap();
        self.critics.apply(&grads, hp.grad_clip);
        if let Some(twin) = &mut self.twin {
            let pass = forward(&twin.views, critic_inputs(), &st);
            let (grads, _) = backward(&twin.views, &pass, (&pass.out - &y) * &scale, &st, true, None);
            twin.apply(&grads, hp.grad_clip);
        }
        // The loss and Q reported are the two critics' summed, as over reward heads.
        if let (Some(own_term), Some(own_y)) = (&mut self.own_term, &own_y) {
            let pass = forward(&own_term.views, own_inputs(&obs, &act), &st);
            let own_td = &pass.out - own_y;
            let (grads, _) = backward(&own_term.views, &pass, &own_td * &scale, &st, true, None);
            own_term.apply(&grads, hp.grad_clip);
            critic_loss += st.agent_mean(&own_td.square());
            q_mean += st.agent_mean(&pass.out);
        }
        timings.critic_step = lap();

        // Actor: a_i = gumbel_softmax(actor_i(o_i)) (plus the advice, residual; a constant, so
        // the backward below is the same), the other agents' actions from the batch or, with
        // `teammate_actions = "current"`, their own a_j of this pass, held fixed;
        // minimise −mean(Q_i(o, a_1..a_i..a_N)) + logits_l2·mean(logits_i²), on the updated critic.
        // With "differentiated" a global critic's a_j are not held: −Σ_i mean(Q_i(o, a_1..a_N)).
        let actor_pass = self.actor_forward(&self.actors.views, &obs, &st);
        let logits = &actor_pass.logits;
        let soft_own = self.gumbel_softmax(logits, &st.columns(&noise.get(1)));
        let own = self.critic_reads(soft_own.shallow_clone(), &obs, center.as_ref());
        // Detached: the teammates' actions are held fixed. The hand-written backward builds no
        // graph, so this only says so for any pass that might. ("differentiated" takes this
        // arm only for a local critic, which reads no teammate; a global one does not hold
        // them, `team_action_gradient` below.)
        let (pg_team_act, pg_act) = match hp.teammate_actions {
            // "unread" reads agent i's action alone, which `own` replaces.
            TeammateActions::Replayed | TeammateActions::Unread => (team_act, act),
            TeammateActions::Current | TeammateActions::Differentiated => {
                let fixed = own.detach();
                (st.sample_major(&fixed), fixed)
            }
        };
        let team = (&batch.obs, &pg_team_act);
        let differentiated =
            hp.teammate_actions == TeammateActions::Differentiated && hp.critic == CriticKind::Global;
        let (q_own, d_own) = match &self.crowd {
            Some(crowd) => crowd.own_action_gradient(&self.critics.views, team, &own),
            None if differentiated => self.team_action_gradient(&st, &obs, &own, b),
            None => {
                let (critic_params, inputs, own_input) =
                    self.critic_with_own_action(&st, team, &obs, &pg_act, &own);
                let q_pass = forward(&critic_params, inputs, &st);
                let d_q = q_pass.out.full_like(-1.0 / b as f64);
                let d_own =
                    backward(&critic_params, &q_pass, d_q, &st, false, Some(own_input)).1.expect("asked for");
                (q_pass.out, d_own)
            }
        };
        // The own term's local critic adds its slope in the bodyguard's own action.
        let (q_own, d_own) = match &self.own_term {
            Some(own_term) => {
                let pass = forward(&own_term.views, own_inputs(&obs, &own), &st);
                let d_q = pass.out.full_like(-1.0 / b as f64);
                let d = backward(&own_term.views, &pass, d_q, &st, false, Some(1)).1.expect("asked for");
                (q_own + pass.out, d_own + d)
            }
            None => (q_own, d_own),
        };
        let actor_loss = -st.agent_mean(&q_own) * heads + hp.logits_l2 * st.agent_mean(&logits.square());
        let d_logits =
            self.gumbel_softmax_backward(&soft_own, &d_own) + logits * (2.0 * hp.logits_l2 / (b * u) as f64);
        let mut grads = self.actor_backward(&actor_pass, d_logits, &st);
        let mut cloning_loss = Tensor::zeros([a], (Kind::Float, self.device));
        if let Some(demo) = demo.filter(|_| self.cloning_weight() > 0.0) {
            let demo_st = Stacking::new(a, demo.obs.size()[0], self.device);
            let (cloning, loss) =
                self.cloning_gradient(demo, &demo_st, self.cloning_weight(), hp.cloning_q_filter);
            for (g, c) in grads.iter_mut().zip(cloning) {
                *g += c;
            }
            cloning_loss = loss;
        }
        let actor_loss = actor_loss + &cloning_loss;
        timings.actor_forward_backward = lap();
        self.actors.apply(&grads, hp.grad_clip);
        timings.actor_step = lap();

        // The targets follow the online networks.
        self.actors.polyak(hp.tau);
        self.critics.polyak(hp.tau);
        for nets in [self.twin.as_mut(), self.own_term.as_mut()].into_iter().flatten() {
            nets.polyak(hp.tau);
        }
        timings.target_update = lap();

        self.rounds += 1;
        self.timings = timings;
        let stats = Tensor::stack(&[critic_loss, actor_loss, q_mean], 0).to_device(Device::Cpu);
        let stats = Vec::<f32>::try_from(stats.flatten(0, -1)).expect("f32 stats");
        let n = self.agents;
        let stats = RoundStats {
            critic_loss: stats[..n].to_vec(),
            actor_loss: stats[n..2 * n].to_vec(),
            q_mean: stats[2 * n..].to_vec(),
        };
        (stats, td_abs)
    }

    /// One actor step along slopes of the return measured in the world (`slope_follow`):
    /// minimise `−Σ(slope · soft(actor(o)))/measured + hold · mean‖P·(soft − stay)‖²`, where
    /// `slope` (`[N, A, act_dim]`, zero where a bodyguard was not measured) is `∂R/∂a`,
    /// `measured` the number of measured rows, and `stay` the residual's zero correction (no
    /// movement, silence; `P` is the cloning term's). Returns the two terms before the step.
    pub fn follow_slopes(
        &mut self,
        obs: &Tensor,
        slope: &Tensor,
        measured: i64,
        hold: f64,
        lr: f64,
    ) -> (f64, f64) {
        let (a, n) = (self.agents as i64, obs.size()[0]);
        let st = Stacking::unsliced(a, n);
        let obs = st.per_agent(&obs.to_device(self.device));
        let slope = st.per_agent(&slope.to_device(self.device)) / measured.max(1) as f64;
        let pass = self.actor_forward(&self.actors.views, &obs, &st);
        let soft = self.softmax_groups(&pass.logits, 1.0);
        let surrogate = -(&soft * &slope).sum(Kind::Float).double_value(&[]);
        let stay = soft.zeros_like();
        let _ = stay.narrow(1, MOVE_CHOICES as i64, 1).fill_(1.0);
        let error = self.cloning_projection.matmul(&(&soft - stay));
        let samples = (n * a) as f64;
        let hold_loss = error.square().sum(Kind::Float).double_value(&[]) * hold / samples;
        let d_soft = -slope + self.cloning_projection.transpose(0, 1).matmul(&error) * (2.0 * hold / samples);
        let d_logits = self.softmax_backward(&soft, &d_soft, 1.0);
        let grads = self.actor_backward(&pass, d_logits, &st);
        self.actors.adam.lr = lr;
        self.actors.apply(&grads, self.hp.grad_clip);
        (surrogate, hold_loss)
    }

    /// This round's weight of the cloning term (`cloning_decay_rounds`).
    pub fn cloning_weight(&self) -> f64 {
        let hp = &self.hp;
        if hp.cloning_decay_rounds == 0 {
            return hp.cloning_weight;
        }
        hp.cloning_weight * (1.0 - self.rounds as f64 / hp.cloning_decay_rounds as f64).max(0.0)
    }

    /// The actors' gradient of `weight · mean_samples ‖P·(softmax(actor(o)) − a)‖²` on
    /// demonstrations `(o, a)`, and that loss per agent (`[A]`). `P` (`cloning_projection`)
    /// compares movements by the force they make, not by their soft one-hot: a scripted team
    /// writes a force as `(1 − |x| − |y|, x⁺, x⁻, y⁺, y⁻)`, with zeros a softmax never reaches,
    /// and matching those would spend the actor on a distinction the world never sees.
    /// With `q_filter`, only the demonstrations `cloning_q_filter` keeps count.
    fn cloning_gradient(
        &self,
        demo: &Batch,
        st: &Stacking,
        weight: f64,
        q_filter: bool,
    ) -> (Vec<Tensor>, Tensor) {
        let b = demo.obs.size()[0];
        let spread = self.symmetries.as_ref().map(|s| s.spread(demo));
        let (obs_sm, act_sm) = spread.as_ref().map_or((&demo.obs, &demo.act), |(o, a)| (o, a));
        let (obs, demonstrated) = (st.per_agent(obs_sm), st.per_agent(act_sm));
        // A residual actor's own part is what the demonstration adds to the advice.
        let target = match self.advice(&obs) {
            Some(advice) => &demonstrated - advice,
            None => demonstrated.shallow_clone(),
        };
        let pass = self.actor_forward(&self.actors.views, &obs, st);
        let soft = self.softmax_groups(&pass.logits, 1.0);
        let projection = &self.cloning_projection;
        let mut error = projection.matmul(&(&soft - target));
        if q_filter {
            let own = self.plus_advice(soft.shallow_clone(), &obs);
            let kept = self.demonstration_preferred(st, (obs_sm, act_sm), &obs, &demonstrated, &own);
            if self.rounds.is_multiple_of(1000) {
                let kept = format!("{:.3}", kept.mean(Kind::Float).double_value(&[]));
                tracing::info!(
                    round = self.rounds,
                    kept,
                    "the Q-filter keeps this share of the demonstrations"
                );
            }
            error *= kept;
        }
        let loss = st.agent_mean(&error.square().sum_dim_intlist(&[1i64][..], true, Kind::Float)) * weight;
        let d_soft = projection.transpose(0, 1).matmul(&error) * (2.0 * weight / b as f64);
        let d_logits = self.softmax_backward(&soft, &d_soft, 1.0);
        (self.actor_backward(&pass, d_logits, st), loss)
    }

    /// The critics' inputs for `Q_i(o, a_1..own_i..a_N)`: the given team's observations and
    /// actions (sample-major `team`, and per agent `obs`, `act`: the replay's, demonstrated, or
    /// the actors' own with `teammate_actions = "current"`) with agent i's action swapped for
    /// `own_i`. Returns the critics' parameters as that pass reads them, its inputs, and the
    /// index of the input that carries `own` (for `backward`'s input gradient).
    fn critic_with_own_action(
        &self,
        st: &Stacking,
        team: (&Tensor, &Tensor),
        obs: &Tensor,
        act: &Tensor,
        own: &Tensor,
    ) -> (Vec<Tensor>, Vec<Input>, usize) {
        let (a, u) = (self.agents as i64, self.act_dim as i64);
        let view = self.hp.team_view();
        let mut critic_params: Vec<Tensor> = self.critics.views.iter().map(Tensor::shallow_clone).collect();
        let obs_input = view.observations(st, &self.teammate_blocks, Some(team.0), obs);
        match self.hp.action_view() {
            // Q_i's first layer on (…, a_i, …) is its first layer on the given joint action
            // plus W_i·(a_i − a_i^given), W_i being the columns that read agent i's action
            // (a rotated critic reads its own agent's action first). Where the given action
            // is `own` itself ("current" teammates) the difference is zero and carries only
            // the gradient.
            TeamView::Joint | TeamView::Rotated | TeamView::RotatedDecoys => {
                let inputs = vec![obs_input, view.input(st, Some(team.1), act), Input::Own(own - act)];
                let own_columns = if view != TeamView::Joint {
                    critic_params[1].narrow(2, 0, u).contiguous()
                } else {
                    own_action_columns(&critic_params[1], a, u)
                };
                critic_params.insert(2, own_columns);
                (critic_params, inputs, 2)
            }
            // A local critic, or a global one that reads its own agent's action alone.
            TeamView::Own => (critic_params, vec![obs_input, Input::Own(own.shallow_clone())], 1),
            TeamView::OwnAndTeammateVelocities => unreachable!("an observation view only"),
        }
    }

    /// A global critic's `Q_i(o, a_1..a_N)` at the team's action `own` (stack layout), and
    /// each agent j's policy gradient through every critic, `Σ_i ∂(−mean_b Q_i)/∂own_j`, in
    /// `own`'s layout (`teammate_actions = "differentiated"`). Summed, not averaged, over
    /// critics: the sum mixer's `Q_tot`, so the Q term weighs up to A times more against
    /// `logits_l2` and the cloning term than in the held round.
    fn team_action_gradient(&self, st: &Stacking, obs: &Tensor, own: &Tensor, b: i64) -> (Tensor, Tensor) {
        let (a, u) = (self.agents as i64, self.act_dim as i64);
        let view = self.hp.team_view();
        let inputs = vec![view.observations(st, &self.teammate_blocks, None, obs), view.input(st, None, own)];
        let pass = forward(&self.critics.views, inputs, st);
        let d_q = pass.out.full_like(-1.0 / b as f64);
        // Every critic's slope in its whole action input, `[S·A, A·u, B/S]`: entry s·A + i
        // holds ∂/∂(its input) of critic i, whose k-th block is agent k's action (joint view)
        // or agent (i + k) mod A's (rotated).
        let d_input = backward(&self.critics.views, &pass, d_q, st, false, Some(1)).1.expect("asked for");
        let (slices, width) = (d_input.size()[0] / a, d_input.size()[2]);
        let blocks = d_input.view([slices, a, a, u, width]);
        // Agent j's blocks in critic order, `[S, A (j), A (i), u, B/S]`: block k = j of every
        // critic in the joint view, k = (j − i) mod A in critic i's rotated one. A gather and a
        // sum rather than an `index_add`, whose atomic adds on CUDA sum in no fixed order.
        let blocks = match view {
            TeamView::Rotated => {
                let block_of: Vec<i64> =
                    (0..a).flat_map(|j| (0..a).map(move |i| i * a + (j - i).rem_euclid(a))).collect();
                let block_of = Tensor::from_slice(&block_of).to_device(self.device);
                blocks
                    .view([slices, a * a, u, width])
                    .index_select(1, &block_of)
                    .view([slices, a, a, u, width])
            }
            _ => blocks.transpose(1, 2),
        };
        let d_own = blocks.sum_dim_intlist(&[2i64][..], false, None::<Kind>);
        (pass.out, d_own.reshape([-1, u, width]))
    }

    /// The Q-filter's mask, `[S·A, 1, B/S]`: 1 where critic i values the demonstrated team
    /// action above the same with agent i's action swapped for `own_i`, 0 elsewhere.
    fn demonstration_preferred(
        &self,
        st: &Stacking,
        team: (&Tensor, &Tensor),
        obs: &Tensor,
        demonstrated: &Tensor,
        own: &Tensor,
    ) -> Tensor {
        let total = |q: Tensor| q.sum_dim_intlist(&[1i64][..], true, Kind::Float);
        let (view, action_view) = (self.hp.team_view(), self.hp.action_view());
        let inputs = vec![
            view.observations(st, &self.teammate_blocks, Some(team.0), obs),
            action_view.input(st, Some(team.1), demonstrated),
        ];
        let q_demonstrated = total(forward(&self.critics.views, inputs, st).out);
        let (params, inputs, _) = self.critic_with_own_action(st, team, obs, demonstrated, own);
        let q_own = total(forward(&params, inputs, st).out);
        q_demonstrated.gt_tensor(&q_own).to_kind(Kind::Float)
    }

    /// With `residual`: the advice in `obs` (per agent, `[S·A, obs_dim, B/S]`) as an action
    /// of the same layout, `(1 − |x| − |y|, x⁺, x⁻, y⁺, y⁻)` then no utterance, as actors add it.
    fn advice(&self, obs: &Tensor) -> Option<Tensor> {
        let at = self.advice_at?;
        let (x, y) = (obs.narrow(1, at, 1), obs.narrow(1, at + 1, 1));
        let stay = 1.0 - x.abs() - y.abs();
        let silence = obs.narrow(1, 0, self.act_dim as i64 - MOVE_CHOICES as i64).zeros_like();
        Some(Tensor::cat(&[stay, x.relu(), (-&x).relu(), y.relu(), (-&y).relu(), silence], 1))
    }

    /// `soft` (an actor's soft one-hot, per agent) as the action it makes from `obs`: itself,
    /// or with `residual` plus the advice.
    fn plus_advice(&self, soft: Tensor, obs: &Tensor) -> Tensor {
        match self.advice(obs) {
            Some(advice) => soft + advice,
            None => soft,
        }
    }

    /// With `critic_action = "deviation"`: the target actor's noise-free action in each
    /// agent's `obs` (stack layout), which the critics' action inputs are taken relative to.
    fn center(&self, obs: &Tensor, st: &Stacking) -> Option<Tensor> {
        (self.hp.critic_action == CriticAction::Deviation).then(|| {
            let logits = self.actor_forward(&self.actors.target_views, obs, st).logits;
            self.plus_advice(self.softmax_groups(&logits, 1.0), obs)
        })
    }

    /// An actor's soft one-hot (per agent) as its critic reads it (`CriticAction`): the
    /// action it makes from `obs` (`plus_advice`), its own part, or that less `center`.
    fn critic_reads(&self, soft: Tensor, obs: &Tensor, center: Option<&Tensor>) -> Tensor {
        match self.hp.critic_action {
            CriticAction::Whole => self.plus_advice(soft, obs),
            CriticAction::Correction => soft,
            CriticAction::Deviation => {
                self.plus_advice(soft, obs) - center.expect("a center to deviate from")
            }
        }
    }

    /// A team's actions taken in `obs` (`[B, A, act_dim]`, `[B, A, obs_dim]`: the replay's
    /// layout) as the critics read them: themselves, less the advice each bodyguard observed,
    /// or less `center` (the same layout).
    fn critic_reads_team(&self, obs: &Tensor, act: &Tensor, center: Option<Tensor>) -> Tensor {
        match self.hp.critic_action {
            CriticAction::Whole => act.shallow_clone(),
            CriticAction::Correction => {
                // `advice` reads features along dim 1: the team's `[B, obs_dim, A]`.
                let advice = self.advice(&obs.permute([0, 2, 1])).expect("validated: residual");
                act - advice.permute([0, 2, 1])
            }
            CriticAction::Deviation => act - center.expect("a center to deviate from"),
        }
    }

    /// This round's learning rate (`lr_decay_rounds`).
    pub fn learning_rate(&self) -> f64 {
        let hp = &self.hp;
        if hp.lr_decay_rounds == 0 {
            return hp.lr;
        }
        let done = (self.rounds as f64 / hp.lr_decay_rounds as f64).min(1.0);
        hp.lr + (hp.lr_final - hp.lr) * done
    }

    /// Every critic's Q of the team's `obs` and `act` (`[B, A, obs_dim]`, `[B, A, act_dim]`),
    /// `[B, A, heads]`; with a local critic of the own term, its Q is the second head.
    pub fn q_values(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        let (a, b) = (self.agents as i64, obs.size()[0]);
        let st = Stacking::unsliced(a, b);
        let (obs, act) = (obs.to_device(self.device), act.to_device(self.device));
        let center = tch::no_grad(|| self.center(&st.per_agent(&obs), &st).map(|c| st.sample_major(&c)));
        let act = self.critic_reads_team(&obs, &act, center);
        let (view, action_view) = (self.hp.team_view(), self.hp.action_view());
        let (obs_stacked, act_stacked) = (st.per_agent(&obs), st.per_agent(&act));
        tch::no_grad(|| {
            let mut q = match &self.crowd {
                Some(crowd) => crowd.q(&self.critics.views, &obs, &act_stacked),
                None => {
                    let inputs = vec![
                        view.observations(&st, &self.teammate_blocks, Some(&obs), &obs_stacked),
                        action_view.input(&st, Some(&act), &act_stacked),
                    ];
                    forward(&self.critics.views, inputs, &st).out
                }
            };
            if let Some(own_term) = &self.own_term {
                let own = forward(&own_term.views, own_inputs(&obs_stacked, &act_stacked), &st);
                q = Tensor::cat(&[q, own.out], 1);
            }
            q.permute([2, 0, 1]).to_device(Device::Cpu)
        })
    }

    /// Observation size of one bodyguard.
    pub fn obs_dim(&self) -> usize {
        self.actors.layout.tensors[0].1[2] as usize
    }

    /// The reward the critics learn, `[B, A, heads]`: the stored reward as it is, or split
    /// into its terms and reweighted (`reward_heads`, `own_term_critic`, `train_*_weight`).
    fn training_reward(&self, batch: &Batch) -> Tensor {
        let hp = &self.hp;
        let reweighted = hp.train_threat_weight != 1.0
            || hp.train_threat_weight_initial.is_some()
            || hp.train_ring_weight != 1.0
            || hp.train_blocking_weight != 0.0
            || hp.train_smoothing != 0.0;
        let split = hp.reward_heads || hp.own_term_critic == OwnTermCritic::Local;
        if !split && !reweighted {
            return batch.rew.unsqueeze(-1);
        }
        let (threat, own) = self.training_terms(batch);
        if split {
            Tensor::stack(&[threat, own], 2)
        } else {
            (threat + own).unsqueeze(-1)
        }
    }

    /// The critic target's parts, sample-major: the training reward summed over the steps
    /// each sample's episode reached, `Σ_k γ^k r_{t+k}` (`[B, A, heads]`); the step whose
    /// `next_obs` the target bootstraps from; and its discount, `γ^k (1 − done)` (`[B]`).
    pub(crate) fn n_step_target<'b>(&self, batch: &'b Batch) -> (Tensor, &'b Batch, Tensor) {
        let gamma = self.hp.gamma;
        let mut reward = self.training_reward(batch);
        let Some(ahead) = &batch.ahead else { return (reward, batch, gamma * (1.0f64 - &batch.done)) };
        let b = batch.obs.size()[0];
        let mut discount = Tensor::full([b], gamma, (Kind::Float, self.device));
        for (step, reached) in ahead.steps.iter().zip(&ahead.reached) {
            // Where the episode reached this step, its reward counts at γ^k and the bootstrap
            // moves one step further; elsewhere nothing changes.
            reward += self.training_reward(step) * (&discount * reached).view([b, 1, 1]);
            discount = &discount * (reached * (gamma - 1.0) + 1.0);
        }
        let last = ahead.steps.last().unwrap_or(batch);
        (reward, last, discount * (1.0f64 - &last.done))
    }

    /// The trained reward's two terms, `[B, A]` each: the team's (`train_threat_weight` times
    /// the threat term) and the bodyguard's own (ring, speaking, and its share of the blocking).
    pub(crate) fn training_terms(&self, batch: &Batch) -> (Tensor, Tensor) {
        let hp = &self.hp;
        let (mut threat, mut ring, speak) = reward_terms(batch, &self.reward);
        if hp.train_smoothing > 0.0 {
            let width = hp.train_smoothing;
            threat =
                self.geometry.smooth_threat(&batch.next_obs, width) * -(self.reward.threat_weight as f64);
            let distance = ring_distance(&batch.next_obs);
            let (low, high) = (self.reward.ring_min as f64, self.reward.ring_max as f64);
            ring = -(((-&distance + low) / width).sigmoid() + ((distance - high) / width).sigmoid());
        }
        let mut own = ring * hp.train_ring_weight + speak;
        if hp.train_blocking_weight != 0.0 {
            let (with, without) = self.geometry.threat_with_and_without(&batch.next_obs);
            own += (without - with) * hp.train_blocking_weight;
        }
        (threat * self.train_threat_weight(), own)
    }

    /// This round's weight of the team's term (`train_threat_schedule_rounds`).
    pub fn train_threat_weight(&self) -> f64 {
        let hp = &self.hp;
        let Some(initial) = hp.train_threat_weight_initial else { return hp.train_threat_weight };
        let done = (self.rounds as f64 / hp.train_threat_schedule_rounds as f64).min(1.0);
        initial + (hp.train_threat_weight - initial) * done
    }

    /// `softmax((logits + g)/T)`, separately over the movement choices and the utterance
    /// symbols (the reference's `SoftMultiCategoricalPd` for MPE's multi-discrete action).
    fn gumbel_softmax(&self, logits: &Tensor, gumbel: &Tensor) -> Tensor {
        self.softmax_groups(&(logits + gumbel), self.hp.gumbel_temperature)
    }

    /// `softmax(z/T)` over each action group.
    fn softmax_groups(&self, z: &Tensor, temperature: f64) -> Tensor {
        let z = z / temperature;
        let groups: Vec<Tensor> =
            z.split_with_sizes(&self.action_groups, 1).iter().map(|g| g.softmax(1, Kind::Float)).collect();
        Tensor::cat(&groups, 1)
    }

    /// ∂loss/∂logits from ∂loss/∂soft, `soft` being `gumbel_softmax`'s output: per group,
    /// `(s ⊙ ∂s − s·Σ(s ⊙ ∂s)) / T`.
    fn gumbel_softmax_backward(&self, soft: &Tensor, d_soft: &Tensor) -> Tensor {
        self.softmax_backward(soft, d_soft, self.hp.gumbel_temperature)
    }

    /// ∂loss/∂z from ∂loss/∂soft, `soft = softmax_groups(z, T)`.
    fn softmax_backward(&self, soft: &Tensor, d_soft: &Tensor, temperature: f64) -> Tensor {
        let product = soft * d_soft;
        let groups: Vec<Tensor> = product
            .split_with_sizes(&self.action_groups, 1)
            .iter()
            .zip(soft.split_with_sizes(&self.action_groups, 1))
            .map(|(p, s)| p - s * p.sum_dim_intlist(&[1i64][..], true, Kind::Float))
            .collect();
        Tensor::cat(&groups, 1) / temperature
    }

    /// An actor stack's pass on `obs` (`[S·A, obs_dim, B/S]`, the online or the target
    /// actors' `views`), with its logits in the world's frame: with `goal_frame`, the network
    /// reads the turned observation and its logits are turned back.
    fn actor_forward(&self, views: &[Tensor], obs: &Tensor, st: &Stacking) -> ActorPass {
        let Some(frame) = &self.goal_frame else {
            let pass = forward(views, vec![Input::Own(obs.shallow_clone())], st);
            return ActorPass { logits: pass.out.shallow_clone(), pass, turns: None };
        };
        let turns = frame.symmetry(obs);
        let pass = forward(views, vec![Input::Own(frame.turn(&turns, obs))], st);
        ActorPass { logits: frame.logits_to_world(&turns, &pass.out), pass, turns: Some(turns) }
    }

    /// The online actors' parameter gradients from the gradient of `pass`'s world logits.
    fn actor_backward(&self, pass: &ActorPass, d_logits: Tensor, st: &Stacking) -> Vec<Tensor> {
        let d_out = match &pass.turns {
            Some(turns) => self
                .goal_frame
                .as_ref()
                .expect("turns come from the frame")
                .gradient_to_frame(turns, &d_logits),
            None => d_logits,
        };
        backward(&self.actors.views, &pass.pass, d_out, st, true, None).0
    }

    /// Every actor's logits for `obs` (`[B, A, obs_dim]`), `[B, A, act_dim]`, without noise.
    pub fn actor_logits(&self, obs: &Tensor) -> Tensor {
        let st = Stacking::unsliced(self.agents as i64, obs.size()[0]);
        let obs = st.per_agent(&obs.to_device(self.device));
        tch::no_grad(|| self.actor_forward(&self.actors.views, &obs, &st).logits.permute([2, 0, 1]))
    }

    // --------------------------------------------------------------------------------------
    // 4. Export: the current actors in the wire format actors run (`actor::policy::mlp`).
    // --------------------------------------------------------------------------------------

    /// The current actors as `PolicyWeights`, each layer row-major `outputs × inputs`: what
    /// the actors explore with.
    pub fn export(&self, version: u64) -> PolicyWeights {
        export_views(&self.actors.views, self.agents, version)
    }

    /// The policy the run delivers: the current actors, or their targets with
    /// `export_target_actor`.
    pub fn export_trained(&self, version: u64) -> PolicyWeights {
        let views = if self.hp.export_target_actor { &self.actors.target_views } else { &self.actors.views };
        export_views(views, self.agents, version)
    }
}

/// One `[A, …]` stack of actor layers (weight, bias, weight, …) as every agent's `MlpWeights`.
fn export_views(views: &[Tensor], agents: usize, version: u64) -> PolicyWeights {
    let views: Vec<Tensor> = views.iter().map(|t| t.to_device(Device::Cpu)).collect();
    let floats = |t: Tensor| Vec::<f32>::try_from(t.contiguous().flatten(0, -1)).expect("f32 parameters");
    let agents = (0..agents as i64)
        .map(|i| MlpWeights {
            layers: views
                .chunks(2)
                .map(|wb| {
                    let (w, bias) = (wb[0].get(i), wb[1].get(i));
                    let (outputs, inputs) = (w.size()[0] as u32, w.size()[1] as u32);
                    Layer { inputs, outputs, weight: floats(w).into(), bias: floats(bias).into() }
                })
                .collect(),
        })
        .collect();
    PolicyWeights { version, agents }
}

/// A stored reward `r_i = −w·threat_t + D_i + p_i` split into its terms, each `[B, A]`: the
/// team's `−w·threat_t`, the ring term `D_i` and the speaking term `p_i`. `D_i` is recomputed
/// from the next observation (its "own position − VIP position", where the world measured the
/// ring after the step) and `p_i` from the action's utterance, both as `world::reward` does;
/// the threat term is what remains. This keeps the wire format one reward per bodyguard.
pub(crate) fn reward_terms(batch: &Batch, reward: &Reward) -> (Tensor, Tensor, Tensor) {
    let distance = ring_distance(&batch.next_obs);
    let inside = distance.ge(reward.ring_min as f64).logical_and(&distance.le(reward.ring_max as f64));
    let ring = inside.to_kind(Kind::Float) - 1.0;
    let speak = (batch.act.select(2, MOVE_CHOICES as i64) - 1.0) * reward.speak_penalty as f64;
    let threat = &batch.rew - &ring - &speak;
    (threat, ring, speak)
}

/// Each bodyguard's distance to the VIP in observations `[B, A, obs_dim]`, `[B, A]`.
fn ring_distance(obs: &Tensor) -> Tensor {
    let offset = actor::world::observe::OWN_MINUS_VIP as i64;
    obs.narrow(2, offset, 2).square().sum_dim_intlist(&[2i64][..], false, Kind::Float).sqrt()
}

/// `[2 + dim_c, act_dim]`: an action's movement as the force it makes (`(a1 − a2, a3 − a4)`,
/// as the world applies it), and its utterance as it is.
fn cloning_projection(act_dim: usize, movement_weight: f64, device: Device) -> Tensor {
    let rows = 2 + act_dim - MOVE_CHOICES;
    let mut p = vec![0f32; rows * act_dim];
    // The loss squares each row: its weight enters as its square root.
    let m = movement_weight.sqrt() as f32;
    p[1] = m;
    p[2] = -m;
    p[act_dim + 3] = m;
    p[act_dim + 4] = -m;
    for k in 0..act_dim - MOVE_CHOICES {
        p[(2 + k) * act_dim + MOVE_CHOICES + k] = 1.0;
    }
    Tensor::from_slice(&p).view([rows as i64, act_dim as i64]).to_device(device)
}

/// A local critic's inputs: its own agent's observation and action, stack layout.
fn own_inputs(obs: &Tensor, act: &Tensor) -> Vec<Input> {
    vec![Input::Own(obs.shallow_clone()), Input::Own(act.shallow_clone())]
}
