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
        let mut rows = [0u32; SMALL];
        later_close_rows(&xs, &ys, pos.len(), radius * radius, &mut rows);
        // Four rows to a word, so that walking the set bits ends a loop (and mispredicts its
        // exit) once per four agents rather than once per agent.
        let mut words = [0u64; SMALL / 4];
        for a in 0..pos.len() {
            // All ones when `a` is active, none when not: an inactive agent has no pairs.
            let later = rows[a] & active_mask & 0u32.wrapping_sub((active_mask >> a) & 1);
            words[a / 4] |= (later as u64) << (16 * (a % 4));
        }
        self.pairs.clear();
        for (w, &word) in words.iter().enumerate() {
            let mut bits = word;
            while bits != 0 {
                let bit = bits.trailing_zeros() as usize;
                bits &= bits - 1;
                let (a, b) = (4 * w + bit / 16, bit % 16);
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

/// For the first `n` of `SMALL` lanes: bit `b` of `rows[a]` is set when `b > a` and lanes `a`
/// and `b` are closer than `sqrt(radius2)`. Bits of lanes at or before `a` are clear.
fn later_close_rows(xs: &[f32; SMALL], ys: &[f32; SMALL], n: usize, radius2: f32, rows: &mut [u32; SMALL]) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE2 is part of the x86_64 baseline: every x86_64 CPU has these instructions.
    unsafe {
        later_close_rows_sse2(xs, ys, n, radius2, rows)
    }
    #[cfg(not(target_arch = "x86_64"))]
    later_close_rows_scalar(xs, ys, n, radius2, rows)
}

/// The portable reference for `later_close_rows` (and its implementation off x86_64).
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
fn later_close_rows_scalar(
    xs: &[f32; SMALL],
    ys: &[f32; SMALL],
    n: usize,
    radius2: f32,
    rows: &mut [u32; SMALL],
) {
    for a in 0..n {
        let mut row = 0u32;
        for b in a + 1..SMALL {
            let (dx, dy) = (xs[b] - xs[a], ys[b] - ys[a]);
            row |= ((dx * dx + dy * dy < radius2) as u32) << b;
        }
        rows[a] = row;
    }
}

/// Four lanes per instruction: LLVM does not turn the scalar loop's bit packing into
/// `movmskps`, and this is twice as fast (`cargo bench -p bodyguard-actor`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
fn later_close_rows_sse2(
    xs: &[f32; SMALL],
    ys: &[f32; SMALL],
    n: usize,
    radius2: f32,
    rows: &mut [u32; SMALL],
) {
    use std::arch::x86_64::*;
    let quad = |v: &[f32; SMALL], q: usize| _mm_setr_ps(v[4 * q], v[4 * q + 1], v[4 * q + 2], v[4 * q + 3]);
    let xq: [__m128; SMALL / 4] = std::array::from_fn(|q| quad(xs, q));
    let yq: [__m128; SMALL / 4] = std::array::from_fn(|q| quad(ys, q));
    let r2 = _mm_set1_ps(radius2);
    for a in 0..n {
        let (xa, ya) = (_mm_set1_ps(xs[a]), _mm_set1_ps(ys[a]));
        let mut row = 0u32;
        // Every quad, with a trip count the compiler unrolls: skipping the quads wholly at or
        // before `a` saves arithmetic but varies the trip count from row to row.
        for q in 0..SMALL / 4 {
            let (dx, dy) = (_mm_sub_ps(xq[q], xa), _mm_sub_ps(yq[q], ya));
            let d2 = _mm_add_ps(_mm_mul_ps(dx, dx), _mm_mul_ps(dy, dy));
            row |= (_mm_movemask_ps(_mm_cmplt_ps(d2, r2)) as u32) << (4 * q);
        }
        rows[a] = row & (!0u32 << a << 1);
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

    #[test]
    fn the_simd_rows_match_the_scalar_rows() {
        use rand::{Rng as _, SeedableRng};
        let mut rng = crate::rng::Rng::seed_from_u64(3);
        for n in [1, 4, 5, 14, SMALL] {
            for _ in 0..200 {
                let (mut xs, mut ys) = ([FAR; SMALL], [FAR; SMALL]);
                for i in 0..n {
                    xs[i] = rng.random_range(-1.0..1.0);
                    ys[i] = rng.random_range(-1.0..1.0);
                }
                let (mut simd, mut scalar) = ([0; SMALL], [0; SMALL]);
                later_close_rows(&xs, &ys, n, 0.16, &mut simd);
                later_close_rows_scalar(&xs, &ys, n, 0.16, &mut scalar);
                assert_eq!(simd, scalar);
            }
        }
    }
}
