//! The crowded mall: one world's plain data and its step, a short pipeline of named stages
//! (SPEC §3). The stages live in their own modules as functions over slices:
//! `steering` (scripted VIP and bystanders), `physics` (contact forces, integration),
//! `threat`, `reward` and `observe`.
//!
//! The world runs in f32: observations and networks are f32, a paper-scale episode is only 25
//! steps, and single precision halves the memory the hot loop touches. Physics matches the
//! reference formulas to 1e-5 relative (see `physics`'s tests).

pub mod lanes;
pub mod observe;
pub mod physics;
pub mod proximity;
pub mod reward;
pub mod steering;
pub mod threat;
pub mod timing;

use crate::rng::{mix, Rng};
use proto::config::{NearestTo, Scenario};
use rand::{Rng as _, SeedableRng};
use std::sync::Arc;
use steering::{Encounter, Errand, Intent};
use threat::StepThreat;
use timing::{Stage, StageTimes};

pub type Vec2 = nalgebra::Vector2<f32>;

/// What kind of entity an agent index is. Agents are stored VIP first, then bystanders, then
/// bodyguards; stores are static and do not collide.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Kind {
    Vip,
    Bystander,
    Bodyguard,
    Store,
}

/// What one step did.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepReport {
    pub threat: StepThreat,
    /// Bodyguards outside the ring this step.
    pub ring_violations: u32,
    /// The VIP touched its goal: the episode ends and this is a true terminal.
    pub terminal: bool,
    /// The step limit T was reached: the episode ends, but bootstrapping continues.
    pub truncated: bool,
}

impl StepReport {
    pub fn ended(&self) -> bool {
        self.terminal || self.truncated
    }
}

/// Running figures of the current episode (SPEC §3.5).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeStats {
    pub steps: u32,
    /// Σ_t residual threat (Bhatia's cumulative threat).
    pub residual_threat: f64,
    /// Σ_t total threat, ignoring blocking.
    pub total_threat: f64,
    /// Mean over bodyguards of each one's undiscounted return.
    pub return_mean: f64,
    /// Bodyguard-steps spent outside the ring.
    pub ring_violations: u32,
    /// Bystander-steps in contact with the VIP.
    pub contacts: u32,
    pub goal_reached: bool,
}

impl EpisodeStats {
    fn record(&mut self, report: &StepReport, rewards: &[f32]) {
        self.steps += 1;
        self.residual_threat += report.threat.residual as f64;
        self.total_threat += report.threat.total as f64;
        self.return_mean += rewards.iter().map(|&r| r as f64).sum::<f64>() / rewards.len() as f64;
        self.ring_violations += report.ring_violations;
        self.contacts += report.threat.contacts;
        self.goal_reached |= report.terminal;
    }
}

/// The direction from the VIP in which bodyguard `i` of `n` starts: evenly spaced, the first
/// at 360°/n as in the authors' code.
pub fn spawn_direction(i: usize, n: usize) -> Vec2 {
    let angle = std::f32::consts::TAU * (i + 1) as f32 / n as f32;
    Vec2::new(angle.cos(), angle.sin())
}

fn interaction_radius(s: &Scenario) -> f32 {
    let largest = s.vip.size.max(s.bystander.size).max(s.bodyguard.size);
    physics::contact_reach(2.0 * largest, &s.physics).max(s.vip.personal_space).max(s.bystander.lookahead)
}

/// One crowded mall.
#[derive(Debug, Clone)]
pub struct World {
    scenario: Arc<Scenario>,
    stores: Vec<Vec2>,
    /// Agent state, indexed VIP, bystanders, bodyguards.
    pos: Vec<Vec2>,
    vel: Vec<Vec2>,
    /// The force applied in the last step (kept for traces).
    force: Vec<Vec2>,
    size: Vec<f32>,
    max_speed: Vec<f32>,
    collides: Vec<bool>,
    /// Bodyguards' utterance state, `guards × dim_c`.
    utterance: Vec<f32>,
    vip_goal: usize,
    errands: Vec<Errand>,
    guards_present: bool,
    tuning: steering::CrowdTuning,
    /// Agents closer than this meet in stage 0: the reach of contacts, of the VIP's personal
    /// space and of the bystanders' lookahead.
    interaction_radius: f32,
    t: u32,
    episode_seed: u64,
    rng: Rng,
    stats: EpisodeStats,
    /// Each observer's bystanders in order of distance, kept from step to step (`gather_crowd`).
    crowd_orders: Vec<observe::CrowdOrder>,
    crowd: Vec<[f32; 4]>,
    crowd_threat: Vec<[f32; 2]>,
    crowd_closing: Vec<f32>,
    /// `shield`'s plan for this step, when the scenario observes its advice (its buffers are
    /// reused; no forces for ghost bodyguards).
    advice_plan: crate::policy::shield::Plan,
    /// The chooser whose movement replaces shield's in the advice, if the scenario names one.
    advice_chooser: Option<Arc<crate::policy::distilled::Distilled>>,
    chooser_scratch: crate::policy::distilled::Scratch,
    /// Stage 0's close pairs, for this step's positions.
    near: proximity::Proximity,
    intents: Vec<Intent>,
    encounters: Vec<Encounter>,
    /// Per bystander: within `arrive_radius` of its errand's target at the start of the step.
    arrived: Vec<bool>,
    /// The preferred velocities the scripted agents steer toward this step.
    v_pref: Vec<Vec2>,
    /// Time spent per stage, when profiling (`actor bench --stages`).
    timing: Option<Box<StageTimes>>,
}

impl World {
    /// A world for `scenario`, reset to the episode of `episode_seed`. With `guards_present`
    /// false the bodyguards are ghosts: they neither collide nor block (the `none` baseline).
    pub fn new(scenario: Arc<Scenario>, guards_present: bool, episode_seed: u64) -> World {
        let (nb, ng) = (scenario.bystanders, scenario.bodyguards);
        let n = 1 + nb + ng;
        let mut size = vec![scenario.vip.size];
        size.extend(std::iter::repeat_n(scenario.bystander.size, nb));
        size.extend(std::iter::repeat_n(scenario.bodyguard.size, ng));
        let mut max_speed = vec![scenario.vip.max_speed];
        max_speed.extend(std::iter::repeat_n(scenario.bystander.speed_limit, nb));
        max_speed.extend(std::iter::repeat_n(scenario.bodyguard.max_speed, ng));
        let mut collides = vec![true; 1 + nb];
        collides.extend(std::iter::repeat_n(guards_present, ng));
        let mut world = World {
            stores: scenario.stores.iter().map(|s| Vec2::new(s[0], s[1])).collect(),
            pos: vec![Vec2::zeros(); n],
            vel: vec![Vec2::zeros(); n],
            force: vec![Vec2::zeros(); n],
            size,
            max_speed,
            collides,
            utterance: vec![0.0; ng * scenario.bodyguard.dim_c],
            vip_goal: 0,
            errands: Vec::with_capacity(nb),
            guards_present,
            tuning: steering::CrowdTuning::new(&scenario.vip, &scenario.bystander),
            interaction_radius: interaction_radius(&scenario),
            t: 0,
            episode_seed,
            rng: Rng::seed_from_u64(episode_seed),
            stats: EpisodeStats::default(),
            crowd_orders: vec![
                observe::CrowdOrder::default();
                match scenario.observation.nearest_to {
                    NearestTo::Vip => 1,
                    NearestTo::Bodyguard => ng,
                }
            ],
            crowd: Vec::with_capacity(nb),
            crowd_threat: Vec::with_capacity(nb),
            crowd_closing: Vec::with_capacity(nb),
            advice_plan: Default::default(),
            // Every command reads the chooser when it loads its config (`cli::load_config`), so
            // this finds it loaded, or a file that has changed since.
            advice_chooser: crate::policy::distilled::advice_chooser(&scenario)
                .unwrap_or_else(|e| panic!("{e:#}")),
            chooser_scratch: Default::default(),
            near: proximity::Proximity::default(),
            intents: vec![Intent::STILL; n],
            encounters: vec![Encounter::default(); n],
            arrived: Vec::with_capacity(nb),
            v_pref: vec![Vec2::zeros(); 1 + nb],
            timing: None,
            scenario,
        };
        world.reset(episode_seed);
        world
    }

    /// Gives the world's random stream (bystanders' dwell times and next errands) a new seed,
    /// the state kept: a copy reseeded so plays the same present into another future.
    pub fn reseed_future(&mut self, seed: u64) {
        self.rng = Rng::seed_from_u64(mix(self.episode_seed, seed));
    }

    /// Replaces every bystander's errand by what an onlooker would guess from where it is and
    /// how it moves: a walking bystander heads for the store its velocity points at most
    /// nearly, at the speed it walks; a standing one stays for half the longest dwell. For
    /// planners that should not know the crowd's hidden intentions (`policy::planner`).
    pub fn guess_errands(&mut self) {
        let (s, inner) =
            (Arc::clone(&self.scenario), self.scenario.mall_half_size - self.scenario.bystander.size);
        for b in 0..self.errands.len() {
            let (pos, vel) = (self.pos[1 + b], self.vel[1 + b]);
            let speed = vel.norm();
            if speed < 1e-3 {
                // Not its own dwell: how long it has left is what an onlooker cannot see.
                self.errands[b].dwell_left = (s.bystander.dwell_max_steps / 2).max(1);
                continue;
            }
            let heading = |store: usize| {
                let to = self.store_target(store, inner) - pos;
                to.dot(&vel) / (to.norm() * speed).max(1e-9)
            };
            let store =
                (0..self.stores.len()).max_by(|&a, &b| heading(a).total_cmp(&heading(b))).unwrap_or(0);
            self.errands[b] = Errand {
                store,
                target: self.store_target(store, inner),
                speed: speed.clamp(s.bystander.min_speed, s.bystander.max_speed),
                dwell_left: 0,
            };
        }
    }

    /// Starts the episode of `episode_seed`: the same seed gives the same episode, bit for bit.
    pub fn reset(&mut self, episode_seed: u64) {
        self.episode_seed = episode_seed;
        self.rng = Rng::seed_from_u64(episode_seed);
        self.t = 0;
        self.stats = EpisodeStats::default();
        self.vel.fill(Vec2::zeros());
        self.force.fill(Vec2::zeros());
        self.utterance.fill(0.0);
        let s = Arc::clone(&self.scenario);
        let stores = self.stores.len();

        let start = self.rng.random_range(0..stores);
        self.vip_goal = (start + self.rng.random_range(1..stores)) % stores;
        let vip = self.stores[start];
        self.pos[0] = vip;

        for i in 0..s.bodyguards {
            let index = self.guard_index(i);
            self.pos[index] = vip + spawn_direction(i, s.bodyguards) * s.bodyguard.spawn_radius;
        }

        let inner = s.mall_half_size - s.bystander.size;
        self.errands.clear();
        for b in 0..s.bystanders {
            let index = 1 + b;
            self.pos[index] = self.free_spot(index, inner);
            let store = self.rng.random_range(0..stores);
            let speed = self.rng.random_range(s.bystander.min_speed..=s.bystander.max_speed);
            self.errands.push(Errand {
                store,
                target: self.store_target(store, inner),
                speed,
                dwell_left: 0,
            });
        }
    }

    /// A uniformly random point in the mall not overlapping anyone placed before `index`
    /// (after a bounded number of tries it settles for an overlap; contacts resolve it).
    fn free_spot(&mut self, index: usize, inner: f32) -> Vec2 {
        let mut spot = Vec2::zeros();
        for _ in 0..32 {
            spot = Vec2::new(self.rng.random_range(-inner..=inner), self.rng.random_range(-inner..=inner));
            // Squared distances: no square root per test (each episode's start pays ~100).
            let clear = |j: usize| {
                let gap = self.size[j] + self.size[index] + 0.01;
                (self.pos[j] - spot).norm_squared() > gap * gap
            };
            if (0..index).all(clear) && (self.guard_index(0)..self.pos.len()).all(clear) {
                break;
            }
        }
        spot
    }

    fn store_target(&self, store: usize, inner: f32) -> Vec2 {
        self.stores[store].map(|c| c.clamp(-inner, inner))
    }

    fn guard_index(&self, guard: usize) -> usize {
        1 + self.scenario.bystanders + guard
    }

    /// One step: every stage in order, then the threat and the bodyguards' rewards
    /// (`rewards` has one slot per bodyguard). `actions` holds `guards × act_dim` values.
    pub fn step(&mut self, actions: &[f32], rewards: &mut [f32]) -> StepReport {
        debug_assert_eq!(actions.len(), self.scenario.bodyguards * self.scenario.act_dim());
        let mut lap = timing::Lap::start(&self.timing);
        // No clearing of `force`: steering writes every scripted agent's afresh and the actions
        // every present bodyguard's; ghost bodyguards' stay at the zero `reset` gave them.
        self.find_close_pairs();
        lap.mark(&mut self.timing, Stage::ClosePairs);
        self.advance_errands();
        self.steer_scripted_agents();
        lap.mark(&mut self.timing, Stage::Steering);
        self.apply_bodyguard_actions(actions);
        self.add_contact_forces();
        lap.mark(&mut self.timing, Stage::Contacts);
        physics::integrate(
            &mut self.pos,
            &mut self.vel,
            &self.force,
            &self.max_speed,
            &self.scenario.physics,
        );
        self.confine_bystanders();
        self.t += 1;
        lap.mark(&mut self.timing, Stage::Integrate);

        let threat = self.assess_threat(None);
        let ring_violations = self.reward_bodyguards(threat.residual, rewards);
        lap.mark(&mut self.timing, Stage::ThreatAndReward);
        let vip_to_goal = (self.pos[0] - self.stores[self.vip_goal]).norm();
        let report = StepReport {
            threat,
            ring_violations,
            terminal: vip_to_goal <= self.scenario.vip.size + self.scenario.store_size,
            truncated: self.t >= self.scenario.episode_steps,
        };
        self.stats.record(&report, rewards);
        report
    }

    /// Stage 0: the pairs close enough to interact.
    fn find_close_pairs(&mut self) {
        self.near.compute(&self.pos, &self.collides, self.interaction_radius);
    }

    /// Bystanders that arrived start dwelling; those done dwelling choose another store.
    fn advance_errands(&mut self) {
        let params = &self.scenario.bystander;
        let (radius, dwell_steps) = (params.arrive_radius, params.dwell_min_steps..=params.dwell_max_steps);
        let nb = self.errands.len();
        steering::arrivals(&self.pos[1..=nb], &self.errands, radius, &mut self.arrived);
        for b in 0..nb {
            let errand = self.errands[b];
            // Most bystanders are on their way: one test, decided before the loop, skips them.
            if errand.dwell_left == 0 && !self.arrived[b] {
                continue;
            }
            if errand.dwell_left > 0 {
                self.errands[b].dwell_left -= 1;
                if errand.dwell_left == 1 {
                    self.choose_next_store(b);
                }
            } else {
                let dwell = self.rng.random_range(dwell_steps.clone());
                self.errands[b].dwell_left = dwell;
                if dwell == 0 {
                    self.choose_next_store(b);
                }
            }
        }
    }

    /// A uniformly random store other than the current one.
    fn choose_next_store(&mut self, b: usize) {
        let inner = self.scenario.mall_half_size - self.scenario.bystander.size;
        let n = self.stores.len();
        let store = (self.errands[b].store + 1 + self.rng.random_range(0..n - 1)) % n;
        self.errands[b].store = store;
        self.errands[b].target = self.store_target(store, inner);
    }

    /// Stage 1a: the VIP and the bystanders form intents, meet whoever is close (the VIP
    /// yields, bystanders keep right) and steer toward the resulting preferred velocity.
    fn steer_scripted_agents(&mut self) {
        let s = &self.scenario;
        let (nb, dt) = (s.bystanders, s.physics.dt);
        self.intents[0] = Intent::toward(self.pos[0], self.stores[self.vip_goal], s.vip.preferred_speed, dt);
        steering::errand_intents(&self.pos[1..=nb], &self.errands, dt, &mut self.intents[1..=nb]);
        self.encounters.fill(Encounter::default());
        let vip_factor = steering::scan_encounters(
            self.near.pairs(),
            &self.intents,
            1..=nb,
            &self.tuning,
            &s.vip,
            s.bystander.size,
            &mut self.encounters,
        );
        self.v_pref[0] = self.intents[0].velocity() * vip_factor;
        steering::bystanders_preferred_velocities(
            &self.pos,
            &self.vel,
            &self.intents,
            &self.encounters,
            1..=nb,
            &self.tuning,
            &s.bystander,
            &mut self.v_pref,
        );
        steering::steering_forces(
            &self.vel,
            &self.v_pref,
            &s.physics,
            s.vip.max_force,
            s.bystander.max_force,
            &mut self.force,
        );
    }

    /// Stage 1b: a bodyguard's soft one-hot movement `(stay, +x, −x, +y, −y)` becomes the force
    /// `sensitivity·(a1 − a2, a3 − a4)`; its utterance becomes its communication state.
    fn apply_bodyguard_actions(&mut self, actions: &[f32]) {
        let s = &self.scenario;
        let (act_dim, dim_c) = (s.act_dim(), s.bodyguard.dim_c);
        for (i, a) in actions.chunks_exact(act_dim).enumerate() {
            let index = self.guard_index(i);
            if self.guards_present {
                self.force[index] = Vec2::new(a[1] - a[2], a[3] - a[4]) * s.physics.sensitivity;
            }
            self.utterance[i * dim_c..(i + 1) * dim_c].copy_from_slice(&a[proto::config::MOVE_CHOICES..]);
        }
    }

    /// Stage 2: MPE contact forces between every colliding pair.
    fn add_contact_forces(&mut self) {
        let (seed, t) = (self.episode_seed, self.t as u64);
        let tie_break = |a: usize, b: usize| {
            let angle = (mix(mix(seed, t), (a * 4096 + b) as u64) >> 40) as f32 / (1u64 << 24) as f32;
            let angle = angle * std::f32::consts::TAU;
            Vec2::new(angle.cos(), angle.sin())
        };
        physics::add_contact_forces(
            self.near.pairs(),
            &self.size,
            &self.scenario.physics,
            tie_break,
            &mut self.force,
        );
    }

    /// Stage 4: bystanders never leave the mall.
    fn confine_bystanders(&mut self) {
        let inner = self.scenario.mall_half_size - self.scenario.bystander.size;
        let bystanders = 1..=self.scenario.bystanders;
        steering::confine_all(&mut self.pos[bystanders.clone()], &mut self.vel[bystanders], inner);
    }

    /// The residual and total threat now; `blocked` receives per-bystander flags if given.
    pub fn assess_threat(&self, blocked: Option<&mut Vec<bool>>) -> StepThreat {
        let s = &self.scenario;
        let guards: &[Vec2] = if self.guards_present { self.guard_positions() } else { &[] };
        let scene = threat::Scene {
            vip: self.pos[0],
            vip_size: s.vip.size,
            bystanders: self.bystander_positions(),
            bystander_size: s.bystander.size,
            guards,
            guard_size: s.bodyguard.size,
        };
        threat::assess(&scene, &s.threat, blocked)
    }

    /// Writes each bodyguard's reward; returns how many are outside the ring.
    fn reward_bodyguards(&self, residual: f32, rewards: &mut [f32]) -> u32 {
        let s = &self.scenario;
        let dim_c = s.bodyguard.dim_c;
        let mut violations = 0;
        for (i, r) in rewards.iter_mut().enumerate() {
            let guard = self.pos[self.guard_index(i)];
            let said = &self.utterance[i * dim_c..(i + 1) * dim_c];
            *r = reward::reward(residual, guard, self.pos[0], said, &s.reward);
            violations += (reward::ring_term(guard, self.pos[0], &s.reward) < 0.0) as u32;
        }
        violations
    }

    /// Writes every bodyguard's observation, `guards × obs_dim`, into `out`.
    pub fn observe(&mut self, out: &mut [f32]) {
        let mut lap = timing::Lap::start(&self.timing);
        self.write_observations(out);
        lap.mark(&mut self.timing, Stage::Observe);
    }

    fn write_observations(&mut self, out: &mut [f32]) {
        if self.scenario.observation.shield_advice && self.guards_present {
            let mut plan = std::mem::take(&mut self.advice_plan);
            crate::policy::shield::advise(self, &mut plan);
            self.advice_plan = plan;
        } else {
            self.advice_plan.forces.clear();
        }
        let (guards, dim) = (self.scenario.bodyguards, self.scenario.obs_dim());
        // Where the advice starts in a row (the row's end when none is observed).
        let seen = self.scenario.shield_advice_offset().unwrap_or(dim);
        let each_its_own = self.scenario.observation.nearest_to == NearestTo::Bodyguard;
        if !each_its_own {
            self.gather_crowd(0, self.pos[0]);
        }
        for (i, row) in out.chunks_exact_mut(dim).take(guards).enumerate() {
            if each_its_own {
                self.gather_crowd(i, self.pos[self.guard_index(i)]);
            }
            self.observe_row(i, row, seen);
        }
        if let (Some(chooser), true) = (&self.advice_chooser, self.guards_present) {
            let team = &mut out[..guards * dim];
            crate::policy::distilled::choose_advice(chooser, team, dim, seen, &mut self.chooser_scratch);
        }
    }

    /// Fills the observed crowd (`crowd`, and its threat features and closing speeds where
    /// the scenario observes them) with the K bystanders nearest `centre`, keeping their order
    /// from step to step in `crowd_orders[slot]`: slot 0 for the VIP's shared view, one slot
    /// per bodyguard with `nearest_to = "bodyguard"`.
    fn gather_crowd(&mut self, slot: usize, centre: Vec2) {
        let s = &self.scenario;
        let nb = s.bystanders;
        let order = &mut self.crowd_orders[slot];
        order.update(centre, &self.pos[1..=nb]);
        let k = s.observation.nearest_bystanders;
        observe::crowd_block(order, &self.pos[1..=nb], &self.vel[1..=nb], k, &mut self.crowd);
        self.crowd_threat.clear();
        if s.observation.threat_features {
            let first_guard = self.guard_index(0);
            let guards: &[Vec2] = if self.guards_present { &self.pos[first_guard..] } else { &[] };
            let contact = s.vip.size + s.bystander.size;
            let vip = self.pos[0];
            self.crowd_threat.extend(self.crowd.iter().map(|b| {
                let b = Vec2::new(b[0], b[1]);
                let tl = threat::threat_level((b - vip).norm(), contact, &s.threat);
                let blocked = guards.iter().any(|&g| threat::disc_cuts_segment(g, s.bodyguard.size, b, vip));
                [tl, blocked as u8 as f32]
            }));
        }
        self.crowd_closing.clear();
        if s.observation.closing_speeds {
            let (vip, vip_vel) = (self.pos[0], self.vel[0]);
            self.crowd_closing.extend(
                self.crowd.iter().map(|b| {
                    observe::closing_speed(Vec2::new(b[0], b[1]), Vec2::new(b[2], b[3]), vip, vip_vel)
                }),
            );
        }
    }

    /// Writes bodyguard `i`'s row: its observation of the gathered crowd in `row[..seen]`, then
    /// the advice.
    fn observe_row(&self, i: usize, row: &mut [f32], seen: usize) {
        let s = &self.scenario;
        let guards = self.guard_index(0)..self.pos.len();
        let inputs = observe::ObservationInputs {
            vip_pos: self.pos[0],
            vip_vel: self.vel[0],
            vip_goal: self.stores[self.vip_goal],
            guard_pos: &self.pos[guards.clone()],
            guard_vel: &self.vel[guards],
            teammates: s.observation.teammates,
            utterances: &self.utterance,
            dim_c: s.bodyguard.dim_c,
            crowd: &self.crowd,
            crowd_threat: &self.crowd_threat,
            crowd_closing: &self.crowd_closing,
        };
        let (observed, advice) = row.split_at_mut(seen);
        observe::observe(&inputs, i, observed);
        let force = self.advice_plan.forces.get(i);
        let movement = force.map_or([0.0; 2], |&f| crate::policy::shield::movement_of(f, s));
        advice.copy_from_slice(&movement[..advice.len()]);
    }

    /// Starts counting the time each stage takes (adds two clock reads per stage).
    pub fn enable_stage_timing(&mut self) {
        self.timing.get_or_insert_with(Default::default);
    }

    pub fn stage_times(&self) -> Option<&StageTimes> {
        self.timing.as_deref()
    }

    /// `shield`'s plan for the current state, when the scenario observes its advice (the
    /// world made it for the observation): a `shield` with the default tuning acts on it
    /// instead of planning again.
    pub fn shield_plan(&self) -> Option<&crate::policy::shield::Plan> {
        (self.scenario.observation.shield_advice && self.guards_present).then_some(&self.advice_plan)
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }
    pub fn t(&self) -> u32 {
        self.t
    }
    pub fn episode_seed(&self) -> u64 {
        self.episode_seed
    }
    pub fn stats(&self) -> &EpisodeStats {
        &self.stats
    }
    pub fn guards_present(&self) -> bool {
        self.guards_present
    }
    pub fn vip_position(&self) -> Vec2 {
        self.pos[0]
    }
    pub fn vip_velocity(&self) -> Vec2 {
        self.vel[0]
    }
    pub fn vip_goal(&self) -> Vec2 {
        self.stores[self.vip_goal]
    }
    pub fn bystander_positions(&self) -> &[Vec2] {
        &self.pos[1..=self.scenario.bystanders]
    }
    pub fn bystander_velocities(&self) -> &[Vec2] {
        &self.vel[1..=self.scenario.bystanders]
    }
    pub fn guard_positions(&self) -> &[Vec2] {
        &self.pos[self.guard_index(0)..]
    }
    pub fn guard_velocities(&self) -> &[Vec2] {
        &self.vel[self.guard_index(0)..]
    }
    pub fn stores(&self) -> &[Vec2] {
        &self.stores
    }
    pub fn utterances(&self) -> &[f32] {
        &self.utterance
    }

    /// Every agent with its kind, position, velocity, size and last applied force.
    pub fn agents(&self) -> impl Iterator<Item = (Kind, Vec2, Vec2, f32, Vec2)> + '_ {
        let nb = self.scenario.bystanders;
        (0..self.pos.len()).map(move |i| {
            let kind = match i {
                0 => Kind::Vip,
                i if i <= nb => Kind::Bystander,
                _ => Kind::Bodyguard,
            };
            (kind, self.pos[i], self.vel[i], self.size[i], self.force[i])
        })
    }
}

#[cfg(test)]
mod tests;
