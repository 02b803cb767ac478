//! Prioritised replay (Schaul et al. 2016, proportional): which of the replay's slots a
//! minibatch draws, in proportion to `(|TD error| + ε)^α`, and the importance weights
//! `(len · P(i))^−β / max` that undo the bias in the critic's loss.
//!
//! It is the learner's sampling state, not the replay's: the buffer stays plain data (what a
//! checkpoint writes), and this follows it by its insert counter, giving every transition
//! inserted since the last draw the largest priority seen (so each is drawn soon at least
//! once). Priorities are not checkpointed: a resumed run starts them all at that largest one.
//! The tree takes 16 bytes per slot of the capacity rounded up to a power of two (16 MiB for
//! the default million).

use anyhow::ensure;
use rand::Rng as _;
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::replay::ReplayBuffer;

/// Added to every |TD error|, so that no transition's priority is zero (Schaul et al.'s ε).
const EPSILON: f64 = 1e-3;

/// A sum tree over the replay's slots: leaf `i` holds slot `i`'s priority, each inner node the
/// sum of its two children, so a draw is one descent and an update one climb.
pub struct Priorities {
    /// The replay's.
    capacity: usize,
    alpha: f64,
    beta: f64,
    /// Leaves: the replay's capacity rounded up to a power of two.
    leaves: usize,
    /// `tree[1]` is the root; the leaves are `tree[leaves..2·leaves]`.
    tree: Vec<f64>,
    /// The largest priority given so far (new transitions get it).
    max_priority: f64,
    /// The replay's `inserted` count at the last `follow`.
    followed: u64,
}

/// One prioritised draw: the replay slots, and each one's importance weight (the largest 1).
pub struct Draw {
    pub rows: Vec<usize>,
    pub weights: Vec<f32>,
}

impl Priorities {
    /// Priorities for a replay of `capacity` slots, none held yet.
    pub fn new(capacity: usize, alpha: f64, beta: f64) -> anyhow::Result<Priorities> {
        ensure!(capacity > 0, "prioritised replay needs a replay of at least one slot");
        ensure!((0.0..=1.0).contains(&alpha), "prioritised replay's α must be in [0, 1], got {alpha}");
        ensure!((0.0..=1.0).contains(&beta), "prioritised replay's β must be in [0, 1], got {beta}");
        let leaves = capacity.next_power_of_two();
        Ok(Priorities {
            capacity,
            alpha,
            beta,
            leaves,
            tree: vec![0.0; 2 * leaves],
            max_priority: 1.0,
            followed: 0,
        })
    }

    /// The capacity of the replay these priorities are for.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Gives the transitions `replay` has taken in since the last call the largest priority.
    /// Those it has overwritten meanwhile are the same slots, so at most its `len` are new.
    pub fn follow(&mut self, replay: &ReplayBuffer) {
        let capacity = replay.capacity();
        let new = (replay.inserted().saturating_sub(self.followed) as usize).min(replay.len());
        for back in 1..=new {
            let slot = (replay.cursor + capacity - back) % capacity;
            self.set(slot, self.max_priority);
        }
        self.followed = replay.inserted();
    }

    /// `batch` slots, one drawn in each of `batch` equal parts of the total priority
    /// (stratified, as Schaul et al.), and their importance weights over the `held` slots.
    pub fn draw(&self, batch: usize, held: usize, rng: &mut Xoshiro256PlusPlus) -> anyhow::Result<Draw> {
        let total = self.tree[1];
        ensure!(total > 0.0 && held > 0, "cannot draw from an empty prioritised replay");
        ensure!(batch > 0, "cannot sample a batch of 0");
        let part = total / batch as f64;
        let rows: Vec<usize> =
            (0..batch).map(|k| self.find((k as f64 + rng.random::<f64>()) * part).min(held - 1)).collect();
        let raw: Vec<f64> = rows
            .iter()
            .map(|&r| (held as f64 * self.tree[self.leaves + r] / total).powf(-self.beta))
            .collect();
        let largest = raw.iter().cloned().fold(f64::MIN_POSITIVE, f64::max);
        Ok(Draw { rows, weights: raw.iter().map(|w| (w / largest) as f32).collect() })
    }

    /// New priorities `(|td| + ε)^α` for the slots `rows` drew, from their TD errors.
    pub fn update(&mut self, rows: &[usize], td_abs: &[f32]) {
        for (&row, &td) in rows.iter().zip(td_abs) {
            let priority = (f64::from(td).abs() + EPSILON).powf(self.alpha);
            self.max_priority = self.max_priority.max(priority);
            self.set(row, priority);
        }
    }

    fn set(&mut self, slot: usize, priority: f64) {
        let mut node = self.leaves + slot;
        self.tree[node] = priority;
        // Each parent is recomputed from its children, never adjusted by a difference, so the
        // sums cannot drift over millions of updates.
        while node > 1 {
            node /= 2;
            self.tree[node] = self.tree[2 * node] + self.tree[2 * node + 1];
        }
    }

    /// The leaf at which the running sum of priorities passes `mass`.
    fn find(&self, mut mass: f64) -> usize {
        let mut node = 1;
        while node < self.leaves {
            let left = self.tree[2 * node];
            node = if mass < left || self.tree[2 * node + 1] <= 0.0 {
                2 * node
            } else {
                mass -= left;
                2 * node + 1
            };
        }
        node - self.leaves
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng as _;

    fn replay_with(capacity: usize, inserted: usize) -> ReplayBuffer {
        let mut replay = ReplayBuffer::new(capacity, 1, 1, 1).unwrap();
        for k in 0..inserted {
            replay.insert(&[k as f32], &[0.0], &[0.0], &[0.0], false).unwrap();
        }
        replay
    }

    /// Slots are drawn in proportion to their priorities, and the weights undo it exactly at β = 1.
    #[test]
    fn draws_follow_the_priorities_and_weights_undo_them() {
        let replay = replay_with(4, 4);
        let mut priorities = Priorities::new(4, 1.0, 1.0).unwrap();
        priorities.follow(&replay);
        // |td| + ε = 1, 2, 3, 4 (α = 1): P = 0.1, 0.2, 0.3, 0.4.
        priorities.update(&[0, 1, 2, 3], &[1.0 - 1e-3, 2.0 - 1e-3, 3.0 - 1e-3, 4.0 - 1e-3]);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let draw = priorities.draw(100_000, 4, &mut rng).unwrap();
        for slot in 0..4 {
            let share = draw.rows.iter().filter(|&&r| r == slot).count() as f64 / 100_000.0;
            assert!((share - 0.1 * (slot + 1) as f64).abs() < 0.002, "slot {slot} drawn {share}");
        }
        // Weight ∝ 1/P: slot 0's is the largest (1), slot 3's a quarter of it.
        let weight_of = |slot: usize| draw.weights[draw.rows.iter().position(|&r| r == slot).unwrap()];
        assert_eq!(weight_of(0), 1.0);
        assert!((weight_of(3) - 0.25).abs() < 1e-6);
    }

    /// What the replay took in since the last draw gets the largest priority given so far,
    /// also across a wraparound, and nothing beyond what the replay holds is ever drawn.
    #[test]
    fn new_transitions_get_the_largest_priority() {
        let mut replay = replay_with(4, 2);
        let mut priorities = Priorities::new(4, 1.0, 0.0).unwrap();
        priorities.follow(&replay);
        priorities.update(&[0, 1], &[0.0, 9.0]);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        assert!(priorities.draw(1000, replay.len(), &mut rng).unwrap().rows.iter().all(|&r| r < 2));
        // Three more: slots 2, 3, and 0 again (wrapped), each at the largest priority, 9.001.
        for k in 0..3 {
            replay.insert(&[k as f32], &[0.0], &[0.0], &[0.0], false).unwrap();
        }
        priorities.follow(&replay);
        let leaf = |slot: usize| priorities.tree[priorities.leaves + slot];
        for slot in [0, 1, 2, 3] {
            assert!((leaf(slot) - 9.001).abs() < 1e-9, "slot {slot} has {}", leaf(slot));
        }
        assert!((priorities.tree[1] - 4.0 * 9.001).abs() < 1e-9);
    }

    #[test]
    fn bad_exponents_and_empty_draws_are_errors() {
        assert!(Priorities::new(4, 1.5, 0.5).is_err());
        assert!(Priorities::new(4, 0.5, -0.1).is_err());
        let priorities = Priorities::new(4, 0.6, 0.4).unwrap();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        assert!(priorities.draw(8, 0, &mut rng).is_err());
    }
}
