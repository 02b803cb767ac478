//! Stage 0, the broad phase: the pairs of agents close enough to interact this step. The
//! steering stage (who meets whom) and the contact stage read this one list instead of each
//! testing every pair; in a mall most pairs are far apart, so the list is short.

use super::Vec2;

/// Two agents within the interaction radius of each other.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ClosePair {
    pub a: usize,
    pub b: usize,
    /// `p_a − p_b`.
    pub delta: Vec2,
    /// `|p_a − p_b|²`.
    pub d2: f32,
}

/// Up to this many agents take `compute_small`'s path.
const SMALL: usize = 16;
/// Where padding and inactive agents are put: farther from anyone than any radius (and its
/// square still finite in f32).
const FAR: f32 = 1e15;

#[derive(Debug, Clone, Default)]
pub struct Proximity {
    /// For `compute_any`: every pair `(a, b)`, `a < b`, in a fixed order (built once for the
    /// agent count).
    all: Vec<(u16, u16)>,
    /// One bit per entry of `all`: close this step.
    close: Vec<u64>,
    pairs: Vec<ClosePair>,
}

impl Proximity {
    /// Finds every pair of active agents (`a < b`) closer than `radius`, ordered by `a`, then `b`.
    pub fn compute(&mut self, pos: &[Vec2], active: &[bool], radius: f32) {
        if pos.len() <= SMALL {
            self.compute_small(pos, active, radius);
        } else {
            self.compute_any(pos, active, radius);
        }
    }

    /// `compute` for up to `SMALL` agents (the paper's mall has 14): the positions padded into
    /// fixed-size arrays, so that each agent's row of tests has a trip count the compiler knows
    /// and vectorises; the result is the same list as `compute_any`'s.
    fn compute_small(&mut self, pos: &[Vec2], active: &[bool], radius: f32) {
        // Padding and inactive agents sit far away, never close to an active agent, and the
        // mask drops their pairs with one another.
        let (mut xs, mut ys) = ([FAR; SMALL], [FAR; SMALL]);
        let mut active_mask = 0u32;
        for (i, (p, &on)) in pos.iter().zip(active).enumerate() {
            if on {
                xs[i] = p.x;
                ys[i] = p.y;
                active_mask |= 1 << i;
            }
        }
        let radius2 = radius * radius;
        self.pairs.clear();
        for a in (0..pos.len()).filter(|&a| active[a]) {
            let (xa, ya) = (xs[a], ys[a]);
            let mut row = 0u32;
            for b in 0..SMALL {
                let (dx, dy) = (xa - xs[b], ya - ys[b]);
                row |= ((dx * dx + dy * dy < radius2) as u32) << b;
            }
            let mut later = row & active_mask & (!0u32 << a << 1);
            while later != 0 {
                let b = later.trailing_zeros() as usize;
                later &= later - 1;
                let delta = pos[a] - pos[b];
                self.pairs.push(ClosePair { a, b, delta, d2: delta.norm_squared() });
            }
        }
    }

    fn compute_any(&mut self, pos: &[Vec2], active: &[bool], radius: f32) {
        let n = pos.len();
        if self.all.len() != n * n.saturating_sub(1) / 2 {
            self.all = (0..n).flat_map(|a| (a + 1..n).map(move |b| (a as u16, b as u16))).collect();
            self.close = vec![0; self.all.len().div_ceil(64)];
        }
        let radius2 = radius * radius;
        // One pass over every pair with a fixed trip count and no branch, setting a bit per
        // close pair (whether a pair is close is a coin toss the branch predictor would lose);
        // then the few set bits are visited.
        for (word, chunk) in self.close.iter_mut().zip(self.all.chunks(64)) {
            let mut bits = 0u64;
            for (bit, &(a, b)) in chunk.iter().enumerate() {
                let (a, b) = (a as usize, b as usize);
                let close = ((pos[a] - pos[b]).norm_squared() < radius2) & active[a] & active[b];
                bits |= (close as u64) << bit;
            }
            *word = bits;
        }
        self.pairs.clear();
        for (w, &word) in self.close.iter().enumerate() {
            let mut bits = word;
            while bits != 0 {
                let (a, b) = self.all[w * 64 + bits.trailing_zeros() as usize];
                bits &= bits - 1;
                let (a, b) = (a as usize, b as usize);
                let delta = pos[a] - pos[b];
                self.pairs.push(ClosePair { a, b, delta, d2: delta.norm_squared() });
            }
        }
    }

    pub fn pairs(&self) -> &[ClosePair] {
        &self.pairs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 70 agents on a line 0.05 apart: blocks of 64 and the partial block agree with brute force.
    #[test]
    fn finds_the_same_pairs_as_brute_force_across_blocks() {
        let pos: Vec<Vec2> = (0..70).map(|i| Vec2::new(0.05 * i as f32, 0.0)).collect();
        let mut p = Proximity::default();
        p.compute(&pos, &[true; 70], 0.12);
        let mut want = Vec::new();
        for a in 0..70 {
            for b in a + 1..70 {
                if (pos[a] - pos[b]).norm_squared() < 0.12 * 0.12 {
                    want.push((a, b));
                }
            }
        }
        let got: Vec<(usize, usize)> = p.pairs().iter().map(|c| (c.a, c.b)).collect();
        assert_eq!(got, want);
    }

    #[test]
    fn keeps_exactly_the_close_active_pairs() {
        let pos = [Vec2::new(0.0, 0.0), Vec2::new(0.2, 0.0), Vec2::new(0.0, 0.25), Vec2::new(0.9, 0.9)];
        let mut p = Proximity::default();
        p.compute(&pos, &[true, true, true, true], 0.3);
        let found: Vec<(usize, usize)> = p.pairs().iter().map(|c| (c.a, c.b)).collect();
        assert_eq!(found, [(0, 1), (0, 2)]);
        assert_eq!(p.pairs()[0].delta, Vec2::new(-0.2, 0.0));
        p.compute(&pos, &[true, false, true, true], 0.3);
        assert_eq!(p.pairs().len(), 1, "inactive agents take part in no pair");
    }

    /// The small-crowd path and the general one give the same list, inactive agents included.
    #[test]
    fn both_paths_agree_on_random_crowds() {
        use rand::{Rng as _, SeedableRng};
        let mut rng = crate::rng::Rng::seed_from_u64(1);
        for n in [2, 5, 14, SMALL] {
            for _ in 0..200 {
                let pos: Vec<Vec2> = (0..n)
                    .map(|_| Vec2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)))
                    .collect();
                let active: Vec<bool> = (0..n).map(|_| rng.random_bool(0.8)).collect();
                let (mut small, mut any) = (Proximity::default(), Proximity::default());
                small.compute_small(&pos, &active, 0.4);
                any.compute_any(&pos, &active, 0.4);
                assert_eq!(small.pairs(), any.pairs());
            }
        }
    }
}
