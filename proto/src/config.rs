//! The run configuration file (`configs/*.toml`): its schema, defaults, validation and fingerprint.
//!
//! `proto` owns the file because actors and the learner read the same one: the actor needs
//! `[run]`, `[scenario]`, `[policy]` and `[actor]`; the learner additionally interprets
//! `[maddpg]` and `[learner]`, which stay raw tables here so that the learning hyperparameters
//! are documented next to the algorithm (`learner::maddpg`), not in the wire crate.
//!
//! Every default below is the paper's experiment (SPEC §3); `configs/mall.toml` repeats them
//! with their sources.

use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Duration;

/// A configuration problem, phrased for the user: one line naming the file, key and problem.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ConfigError(pub String);

fn invalid(msg: impl Into<String>) -> ConfigError {
    ConfigError(msg.into())
}

/// The whole file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub run: RunConfig,
    pub scenario: Scenario,
    pub policy: PolicyShape,
    pub actor: ActorConfig,
    /// Learning hyperparameters, interpreted by `learner::maddpg::MaddpgConfig`.
    pub maddpg: toml::Table,
    /// Learner runtime settings, interpreted by `learner::runtime::LearnerSettings`.
    pub learner: toml::Table,
}

/// What names a run and how long it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Run name: the Zenoh key prefix is `bodyguard/<name>/`. (default: "mall")
    pub name: String,
    /// Base seed of every random stream in the run. (default: 1)
    pub seed: u64,
    /// Training episodes, summed over every environment of every actor. (default: 10,000, the paper)
    pub episodes: u64,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self { name: "mall".into(), seed: 1, episodes: 10_000 }
    }
}

/// The crowded mall (SPEC §3). Lengths are in world units (the mall is `[-1, 1]²`), times in
/// seconds, speeds in units per second.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Scenario {
    /// Learned bodyguards. (default: 3, the paper)
    pub bodyguards: usize,
    /// Scripted bystanders. (default: 10, the paper)
    pub bystanders: usize,
    /// Episode length T in steps; reaching it truncates, it is not terminal. (default: 25, the paper)
    pub episode_steps: u32,
    /// Half the side of the square mall. (default: 1.0, the authors' `env_range`)
    pub mall_half_size: f32,
    /// Store (landmark) centres. (default: the authors' 12 `shopping_mall` stores)
    pub stores: Vec<[f32; 2]>,
    /// Store radius, used for "the VIP touches its goal" and for drawing. (default: 0.05)
    pub store_size: f32,
    pub physics: Physics,
    pub vip: Vip,
    pub bystander: Bystander,
    pub bodyguard: Bodyguard,
    pub observation: Observation,
    pub threat: Threat,
    pub reward: Reward,
}

/// The authors' twelve stores: two on the top and bottom walls, ten along the side walls.
pub fn default_stores() -> Vec<[f32; 2]> {
    let mut stores = vec![[0.0, -1.0], [0.0, 1.0]];
    for x in [-0.9, 0.9] {
        for y in [-0.9, -0.5, 0.0, 0.5, 0.9] {
            stores.push([x, y]);
        }
    }
    stores
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            bodyguards: 3,
            bystanders: 10,
            episode_steps: 25,
            mall_half_size: 1.0,
            stores: default_stores(),
            store_size: 0.05,
            physics: Physics::default(),
            vip: Vip::default(),
            bystander: Bystander::default(),
            bodyguard: Bodyguard::default(),
            observation: Observation::default(),
            threat: Threat::default(),
            reward: Reward::default(),
        }
    }
}

/// MPE's physical constants (SPEC §3.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Physics {
    /// Time step, s. (default: 0.1, MPE)
    pub dt: f32,
    /// Fraction of velocity lost per step. (default: 0.25, MPE)
    pub damping: f32,
    /// Stiffness of the softplus contact force. (default: 100, MPE)
    pub contact_force: f32,
    /// Softness of the contact, world units. (default: 0.001, MPE)
    pub contact_margin: f32,
    /// Mass of every agent. (default: 1, MPE)
    pub mass: f32,
    /// Bodyguard movement action to force. (default: 5, MPE's `accel` default)
    pub sensitivity: f32,
}

impl Default for Physics {
    fn default() -> Self {
        Self {
            dt: 0.1,
            damping: 0.25,
            contact_force: 100.0,
            contact_margin: 0.001,
            mass: 1.0,
            sensitivity: 5.0,
        }
    }
}

/// The scripted VIP.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Vip {
    /// Radius. (default: 0.05, the authors' code)
    pub size: f32,
    /// Walking speed toward the goal store. (default: 0.3)
    pub preferred_speed: f32,
    /// Speed clamp. (default: 1.0, the authors' code)
    pub max_speed: f32,
    /// Steering force clip. (default: 5, enough to reach any preferred speed in one step)
    pub max_force: f32,
    /// A bystander closer than this (centre to centre) and ahead makes the VIP slow. (default: 0.3,
    /// the authors' `near_bystander` radius)
    pub personal_space: f32,
    /// Half-angle of "ahead", degrees. (default: 60)
    pub yield_cone_deg: f32,
}

impl Default for Vip {
    fn default() -> Self {
        Self {
            size: 0.05,
            preferred_speed: 0.3,
            max_speed: 1.0,
            max_force: 5.0,
            personal_space: 0.3,
            yield_cone_deg: 60.0,
        }
    }
}

/// How bystanders give way to each other.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CrowdProtocol {
    /// Walk straight at the store, relying on contact forces.
    None,
    /// Keep right of anyone coming the other way, and yield to whoever is closer to the
    /// crossing point (after the culture-specific protocols the paper cites).
    KeepRight,
}

/// The scripted bystanders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Bystander {
    /// Radius. (default: 0.05, the authors' code)
    pub size: f32,
    /// Slowest preferred speed; each bystander draws its own uniformly. (default: 0.2)
    pub min_speed: f32,
    /// Fastest preferred speed. (default: 0.5)
    pub max_speed: f32,
    /// Speed clamp. (default: 1.0, the authors' code)
    pub speed_limit: f32,
    /// Steering force clip. (default: 5)
    pub max_force: f32,
    /// Within this distance of its store a bystander has arrived. (default: 0.1)
    pub arrive_radius: f32,
    /// Fewest steps spent at a store before choosing the next. (default: 2)
    pub dwell_min_steps: u32,
    /// Most steps spent at a store. (default: 8)
    pub dwell_max_steps: u32,
    /// Give-way protocol. (default: keep-right)
    pub protocol: CrowdProtocol,
    /// Others within this distance ahead are negotiated with. (default: 0.3)
    pub lookahead: f32,
    /// How far right a bystander veers from someone coming toward it, degrees. (default: 30)
    pub keep_right_deg: f32,
    /// Speed fraction while yielding. (default: 0.3)
    pub yield_speed_factor: f32,
}

impl Default for Bystander {
    fn default() -> Self {
        Self {
            size: 0.05,
            min_speed: 0.2,
            max_speed: 0.5,
            speed_limit: 1.0,
            max_force: 5.0,
            arrive_radius: 0.1,
            dwell_min_steps: 2,
            dwell_max_steps: 8,
            protocol: CrowdProtocol::KeepRight,
            lookahead: 0.3,
            keep_right_deg: 30.0,
            yield_speed_factor: 0.3,
        }
    }
}

/// The learned bodyguards.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Bodyguard {
    /// Radius. (default: 0.08, the authors' code)
    pub size: f32,
    /// Speed clamp. (default: 1.0)
    pub max_speed: f32,
    /// Bodyguards start evenly spaced on a circle of this radius around the VIP. (default: 0.2,
    /// the authors' `allowed_distance`)
    pub spawn_radius: f32,
    /// Utterance symbols; symbol 0 is silence. (default: 4, the authors' `comm_dim`)
    pub dim_c: usize,
}

impl Default for Bodyguard {
    fn default() -> Self {
        Self { size: 0.08, max_speed: 1.0, spawn_radius: 0.2, dim_c: 4 }
    }
}

/// What a bodyguard sees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Observation {
    /// K: bystanders in the observation, nearest first. (default: 10, all of them)
    pub nearest_bystanders: usize,
    /// Whom those K are nearest: `"vip"`, the paper's, where every bodyguard sees the same K,
    /// or `"bodyguard"`, where each sees the K nearest itself. With K below
    /// `scenario.bystanders` the bodyguards then see different parts of the crowd, and the
    /// flat global critic, reading every bodyguard's observation, sees more of it than a local
    /// critic does (the deep-sets critic reads only its own bodyguard's crowd;
    /// docs/results/notes.md, hypothesis 61). The advice chooser was fitted on the VIP's order
    /// and refuses `"bodyguard"`, and so do the learner's levers that redo the threat from the
    /// observed crowd; a `distilled:` policy fitted on the VIP's order would play it unchecked.
    /// (default: "vip")
    #[serde(skip_serializing_if = "NearestTo::is_vip")]
    pub nearest_to: NearestTo,
    /// false: a bodyguard does not see its teammates: their positions' slots stay in the
    /// layout and read 0 (the authors' code observes no teammate without communication). The
    /// global critic still reads every bodyguard's own position in the team's observations, so
    /// this is where it knows what a local critic cannot (docs/results/notes.md, hypothesis
    /// 57). `shield_advice` is made from every bodyguard's position and still carries some of
    /// them; the advice chooser reads those slots and refuses the flag. (default: true, the
    /// paper's "physical state of all the entities")
    #[serde(skip_serializing_if = "is_true")]
    pub teammates: bool,
    /// Ours, not the paper's: also give each observed bystander's threat level and whether a
    /// bodyguard blocks it (2 per bystander, at the end), instead of leaving the networks to
    /// infer them from positions. (default: false)
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub threat_features: bool,
    /// Ours, not the paper's: also give each observed bystander's closing speed, how fast its
    /// distance to the VIP shrinks, `−(b − v)·(v_b − v_v)/‖b − v‖` (1 per bystander, after the
    /// threat features): the product of positions and velocities an MLP would otherwise have
    /// to learn. (default: false)
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub closing_speeds: bool,
    /// Ours, not the paper's: also give each bodyguard the movement `shield` (the strongest
    /// hand-written team) would make in its place, as the force `(x, y)` in units of the
    /// largest, `|x| + |y| ≤ 1` (2 values, last). What `[policy] residual` adds to. (default: false)
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub shield_advice: bool,
    /// Ours: `NET[@THRESHOLD][+NET2[@THRESHOLD2]]`, a distilled chooser (`distilled:NET`,
    /// docs/results/notes.md, hypotheses 40 and 44) whose movement replaces shield's in the
    /// advice, so that a residual policy adds to the better team. The chooser reads the observation with shield's advice, as it
    /// was fitted. Needs `shield_advice`. A relative path is the file's beside the config
    /// (`Config::load`), and the fingerprint knows the file by its contents, so every machine
    /// that plays the scenario needs the same file, wherever it keeps it. (default: "",
    /// shield's own advice)
    #[serde(skip_serializing_if = "String::is_empty")]
    pub advice_chooser: String,
}

impl Observation {
    /// `advice_chooser`'s networks, each as its path and its `@THRESHOLD` (with the '@'), if
    /// any: one, or two joined by '+', as in `distilled:NET+NET2`. A file whose own name holds
    /// an '@' or a '+' is one network.
    pub fn advice_chooser_parts(&self) -> Vec<(&str, &str)> {
        self.advice_chooser_parts_within(Path::new(""))
    }

    /// The same, for relative paths that are `within`'s (the config's directory while it loads).
    fn advice_chooser_parts_within(&self, within: &Path) -> Vec<(&str, &str)> {
        let networks = chooser_networks_within(&self.advice_chooser, within);
        networks.into_iter().map(|net| split_threshold_within(net, within)).collect()
    }

    /// `advice_chooser` with each network's path replaced by `rename`'s, thresholds kept.
    fn advice_chooser_renamed(&self, within: &Path, rename: impl Fn(&str) -> String) -> String {
        let parts = self.advice_chooser_parts_within(within);
        parts
            .iter()
            .map(|(net, threshold)| format!("{}{threshold}", rename(net)))
            .collect::<Vec<_>>()
            .join("+")
    }
}

/// The networks of a chooser `NET[@T][+NET2[@T2]]`, each with its `@T`. The '+' that joins two
/// is the first after which the part before it names a file, so a directory or file whose name
/// holds a '+' (or an '@') still reads as one network; where none does, the first '+' (and the
/// missing file is then the error).
pub fn chooser_networks(text: &str) -> Vec<&str> {
    chooser_networks_within(text, Path::new(""))
}

/// The same, for relative paths that are `within`'s.
fn chooser_networks_within<'t>(text: &'t str, within: &Path) -> Vec<&'t str> {
    let is_file = |part: &str| within.join(part).is_file();
    let names_a_file =
        |part: &str| is_file(part) || part.rsplit_once('@').is_some_and(|(net, _)| is_file(net));
    if names_a_file(text) {
        return vec![text];
    }
    let joins = text.match_indices('+').map(|(at, _)| at);
    match joins.clone().find(|&at| names_a_file(&text[..at])).or(joins.min()) {
        Some(at) => vec![&text[..at], &text[at + 1..]],
        None => vec![text],
    }
}

/// What to say of a chooser's network `net` that is no file: a name that still holds a '+' is
/// most likely a third network, which a chooser cannot have.
pub fn missing_network_hint(net: &str) -> &'static str {
    if net.contains('+') {
        "a chooser is one network or two, NET[@T]+NET2[@T2]"
    } else {
        "planner_distil.py --out writes one"
    }
}

/// One network of a chooser, `NET[@T]`, as its path and its `@T` (with the '@'), if any. A file
/// whose own name holds an '@' is the network, at the default threshold.
pub fn split_threshold(net: &str) -> (&str, &str) {
    split_threshold_within(net, Path::new(""))
}

/// The same, for a relative path that is `within`'s.
fn split_threshold_within<'t>(net: &'t str, within: &Path) -> (&'t str, &'t str) {
    match net.rfind('@').filter(|_| !within.join(net).is_file()) {
        Some(at) => net.split_at(at),
        None => (net, ""),
    }
}

/// `[scenario.observation] nearest_to`: the point the observed bystanders are sorted around.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NearestTo {
    #[default]
    Vip,
    Bodyguard,
}

impl NearestTo {
    fn is_vip(&self) -> bool {
        *self == NearestTo::Vip
    }
}

impl Default for Observation {
    fn default() -> Self {
        Self {
            nearest_bystanders: 10,
            nearest_to: NearestTo::Vip,
            teammates: true,
            threat_features: false,
            closing_speeds: false,
            shield_advice: false,
            advice_chooser: String::new(),
        }
    }
}

/// For `skip_serializing_if` on a flag that defaults to true: a file that leaves it at the
/// default serialises (and fingerprints) as it did before the flag existed.
fn is_true(flag: &bool) -> bool {
    *flag
}

/// Bhatia et al.'s threat level (SPEC §3.5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Threat {
    /// B: beyond this distance a bystander is no threat. (default: 0.4, the authors' code)
    pub safe_distance: f32,
    /// A: decay of the threat with distance. (default: ln 100, so the threat at B is 0.01)
    pub decay: f32,
}

impl Default for Threat {
    fn default() -> Self {
        Self { safe_distance: 0.4, decay: std::f32::consts::LN_10 * 2.0 }
    }
}

/// The paper's reward (equation 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Reward {
    /// m: closest a bodyguard may be to the VIP without penalty. (default: 0.2)
    pub ring_min: f32,
    /// d: farthest a bodyguard may be. (default: 0.4)
    pub ring_max: f32,
    /// p: penalty for not being silent, scaled by `1 - c[0]`. (default: 0.01)
    pub speak_penalty: f32,
    /// Weight of the residual-threat term, `r = −w·threat + D + p`. (default: 1, the paper's
    /// equation 1; larger values weigh the threat more against the ring term)
    pub threat_weight: f32,
}

impl Default for Reward {
    fn default() -> Self {
        Self { ring_min: 0.2, ring_max: 0.4, speak_penalty: 0.01, threat_weight: 1.0 }
    }
}

/// The policy network's hidden layers (both sides must agree, so it is part of the fingerprint).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyShape {
    /// Hidden layer widths of `obs → … → action logits`, ReLU between. (default: [64, 64], MADDPG)
    pub hidden: Vec<usize>,
    /// Ours: a residual policy (Silver et al. 2018, "Residual policy learning"). A bodyguard's
    /// movement is the observation's `shield_advice` plus the network's own movement, so the
    /// network learns corrections to `shield` rather than a team from scratch; its utterance is
    /// the network's alone. Needs `[scenario.observation] shield_advice`. (default: false)
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub residual: bool,
    /// Ours: the goal frame. The network reads each observation turned (or mirrored) by the one
    /// of the square's eight symmetries that puts the VIP's goal direction between 0° and 45°,
    /// and its movement is turned back: the VIP's frame, snapped to the symmetries that map the
    /// ±x, ±y movement choices onto each other, so one network serves every orientation of a
    /// scene (`actor::policy::frame`). (default: false)
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub goal_frame: bool,
}

impl Default for PolicyShape {
    fn default() -> Self {
        Self { hidden: vec![64, 64], residual: false, goal_frame: false }
    }
}

/// How an actor process rolls out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActorConfig {
    /// Worlds stepped side by side by one actor (or by the in-process trainer). (default: 8)
    pub envs: usize,
    /// Environment steps (per env) gathered into one published batch. (default: 8, so a batch
    /// of 8 envs × 8 steps is about 55 KiB)
    pub batch_steps: usize,
    /// A scripted team (`shield`, `circle`, …) that labels every state the actor visits with
    /// what it would have done there; the labels travel with the transitions and are what
    /// the learner's cloning term imitates (`[maddpg] cloning_weight`; DAgger, Ross et al.
    /// 2011). Empty: no labels. (default: "")
    pub label_policy: String,
    /// Scale of the Gumbel noise training rollouts explore with: actions are
    /// `softmax(logits + scale · g)`. 1 is the reference's Gumbel-softmax at temperature 1.
    /// (default: 1)
    pub exploration_noise: f32,
    /// Seconds between an actor process's metrics reports (`bodyguard/<run>/metrics/actor/<id>`).
    /// Short runs, such as the cross-process tests', want several reports inside a run
    /// whatever the machine's speed. (default: 1)
    pub metrics_every_secs: f64,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            envs: 8,
            batch_steps: 8,
            label_policy: String::new(),
            exploration_noise: 1.0,
            metrics_every_secs: 1.0,
        }
    }
}

/// Whether `secs` can be a reporting period: positive and within what a `Duration` holds
/// (`Duration::from_secs_f64` panics beyond it).
pub fn is_period_secs(secs: f64) -> bool {
    secs > 0.0 && Duration::try_from_secs_f64(secs).is_ok()
}

/// Movement choices of the soft one-hot action: stay, +x, −x, +y, −y (SPEC §3.4).
pub const MOVE_CHOICES: usize = 5;

impl Scenario {
    /// Observation length of one bodyguard (SPEC §3.3).
    pub fn obs_dim(&self) -> usize {
        let threat =
            if self.observation.threat_features { 2 * self.observation.nearest_bystanders } else { 0 };
        let closing = if self.observation.closing_speeds { self.observation.nearest_bystanders } else { 0 };
        let advice = if self.observation.shield_advice { 2 } else { 0 };
        self.paper_obs_dim() + threat + closing + advice
    }

    /// The length of the paper's part of the observation, which comes first: what is left when
    /// every feature of ours (threat features, closing speeds, the advice) is off.
    pub fn paper_obs_dim(&self) -> usize {
        let others = self.bodyguards.saturating_sub(1);
        8 + 2 * others + 4 * self.observation.nearest_bystanders + others * self.bodyguard.dim_c
    }

    /// Where `shield_advice` sits in a bodyguard's observation (its last two values), if observed.
    pub fn shield_advice_offset(&self) -> Option<usize> {
        self.observation.shield_advice.then(|| self.obs_dim() - 2)
    }

    /// Where a policy (`[policy] residual` or not) reads the advice it adds to: none for a plain
    /// policy, and an error for a residual one on a scenario that does not observe the advice.
    /// The one check, for config files and for the actor's and learner's own constructors.
    pub fn residual_advice_at(&self, residual: bool) -> Result<Option<usize>, ConfigError> {
        match (residual, self.shield_advice_offset()) {
            (false, _) => Ok(None),
            (true, Some(at)) => Ok(Some(at)),
            (true, None) => Err(invalid(
                "policy.residual adds to shield's advice: set scenario.observation.shield_advice = true",
            )),
        }
    }

    /// Action length of one bodyguard: movement then utterance.
    pub fn act_dim(&self) -> usize {
        MOVE_CHOICES + self.bodyguard.dim_c
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("scenario.mall_half_size", self.mall_half_size),
            ("scenario.store_size", self.store_size),
            ("scenario.physics.dt", self.physics.dt),
            ("scenario.physics.contact_margin", self.physics.contact_margin),
            ("scenario.physics.mass", self.physics.mass),
            ("scenario.vip.size", self.vip.size),
            ("scenario.vip.max_speed", self.vip.max_speed),
            ("scenario.vip.max_force", self.vip.max_force),
            ("scenario.bystander.size", self.bystander.size),
            ("scenario.bystander.speed_limit", self.bystander.speed_limit),
            ("scenario.bystander.max_force", self.bystander.max_force),
            ("scenario.bystander.arrive_radius", self.bystander.arrive_radius),
            ("scenario.bodyguard.size", self.bodyguard.size),
            ("scenario.bodyguard.max_speed", self.bodyguard.max_speed),
            ("scenario.threat.safe_distance", self.threat.safe_distance),
        ];
        for (key, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(invalid(format!("{key} must be a positive number, got {value}")));
            }
        }
        let non_negative = [
            ("scenario.physics.contact_force", self.physics.contact_force),
            ("scenario.physics.sensitivity", self.physics.sensitivity),
            ("scenario.vip.preferred_speed", self.vip.preferred_speed),
            ("scenario.vip.personal_space", self.vip.personal_space),
            ("scenario.bystander.min_speed", self.bystander.min_speed),
            ("scenario.bystander.lookahead", self.bystander.lookahead),
            ("scenario.bodyguard.spawn_radius", self.bodyguard.spawn_radius),
            ("scenario.threat.decay", self.threat.decay),
            ("scenario.reward.ring_min", self.reward.ring_min),
            ("scenario.reward.speak_penalty", self.reward.speak_penalty),
            ("scenario.reward.threat_weight", self.reward.threat_weight),
        ];
        for (key, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(invalid(format!("{key} must be zero or positive, got {value}")));
            }
        }
        if !(0.0..1.0).contains(&self.physics.damping) {
            return Err(invalid(format!(
                "scenario.physics.damping must be in [0, 1), got {}",
                self.physics.damping
            )));
        }
        if self.bodyguards == 0 {
            return Err(invalid("scenario.bodyguards must be at least 1"));
        }
        if self.stores.len() < 2 {
            return Err(invalid(format!(
                "scenario.stores needs at least 2 stores (a start and a goal), got {}",
                self.stores.len()
            )));
        }
        let h = self.mall_half_size;
        if let Some(s) = self.stores.iter().find(|s| s.iter().any(|c| !c.is_finite() || c.abs() > h)) {
            return Err(invalid(format!("scenario.stores: store {s:?} lies outside the mall [-{h}, {h}]²")));
        }
        if self.observation.nearest_bystanders > self.bystanders {
            return Err(invalid(format!(
                "scenario.observation.nearest_bystanders ({}) is larger than scenario.bystanders ({})",
                self.observation.nearest_bystanders, self.bystanders
            )));
        }
        if self.observation.nearest_to != NearestTo::Vip && !self.observation.advice_chooser.is_empty() {
            return Err(invalid(
                "scenario.observation.advice_chooser reads the bystanders nearest the VIP: keep nearest_to = \"vip\"",
            ));
        }
        if !self.observation.teammates && !self.observation.advice_chooser.is_empty() {
            return Err(invalid(
                "scenario.observation.advice_chooser reads the teammates' positions: keep teammates = true",
            ));
        }
        if self.bodyguard.dim_c == 0 {
            return Err(invalid("scenario.bodyguard.dim_c must be at least 1 (symbol 0 is silence)"));
        }
        let b = &self.bystander;
        if b.min_speed > b.max_speed {
            return Err(invalid(format!(
                "scenario.bystander.min_speed ({}) exceeds max_speed ({})",
                b.min_speed, b.max_speed
            )));
        }
        if b.dwell_min_steps > b.dwell_max_steps {
            return Err(invalid(format!(
                "scenario.bystander.dwell_min_steps ({}) exceeds dwell_max_steps ({})",
                b.dwell_min_steps, b.dwell_max_steps
            )));
        }
        if !(0.0..=1.0).contains(&b.yield_speed_factor) {
            return Err(invalid(format!(
                "scenario.bystander.yield_speed_factor must be in [0, 1], got {}",
                b.yield_speed_factor
            )));
        }
        if self.reward.ring_min > self.reward.ring_max {
            return Err(invalid(format!(
                "scenario.reward.ring_min ({}) exceeds ring_max ({})",
                self.reward.ring_min, self.reward.ring_max
            )));
        }
        if self.episode_steps == 0 {
            return Err(invalid("scenario.episode_steps must be at least 1"));
        }
        if !self.observation.advice_chooser.is_empty() && !self.observation.shield_advice {
            return Err(invalid(
                "scenario.observation.advice_chooser replaces shield's advice: set shield_advice = true",
            ));
        }
        // The network itself is read (and its shapes checked) by the actor crate; a missing file
        // is the common mistake, and is caught here, where every config is read.
        for (net, _) in self.observation.advice_chooser_parts() {
            if !self.observation.advice_chooser.is_empty() && !Path::new(net).is_file() {
                return Err(invalid(format!(
                    "scenario.observation.advice_chooser: no network file {net:?} ({})",
                    missing_network_hint(net)
                )));
            }
        }
        Ok(())
    }
}

impl Config {
    /// Reads and validates a config file; every error is one line naming the file.
    /// A relative `advice_chooser` is the file's beside the config (as a user who keeps the two
    /// together expects), made absolute so that the copy a run keeps of its config still names it.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| invalid(format!("cannot read config {}: {e}", path.display())))?;
        let in_file = |e: ConfigError| invalid(format!("config {}: {}", path.display(), e.0));
        let mut config: Config =
            toml::from_str(&text).map_err(|e| in_file(invalid(one_line_toml_error(&text, &e))))?;
        let observation = &mut config.scenario.observation;
        if !observation.advice_chooser.is_empty() {
            let within = path.parent().unwrap_or(Path::new(""));
            observation.advice_chooser = observation.advice_chooser_renamed(within, |net| {
                if Path::new(net).is_absolute() {
                    return net.to_string();
                }
                let beside = within.join(net);
                std::fs::canonicalize(&beside).unwrap_or(beside).display().to_string()
            });
        }
        config.validate().map_err(in_file)?;
        Ok(config)
    }

    /// Parses and validates config text (a relative path in it is the working directory's).
    pub fn parse(text: &str) -> Result<Config, ConfigError> {
        let config: Config = toml::from_str(text).map_err(|e| invalid(one_line_toml_error(text, &e)))?;
        config.validate()?;
        Ok(config)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.scenario.validate()?;
        if self.run.name.is_empty() || self.run.name.contains(['/', '*', '$', '#', '?']) {
            return Err(invalid(format!(
                "run.name {:?} must be non-empty and free of / * $ # ?",
                self.run.name
            )));
        }
        if self.policy.hidden.is_empty() || self.policy.hidden.contains(&0) {
            return Err(invalid(format!(
                "policy.hidden must list non-zero widths, got {:?}",
                self.policy.hidden
            )));
        }
        self.scenario.residual_advice_at(self.policy.residual)?;
        if self.run.episodes == 0 {
            return Err(invalid("run.episodes must be at least 1"));
        }
        if self.actor.envs == 0 || self.actor.batch_steps == 0 {
            return Err(invalid("actor.envs and actor.batch_steps must be at least 1"));
        }
        if !(self.actor.exploration_noise.is_finite() && self.actor.exploration_noise >= 0.0) {
            return Err(invalid("actor.exploration_noise must be a number ≥ 0"));
        }
        if !is_period_secs(self.actor.metrics_every_secs) {
            return Err(invalid("actor.metrics_every_secs must be a positive number of seconds"));
        }
        Ok(())
    }

    /// The fingerprint of everything two peers must agree on to exchange transitions and
    /// weights: the scenario (which fixes observation and action sizes) and the policy shape.
    pub fn fingerprint(&self) -> u64 {
        // The advice chooser by what it is, not where it lies: two machines with the same
        // network at different paths agree, and a weights file trained on one network is
        // refused on another.
        let mut scenario = self.scenario.clone();
        if !scenario.observation.advice_chooser.is_empty() {
            scenario.observation.advice_chooser =
                scenario.observation.advice_chooser_renamed(Path::new(""), |net| match std::fs::read(net) {
                    Ok(bytes) => format!("fnv1a64:{:016x}", fnv1a64(&bytes)),
                    Err(_) => net.to_string(),
                });
        }
        let canonical = serde_json::json!({
            "scenario": scenario,
            "policy": self.policy,
            "obs_dim": self.scenario.obs_dim(),
            "act_dim": self.scenario.act_dim(),
        });
        fnv1a64(canonical.to_string().as_bytes())
    }
}

/// FNV-1a: tiny, stable across platforms and releases (unlike `std`'s hasher).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

fn one_line_toml_error(text: &str, e: &toml::de::Error) -> String {
    let message = e.message().trim().replace('\n', " ");
    match e.span() {
        Some(span) => {
            let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
            format!("line {line}: {message}")
        }
        None => message,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_advice_chooser_is_found_beside_its_config_and_known_by_its_contents() {
        let dir = std::env::temp_dir().join(format!("bodyguard-chooser-{}", std::process::id()));
        let (here, there) = (dir.join("here"), dir.join("there"));
        for d in [&here, &there] {
            std::fs::create_dir_all(d).unwrap();
            std::fs::write(d.join("chooser.safetensors"), b"the same bytes").unwrap();
            let text = "[scenario.observation]\nshield_advice = true\nadvice_chooser = \"chooser.safetensors@0.7\"\n";
            std::fs::write(d.join("run.toml"), text).unwrap();
        }
        let config = Config::load(&here.join("run.toml")).unwrap();
        let named = std::fs::canonicalize(here.join("chooser.safetensors")).unwrap();
        assert_eq!(config.scenario.observation.advice_chooser, format!("{}@0.7", named.display()));
        let elsewhere = Config::load(&there.join("run.toml")).unwrap();
        assert_eq!(config.fingerprint(), elsewhere.fingerprint());
        std::fs::write(there.join("chooser.safetensors"), b"another network").unwrap();
        assert_ne!(config.fingerprint(), elsewhere.fingerprint());
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_pair_of_choosers_is_found_beside_its_config_and_known_by_both_contents() {
        let dir = std::env::temp_dir().join(format!("bodyguard-chooser-pair-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (name, bytes) in [("first.safetensors", "one network"), ("second.safetensors", "another")] {
            std::fs::write(dir.join(name), bytes).unwrap();
        }
        let write = |chooser: &str| {
            let text =
                format!("[scenario.observation]\nshield_advice = true\nadvice_chooser = \"{chooser}\"\n");
            std::fs::write(dir.join("run.toml"), text).unwrap();
            Config::load(&dir.join("run.toml")).unwrap()
        };
        let pair = write("first.safetensors@0.7+second.safetensors@0.98");
        let named = |name: &str| std::fs::canonicalize(dir.join(name)).unwrap().display().to_string();
        assert_eq!(
            pair.scenario.observation.advice_chooser,
            format!("{}@0.7+{}@0.98", named("first.safetensors"), named("second.safetensors"))
        );
        let alone = write("first.safetensors@0.7");
        let before = pair.fingerprint();
        assert_ne!(before, alone.fingerprint(), "the second network is part of the advice");
        std::fs::write(dir.join("second.safetensors"), b"changed").unwrap();
        assert_ne!(before, pair.fingerprint(), "the second network is known by its contents");
        std::fs::remove_file(dir.join("second.safetensors")).unwrap();
        let text = "[scenario.observation]\nshield_advice = true\nadvice_chooser = \"first.safetensors+second.safetensors\"\n";
        std::fs::write(dir.join("run.toml"), text).unwrap();
        let e = Config::load(&dir.join("run.toml")).unwrap_err();
        assert!(e.0.contains("no network file") && e.0.contains("second.safetensors"), "{e}");
        let text = "[scenario.observation]\nshield_advice = true\nadvice_chooser = \"first.safetensors+first.safetensors+first.safetensors\"\n";
        std::fs::write(dir.join("run.toml"), text).unwrap();
        let e = Config::load(&dir.join("run.toml")).unwrap_err();
        assert!(e.0.contains("one network or two"), "a third network is named as the mistake: {e}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_plus_in_a_directorys_name_does_not_split_a_chooser() {
        let dir = std::env::temp_dir().join(format!("bodyguard-owner+name-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (first, second) = (dir.join("a+b.safetensors"), dir.join("c.safetensors"));
        for path in [&first, &second] {
            std::fs::write(path, b"a network").unwrap();
        }
        let (first, second) = (first.display().to_string(), second.display().to_string());
        assert_eq!(chooser_networks(&format!("{first}@0.7")), [format!("{first}@0.7")]);
        assert_eq!(chooser_networks(&first), [first.as_str()]);
        let pair = format!("{first}@0.7+{second}@0.98");
        assert_eq!(chooser_networks(&pair), [format!("{first}@0.7"), format!("{second}@0.98")]);
        assert_eq!(chooser_networks(&format!("{first}+{second}")), [first.clone(), second.clone()]);
        // Relative names are the config's directory's, also in deciding where the '+' is.
        let text = "[scenario.observation]\nshield_advice = true\nadvice_chooser = \"a+b.safetensors@0.7\"\n";
        std::fs::write(dir.join("run.toml"), text).unwrap();
        let config = Config::load(&dir.join("run.toml")).unwrap();
        let beside = std::fs::canonicalize(&first).unwrap().display().to_string();
        assert_eq!(config.scenario.observation.advice_chooser, format!("{beside}@0.7"));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn an_advice_chooser_needs_the_advice_and_its_file() {
        let e = Config::parse("[scenario.observation]\nadvice_chooser = \"x.safetensors\"\n").unwrap_err();
        assert!(e.0.contains("set shield_advice = true"), "{e}");
        let text =
            "[scenario.observation]\nshield_advice = true\nadvice_chooser = \"/no/such.safetensors@0.8\"\n";
        let e = Config::parse(text).unwrap_err();
        assert!(e.0.contains("no network file \"/no/such.safetensors\""), "{e}");
    }

    #[test]
    fn bodyguards_blind_to_their_teammates_are_another_scenario_of_the_same_size() {
        let blind = Config::parse("[scenario.observation]\nteammates = false\n").unwrap();
        assert_eq!(blind.scenario.obs_dim(), Config::default().scenario.obs_dim());
        assert_ne!(blind.fingerprint(), Config::default().fingerprint());
        // Left at its default, the flag is not written: older files keep their fingerprints.
        let default = serde_json::to_string(&Config::default().scenario.observation).unwrap();
        assert!(!default.contains("teammates"), "{default}");
        let text = "[scenario.observation]\nteammates = false\nshield_advice = true\nadvice_chooser = \"x.safetensors\"\n";
        let e = Config::parse(text).unwrap_err();
        assert!(e.0.contains("keep teammates = true"), "{e}");
    }

    #[test]
    fn bystanders_nearest_each_bodyguard_are_another_scenario_of_the_same_size() {
        let own = Config::parse("[scenario.observation]\nnearest_to = \"bodyguard\"\n").unwrap();
        assert_eq!(own.scenario.observation.nearest_to, NearestTo::Bodyguard);
        assert_eq!(own.scenario.obs_dim(), Config::default().scenario.obs_dim());
        assert_ne!(own.fingerprint(), Config::default().fingerprint());
        let default = serde_json::to_string(&Config::default().scenario.observation).unwrap();
        assert!(!default.contains("nearest_to"), "{default}");
        let e = Config::parse("[scenario.observation]\nnearest_to = \"guard\"\n").unwrap_err();
        assert!(e.0.contains("line 2") && e.0.contains("`bodyguard`") && !e.0.contains('\n'), "{e}");
        let text = "[scenario.observation]\nnearest_to = \"bodyguard\"\nshield_advice = true\nadvice_chooser = \"x.safetensors\"\n";
        let e = Config::parse(text).unwrap_err();
        assert!(e.0.contains("keep nearest_to = \"vip\""), "{e}");
    }

    #[test]
    fn defaults_are_the_paper_scale() {
        let c = Config::parse("").unwrap();
        assert_eq!(c.scenario.stores.len(), 12);
        assert_eq!(c.scenario.obs_dim(), 60);
        assert_eq!(c.scenario.act_dim(), 9);
        assert!((c.scenario.threat.decay - 100f32.ln()).abs() < 1e-6);
    }

    #[test]
    fn unknown_key_is_named_with_its_line() {
        let err = Config::parse("[scenario]\nbodyguards = 3\nbodygards = 2\n").unwrap_err().0;
        assert!(err.contains("line 3") && err.contains("bodygards"), "{err}");
        assert!(!err.contains('\n'));
    }

    #[test]
    fn negative_size_is_refused() {
        let err = Config::parse("[scenario.bodyguard]\nsize = -0.1\n").unwrap_err().0;
        assert!(err.contains("scenario.bodyguard.size"), "{err}");
    }

    #[test]
    fn a_run_of_no_episodes_is_refused() {
        let err = Config::parse("[run]\nepisodes = 0\n").unwrap_err().0;
        assert!(err.contains("run.episodes"), "{err}");
    }

    #[test]
    fn more_observed_bystanders_than_exist_is_refused() {
        let err =
            Config::parse("[scenario]\nbystanders = 3\n[scenario.observation]\nnearest_bystanders = 4\n")
                .unwrap_err()
                .0;
        assert!(err.contains("nearest_bystanders"), "{err}");
    }

    #[test]
    fn negative_exploration_noise_is_refused() {
        let err = Config::parse("[actor]\nexploration_noise = -1.0\n").unwrap_err().0;
        assert!(err.contains("actor.exploration_noise"), "{err}");
        assert_eq!(Config::parse("").unwrap().actor.exploration_noise, 1.0);
    }

    #[test]
    fn an_actor_reports_at_a_positive_period() {
        for bad in ["0.0", "-1.0", "nan", "inf", "1e20"] {
            let err = Config::parse(&format!("[actor]\nmetrics_every_secs = {bad}\n")).unwrap_err().0;
            assert!(err.contains("actor.metrics_every_secs") && !err.contains('\n'), "{err}");
        }
        assert_eq!(Config::parse("").unwrap().actor.metrics_every_secs, 1.0);
        assert_eq!(
            Config::parse("[actor]\nmetrics_every_secs = 0.2\n").unwrap().actor.metrics_every_secs,
            0.2
        );
    }

    #[test]
    fn fingerprint_tracks_the_scenario_not_the_run() {
        let a = Config::parse("").unwrap();
        let b = Config::parse("[run]\nseed = 7\nname = \"other\"\n").unwrap();
        let c = Config::parse("[scenario]\nbystanders = 9\n[scenario.observation]\nnearest_bystanders = 9\n")
            .unwrap();
        assert_eq!(a.fingerprint(), b.fingerprint());
        assert_ne!(a.fingerprint(), c.fingerprint());
    }

    #[test]
    fn a_residual_policy_needs_the_advice_it_adds_to() {
        let err = Config::parse("[policy]\nresidual = true\n").unwrap_err();
        assert!(err.to_string().contains("shield_advice"), "{err}");
        let c = Config::parse("[policy]\nresidual = true\n[scenario.observation]\nshield_advice = true\n")
            .unwrap();
        assert_eq!(c.scenario.obs_dim(), Config::default().scenario.obs_dim() + 2);
        assert_eq!(c.scenario.shield_advice_offset(), Some(c.scenario.obs_dim() - 2));
        assert_ne!(c.fingerprint(), Config::default().fingerprint());
    }
}
