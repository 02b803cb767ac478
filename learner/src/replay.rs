//! The replay buffer: a preallocated ring of transitions, sampled uniformly with one index set
//! for every agent (MADDPG trains each critic on the joint transition, so agent i's row b and
//! agent j's row b must be the same environment step).
//!
//! A transition is one environment step of the whole team. Arrays are plain contiguous `f32`
//! (`obs` is `capacity × agents × obs_dim`, and so on) so that inserting is a copy, sampling a
//! gather, and a checkpoint can write them out as they are.
//!
//! For n-step targets (`[maddpg] n_step`) each transition also knows its successor: the next
//! step of the same actor's env in the same episode, linked on arrival (`insert_batch`) when
//! its observation is exactly the one the predecessor led to, so a lost or dropped batch
//! breaks the chain instead of joining steps that did not follow each other. A link names the
//! successor's slot and insertion serial, and holds only while that slot still holds it.

use anyhow::{bail, ensure};
use proto::wire::TransitionBatch;
use rand::Rng as _;
use rand_xoshiro::Xoshiro256PlusPlus;
use std::collections::HashMap;
use tch::{Device, Kind, Tensor};

/// A sampled minibatch, sample-major as stored (`B` = batch size, `A` = agents).
pub struct Batch {
    /// `[B, A, obs_dim]`.
    pub obs: Tensor,
    /// `[B, A, act_dim]`: the soft one-hot actions the actors took.
    pub act: Tensor,
    /// `[B, A]`.
    pub rew: Tensor,
    /// `[B, A, obs_dim]`.
    pub next_obs: Tensor,
    /// `[B]`: 1 where the step was a true terminal (never for truncation at T).
    pub done: Tensor,
    /// The steps after these in their episodes, for n-step targets (`sample_n_step`).
    pub ahead: Option<Ahead>,
}

/// The `n − 1` steps after a sampled minibatch's, each a `Batch` of the same samples one step
/// further. Where a sample's chain stops sooner (its episode ended, or what the buffer holds
/// of it), its later steps repeat its last one, so the last step's `next_obs` and `done` are
/// always what an n-step target bootstraps from; `reached` says which steps are real.
pub struct Ahead {
    /// Steps 1, 2, …, n − 1 after the sampled one. Their `obs` are the previous step's
    /// `next_obs` (true where reached; never read otherwise), and their own `ahead` is `None`.
    pub steps: Vec<Batch>,
    /// `[B]` per step: 1 where the sample's episode reached that step.
    pub reached: Vec<Tensor>,
}

/// No successor.
const NONE: u64 = u64::MAX;

/// The newest transition of one actor's env, which the env's next step links to.
#[derive(Clone, Copy)]
struct ChainEnd {
    episode: u64,
    slot: usize,
    serial: u64,
}

/// A fixed-capacity ring: once full, each insert overwrites the oldest transition.
pub struct ReplayBuffer {
    capacity: usize,
    agents: usize,
    obs_dim: usize,
    act_dim: usize,
    pub(crate) obs: Vec<f32>,
    pub(crate) act: Vec<f32>,
    pub(crate) rew: Vec<f32>,
    pub(crate) next_obs: Vec<f32>,
    pub(crate) done: Vec<f32>,
    /// Where the next transition goes.
    pub(crate) cursor: usize,
    pub(crate) len: usize,
    /// Transitions ever inserted (a counter for replay ratios; it survives wraparound).
    pub(crate) inserted: u64,
    /// Per slot: the insertion serial (the `inserted` count before it) of what it holds.
    pub(crate) serial: Vec<u64>,
    /// Per slot: the successor's slot and serial (`NONE` for none); see the module doc.
    pub(crate) successor: Vec<u64>,
    pub(crate) successor_serial: Vec<u64>,
    /// Per actor and env: where its chain ends now.
    chain_ends: HashMap<String, HashMap<u32, ChainEnd>>,
}

impl ReplayBuffer {
    /// An empty buffer for `capacity` transitions of `agents` agents. The arrays are allocated
    /// zeroed up front (the OS maps their pages lazily, so resident memory grows as it fills).
    pub fn new(
        capacity: usize,
        agents: usize,
        obs_dim: usize,
        act_dim: usize,
    ) -> anyhow::Result<ReplayBuffer> {
        ensure!(capacity > 0, "replay capacity must be at least 1");
        ensure!(
            agents > 0 && obs_dim > 0 && act_dim > 0,
            "replay needs at least one agent, observation and action"
        );
        // In 4-byte units: the floats, and the three u64 link arrays at two units each.
        let per_transition = agents * (2 * obs_dim + act_dim + 1) + 1 + 3 * 2;
        ensure!(
            capacity.checked_mul(per_transition).is_some_and(|n| n <= isize::MAX as usize / 4),
            "replay capacity {capacity} is too large to allocate"
        );
        Ok(ReplayBuffer {
            capacity,
            agents,
            obs_dim,
            act_dim,
            obs: vec![0.0; capacity * agents * obs_dim],
            act: vec![0.0; capacity * agents * act_dim],
            rew: vec![0.0; capacity * agents],
            next_obs: vec![0.0; capacity * agents * obs_dim],
            done: vec![0.0; capacity],
            cursor: 0,
            len: 0,
            inserted: 0,
            serial: vec![NONE; capacity],
            successor: vec![NONE; capacity],
            successor_serial: vec![NONE; capacity],
            chain_ends: HashMap::new(),
        })
    }

    /// Stores one team transition: `obs` and `next_obs` are `agents × obs_dim`, `act` is
    /// `agents × act_dim`, `rew` is `agents`. `done` is a true terminal only: an episode
    /// truncated at T must be inserted with `done = false` so that its value is bootstrapped.
    pub fn insert(
        &mut self,
        obs: &[f32],
        act: &[f32],
        rew: &[f32],
        next_obs: &[f32],
        done: bool,
    ) -> anyhow::Result<()> {
        let (o, u, a) = (self.agents * self.obs_dim, self.agents * self.act_dim, self.agents);
        if obs.len() != o || next_obs.len() != o || act.len() != u || rew.len() != a {
            bail!(
                "transition has obs {} / next obs {} / act {} / rew {} floats, \
                 the buffer expects {o} / {o} / {u} / {a}",
                obs.len(),
                next_obs.len(),
                act.len(),
                rew.len()
            );
        }
        let i = self.cursor;
        self.obs[i * o..(i + 1) * o].copy_from_slice(obs);
        self.next_obs[i * o..(i + 1) * o].copy_from_slice(next_obs);
        self.act[i * u..(i + 1) * u].copy_from_slice(act);
        self.rew[i * a..(i + 1) * a].copy_from_slice(rew);
        self.done[i] = if done { 1.0 } else { 0.0 };
        self.serial[i] = self.inserted;
        self.successor[i] = NONE;
        self.cursor = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.inserted += 1;
        Ok(())
    }

    /// Stores every transition of an actor's batch, after checking it against the buffer's
    /// dimensions (nothing malformed reaches the arrays), each linked to its predecessor in
    /// its episode where that is still held. Returns how many were stored.
    pub fn insert_batch(&mut self, batch: &TransitionBatch) -> anyhow::Result<usize> {
        batch.validate(self.agents, self.obs_dim, self.act_dim)?;
        let mut ends = self.chain_ends.remove(&batch.actor).unwrap_or_default();
        for t in 0..batch.len() {
            let (obs, next_obs) =
                (batch.observation(batch.obs_row[t]), batch.observation(batch.next_obs_row[t]));
            let (slot, serial) = (self.cursor, self.inserted);
            self.insert(obs, batch.action(t), batch.reward(t), next_obs, batch.terminal[t])?;
            let episode = batch.episode[t];
            if let Some(end) = ends.get(&batch.env[t]).filter(|end| end.episode == episode) {
                let o = self.agents * self.obs_dim;
                let held = self.serial[end.slot] == end.serial;
                if held
                    && self.done[end.slot] == 0.0
                    && self.next_obs[end.slot * o..(end.slot + 1) * o] == *obs
                {
                    self.successor[end.slot] = slot as u64;
                    self.successor_serial[end.slot] = serial;
                }
            }
            ends.insert(batch.env[t], ChainEnd { episode, slot, serial });
        }
        self.chain_ends.insert(batch.actor.clone(), ends);
        Ok(batch.len())
    }

    /// The slot holding `slot`'s successor, while it still does.
    fn successor_of(&self, slot: usize) -> Option<usize> {
        let next = self.successor[slot];
        (next != NONE && self.serial[next as usize] == self.successor_serial[slot]).then_some(next as usize)
    }

    /// `batch_size` transitions drawn uniformly with replacement (as the reference's
    /// `make_index`), the same rows for every agent, as tensors on `device`.
    pub fn sample(
        &self,
        batch_size: usize,
        rng: &mut Xoshiro256PlusPlus,
        device: Device,
    ) -> anyhow::Result<Batch> {
        self.sample_n_step(batch_size, 1, rng, device)
    }

    /// `sample`, with the `n − 1` steps after each sample in its episode (`Batch::ahead`;
    /// none for `n = 1`). The same rows are drawn as by `sample`.
    pub fn sample_n_step(
        &self,
        batch_size: usize,
        n: usize,
        rng: &mut Xoshiro256PlusPlus,
        device: Device,
    ) -> anyhow::Result<Batch> {
        ensure!(self.len > 0, "cannot sample from an empty replay buffer");
        ensure!(batch_size > 0, "cannot sample a batch of 0");
        let rows: Vec<usize> = (0..batch_size).map(|_| rng.random_range(0..self.len)).collect();
        self.batch_at(rows, n, device)
    }

    /// The transitions in slots `rows` (each below `len`), with the `n − 1` steps after each
    /// as `sample_n_step` gives them: how a sampler other than the uniform one (`priority`)
    /// reads its draw.
    pub fn batch_at(&self, mut rows: Vec<usize>, n: usize, device: Device) -> anyhow::Result<Batch> {
        ensure!(!rows.is_empty(), "cannot sample a batch of 0");
        ensure!(n > 0, "an n-step sample needs n ≥ 1");
        ensure!(rows.iter().all(|&r| r < self.len), "a sampled slot is beyond the {} held", self.len);
        let batch_size = rows.len();
        let (b, a) = (batch_size as i64, self.agents as i64);
        let (o, u) = (self.obs_dim as i64, self.act_dim as i64);
        let step = |rows: &[usize], obs: Tensor| Batch {
            obs,
            act: gather(&self.act, rows, &[b, a, u], device),
            rew: gather(&self.rew, rows, &[b, a], device),
            next_obs: gather(&self.next_obs, rows, &[b, a, o], device),
            done: gather(&self.done, rows, &[b], device),
            ahead: None,
        };
        let mut first = step(&rows, gather(&self.obs, &rows, &[b, a, o], device));
        if n == 1 {
            return Ok(first);
        }
        let mut going = vec![true; batch_size];
        let (mut steps, mut reached) = (Vec::with_capacity(n - 1), Vec::with_capacity(n - 1));
        for _ in 1..n {
            for (row, going) in rows.iter_mut().zip(&mut going) {
                match self.successor_of(*row) {
                    Some(next) if *going => *row = next,
                    _ => *going = false,
                }
            }
            let mask: Vec<f32> = going.iter().map(|&g| g as u8 as f32).collect();
            reached.push(Tensor::from_slice(&mask).to_device(device));
            let previous: &Batch = steps.last().unwrap_or(&first);
            let obs = previous.next_obs.shallow_clone();
            steps.push(step(&rows, obs));
        }
        first.ahead = Some(Ahead { steps, reached });
        Ok(first)
    }

    /// Transitions held now (at most `capacity`).
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transitions inserted since the buffer was created (or since the run began, after a
    /// resume), including those already overwritten.
    pub fn inserted(&self) -> u64 {
        self.inserted
    }

    /// `(agents, obs_dim, act_dim)`.
    pub fn dims(&self) -> (usize, usize, usize) {
        (self.agents, self.obs_dim, self.act_dim)
    }

    /// Bytes the arrays take at full capacity (what the buffer will occupy once full).
    pub fn memory_bytes(&self) -> usize {
        let floats = self.obs.len() + self.act.len() + self.rew.len() + self.next_obs.len() + self.done.len();
        4 * floats + 8 * (self.serial.len() + self.successor.len() + self.successor_serial.len())
    }
}

/// Rows fetched ahead of the one being copied: random rows of a large buffer miss every cache,
/// and asking for the next rows early overlaps those misses (sampling 1024 of 250,000 paper-scale
/// transitions: 0.86 ms plainly, 0.69 ms gathered per field into the tensor, 0.51 ms prefetched).
const PREFETCH_AHEAD: usize = 8;

/// Asks the CPU to start loading `data` into cache.
#[inline]
fn prefetch(data: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    for line in data.chunks(16) {
        // SAFETY: prefetching is a hint that never faults; the pointer is in bounds anyway.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(line.as_ptr().cast())
        };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = data;
}

/// `rows` of `array` (rows of `shape[1..]` floats) as one `shape` tensor on `device`, gathered
/// straight into the tensor's memory.
fn gather(array: &[f32], rows: &[usize], shape: &[i64], device: Device) -> Tensor {
    let row: usize = shape[1..].iter().product::<i64>() as usize;
    let tensor = Tensor::empty(shape, (Kind::Float, Device::Cpu));
    // SAFETY: `tensor` was just allocated on the CPU, contiguous, with `rows.len() · row` f32
    // elements, and nothing else refers to its memory yet.
    let out = unsafe { std::slice::from_raw_parts_mut(tensor.data_ptr() as *mut f32, rows.len() * row) };
    for (i, (dst, &r)) in out.chunks_exact_mut(row).zip(rows).enumerate() {
        if let Some(&next) = rows.get(i + PREFETCH_AHEAD) {
            prefetch(&array[next * row..(next + 1) * row]);
        }
        dst.copy_from_slice(&array[r * row..(r + 1) * row]);
    }
    tensor.to_device(device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// A transition whose every float encodes its sequence number `k`, so rows can be traced.
    fn insert_numbered(buffer: &mut ReplayBuffer, k: usize) {
        let (a, o, u) = buffer.dims();
        let v = k as f32;
        buffer
            .insert(&vec![v; a * o], &vec![v; a * u], &vec![v; a], &vec![v + 0.5; a * o], k % 2 == 1)
            .unwrap();
    }

    /// One step of a test chain: `(env, episode, step, terminal)`.
    type Step = (u32, u64, u32, bool);

    /// The one-float observation of `env`'s `step` in `episode`, distinct for every step.
    fn step_obs(env: u32, episode: u64, step: u32) -> f32 {
        (1000 * env + 100 * (episode % 10) as u32 + step) as f32
    }

    /// `actor`'s batch of 1-agent, 1-float transitions: each leads to its next step's
    /// observation, and its reward is its step.
    fn chain_batch(actor: &str, steps: &[Step]) -> TransitionBatch {
        let mut batch = TransitionBatch {
            actor: actor.into(),
            agents: 1,
            obs_dim: 1,
            act_dim: 1,
            sent: steps.len() as u64,
            ..TransitionBatch::default()
        };
        for (t, &(env, episode, step, terminal)) in steps.iter().enumerate() {
            batch.observations.0.extend([step_obs(env, episode, step), step_obs(env, episode, step + 1)]);
            batch.obs_row.push(2 * t as u32);
            batch.next_obs_row.push(2 * t as u32 + 1);
            batch.actions.0.push(0.0);
            batch.rewards.0.push(step as f32);
            batch.terminal.push(terminal);
            batch.env.push(env);
            batch.episode.push(episode);
            batch.policy_version.push(0);
        }
        batch
    }

    fn floats(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()
    }

    /// Two envs' episodes interleaved over two batches, one ending on a terminal: every n-step
    /// sample follows its own env to the end of its episode and no further.
    #[test]
    fn n_step_samples_follow_each_env_through_its_episode() {
        let steps: Vec<Step> = vec![
            (0, 0, 0, false),
            (1, 7, 0, false),
            (0, 0, 1, false),
            (1, 7, 1, false),
            (0, 0, 2, false),
            (1, 7, 2, true),
            (0, 0, 3, false),
            (1, 8, 0, false),
            (0, 0, 4, false),
            (1, 8, 1, false),
        ];
        let mut buffer = ReplayBuffer::new(64, 1, 1, 1).unwrap();
        buffer.insert_batch(&chain_batch("a", &steps[..5])).unwrap();
        buffer.insert_batch(&chain_batch("a", &steps[5..])).unwrap();
        let has_next = |&(env, episode, step, terminal): &Step| {
            !terminal && steps.iter().any(|&(e, p, s, _)| (e, p, s) == (env, episode, step + 1))
        };
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let n = 3;
        let batch = buffer.sample_n_step(256, n, &mut rng, Device::Cpu).unwrap();
        let ahead = batch.ahead.as_ref().unwrap();
        let obs = floats(&batch.obs);
        let rewards: Vec<Vec<f32>> =
            std::iter::once(&batch).chain(&ahead.steps).map(|step| floats(&step.rew)).collect();
        let reached: Vec<Vec<f32>> = ahead.reached.iter().map(floats).collect();
        let last = ahead.steps.last().unwrap();
        let (last_next, last_done) = (floats(&last.next_obs), floats(&last.done));
        let mut followed = 0;
        for b in 0..256 {
            let mut step = *steps.iter().find(|&&(e, p, s, _)| step_obs(e, p, s) == obs[b]).unwrap();
            for k in 1..n {
                let goes = has_next(&step) && (k == 1 || reached[k - 2][b] == 1.0);
                assert_eq!(reached[k - 1][b], goes as u8 as f32, "sample {b} at step {k} of {step:?}");
                if goes {
                    step = *steps
                        .iter()
                        .find(|&&(e, p, s, _)| (e, p, s) == (step.0, step.1, step.2 + 1))
                        .unwrap();
                    followed += 1;
                }
                assert_eq!(rewards[k][b], step.2 as f32, "step {k} of sample {b} repeats its last one");
            }
            assert_eq!(last_next[b], step_obs(step.0, step.1, step.2 + 1));
            assert_eq!(last_done[b], step.3 as u8 as f32);
        }
        assert!(followed > 100, "the samples followed {followed} links");
        let plain = buffer.sample(256, &mut Xoshiro256PlusPlus::seed_from_u64(7), Device::Cpu).unwrap();
        assert_eq!(floats(&plain.obs), obs, "n-step sampling draws the rows plain sampling does");
        assert!(plain.ahead.is_none());
    }

    /// A step whose predecessor was lost, or that another actor sent, starts a new chain.
    #[test]
    fn chains_break_where_steps_are_missing_or_another_actors() {
        let mut buffer = ReplayBuffer::new(64, 1, 1, 1).unwrap();
        buffer.insert_batch(&chain_batch("a", &[(0, 0, 0, false), (0, 0, 1, false)])).unwrap();
        // Actor b's step 2 starts where a's step 1 leads, in the same env and episode numbers.
        buffer.insert_batch(&chain_batch("b", &[(0, 0, 2, false)])).unwrap();
        // a's step 2 was lost; its step 3 arrives.
        buffer.insert_batch(&chain_batch("a", &[(0, 0, 3, false), (0, 0, 4, false)])).unwrap();
        let links: Vec<Option<usize>> = (0..5).map(|slot| buffer.successor_of(slot)).collect();
        assert_eq!(links, [Some(1), None, None, Some(4), None]);
    }

    /// A link holds only while its successor's slot holds that successor.
    #[test]
    fn an_overwritten_successor_is_not_followed() {
        let mut buffer = ReplayBuffer::new(3, 1, 1, 1).unwrap();
        buffer
            .insert_batch(&chain_batch("a", &[(0, 0, 0, false), (0, 0, 1, false), (0, 0, 2, false)]))
            .unwrap();
        assert_eq!(buffer.successor_of(0), Some(1));
        // As after a resume into a larger buffer: the next insert lands on a successor (slot 1)
        // before its predecessor (slot 0) is overwritten.
        buffer.cursor = 1;
        buffer.insert_batch(&chain_batch("b", &[(5, 0, 0, false)])).unwrap();
        assert_eq!(buffer.successor_of(0), None);
        // a's step 3 overwrites its own chain end (slot 2) and must not link to itself.
        buffer.insert_batch(&chain_batch("a", &[(0, 0, 3, false)])).unwrap();
        assert_eq!((0..3).map(|slot| buffer.successor_of(slot)).collect::<Vec<_>>(), [None; 3]);
        let batch =
            buffer.sample_n_step(64, 2, &mut Xoshiro256PlusPlus::seed_from_u64(1), Device::Cpu).unwrap();
        assert!(floats(&batch.ahead.unwrap().reached[0]).iter().all(|&r| r == 0.0));
    }

    #[test]
    fn wraparound_keeps_the_newest_transitions() {
        let mut buffer = ReplayBuffer::new(5, 2, 3, 2).unwrap();
        for k in 0..12 {
            insert_numbered(&mut buffer, k);
        }
        assert_eq!((buffer.len(), buffer.inserted()), (5, 12));
        let mut held: Vec<f32> = buffer.obs.chunks(6).map(|row| row[0]).collect();
        held.sort_by(f32::total_cmp);
        assert_eq!(held, [7.0, 8.0, 9.0, 10.0, 11.0]);
    }

    #[test]
    fn sampling_returns_only_inserted_rows_whole() {
        let mut buffer = ReplayBuffer::new(100, 3, 4, 2).unwrap();
        for k in 1..=7 {
            insert_numbered(&mut buffer, k);
        }
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let batch = buffer.sample(256, &mut rng, Device::Cpu).unwrap();
        assert_eq!(batch.obs.size(), [256, 3, 4]);
        let obs = Vec::<f32>::try_from(batch.obs.flatten(0, -1)).unwrap();
        let next_obs = Vec::<f32>::try_from(batch.next_obs.flatten(0, -1)).unwrap();
        let act = Vec::<f32>::try_from(batch.act.flatten(0, -1)).unwrap();
        let rew = Vec::<f32>::try_from(batch.rew.flatten(0, -1)).unwrap();
        let done = Vec::<f32>::try_from(batch.done).unwrap();
        let mut seen = std::collections::BTreeSet::new();
        for b in 0..256 {
            let k = obs[b * 12];
            assert!((1.0..=7.0).contains(&k), "row {b} holds {k}, never inserted");
            assert!(obs[b * 12..(b + 1) * 12].iter().all(|&v| v == k), "row {b} mixes transitions");
            assert!(next_obs[b * 12..(b + 1) * 12].iter().all(|&v| v == k + 0.5));
            assert!(act[b * 6..(b + 1) * 6].iter().chain(&rew[b * 3..(b + 1) * 3]).all(|&v| v == k));
            assert_eq!(done[b], (k as usize % 2) as f32);
            seen.insert(k as usize);
        }
        assert_eq!(seen.len(), 7, "uniform sampling of 256 from 7 rows misses none");
    }

    #[test]
    fn sampling_is_deterministic_for_a_seed() {
        let mut buffer = ReplayBuffer::new(50, 1, 2, 1).unwrap();
        (0..50).for_each(|k| insert_numbered(&mut buffer, k));
        let draw = |seed| {
            let batch = buffer.sample(32, &mut Xoshiro256PlusPlus::seed_from_u64(seed), Device::Cpu).unwrap();
            Vec::<f32>::try_from(batch.rew.flatten(0, -1)).unwrap()
        };
        assert_eq!(draw(1), draw(1));
        assert_ne!(draw(1), draw(2));
    }

    #[test]
    fn memory_figure_counts_every_array_at_capacity() {
        let buffer = ReplayBuffer::new(1000, 3, 60, 9).unwrap();
        // obs + next obs (2·3·60) + act (3·9) + rew (3) + done (1) floats per transition, and
        // its serial and successor's slot and serial.
        assert_eq!(buffer.memory_bytes(), 1000 * (4 * (360 + 27 + 3 + 1) + 3 * 8));
    }

    #[test]
    fn misshapen_transitions_and_empty_sampling_are_errors() {
        let mut buffer = ReplayBuffer::new(4, 2, 3, 2).unwrap();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(0);
        assert!(buffer.sample(1, &mut rng, Device::Cpu).is_err());
        assert!(buffer.insert(&[0.0; 6], &[0.0; 4], &[0.0; 2], &[0.0; 5], false).is_err());
        assert!(ReplayBuffer::new(0, 1, 1, 1).is_err());
        assert_eq!(buffer.len(), 0);
    }
}
