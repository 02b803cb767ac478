//! The replay buffer: a preallocated ring of transitions, sampled uniformly with one index set
//! for every agent (MADDPG trains each critic on the joint transition, so agent i's row b and
//! agent j's row b must be the same environment step).
//!
//! A transition is one environment step of the whole team. Arrays are plain contiguous `f32`
//! (`obs` is `capacity × agents × obs_dim`, and so on) so that inserting is a copy, sampling a
//! gather, and a checkpoint can write them out as they are.

use anyhow::{bail, ensure};
use proto::wire::TransitionBatch;
use rand::Rng as _;
use rand_xoshiro::Xoshiro256PlusPlus;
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
        let per_transition = agents * (2 * obs_dim + act_dim + 1) + 1;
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
        self.cursor = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.inserted += 1;
        Ok(())
    }

    /// Stores every transition of an actor's batch, after checking it against the buffer's
    /// dimensions (nothing malformed reaches the arrays). Returns how many were stored.
    pub fn insert_batch(&mut self, batch: &TransitionBatch) -> anyhow::Result<usize> {
        batch.validate(self.agents, self.obs_dim, self.act_dim)?;
        for t in 0..batch.len() {
            let (obs, next_obs) =
                (batch.observation(batch.obs_row[t]), batch.observation(batch.next_obs_row[t]));
            self.insert(obs, batch.action(t), batch.reward(t), next_obs, batch.terminal[t])?;
        }
        Ok(batch.len())
    }

    /// `batch_size` transitions drawn uniformly with replacement (as the reference's
    /// `make_index`), the same rows for every agent, as tensors on `device`.
    pub fn sample(
        &self,
        batch_size: usize,
        rng: &mut Xoshiro256PlusPlus,
        device: Device,
    ) -> anyhow::Result<Batch> {
        ensure!(self.len > 0, "cannot sample from an empty replay buffer");
        ensure!(batch_size > 0, "cannot sample a batch of 0");
        let rows: Vec<usize> = (0..batch_size).map(|_| rng.random_range(0..self.len)).collect();
        let (b, a) = (batch_size as i64, self.agents as i64);
        let (o, u) = (self.obs_dim as i64, self.act_dim as i64);
        Ok(Batch {
            obs: gather(&self.obs, &rows, &[b, a, o], device),
            act: gather(&self.act, &rows, &[b, a, u], device),
            rew: gather(&self.rew, &rows, &[b, a], device),
            next_obs: gather(&self.next_obs, &rows, &[b, a, o], device),
            done: gather(&self.done, &rows, &[b], device),
        })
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
        4 * (self.obs.len() + self.act.len() + self.rew.len() + self.next_obs.len() + self.done.len())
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
        // obs + next obs (2·3·60) + act (3·9) + rew (3) + done (1) floats per transition.
        assert_eq!(buffer.memory_bytes(), 1000 * 4 * (360 + 27 + 3 + 1));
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
