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
/// Where the padding lanes sit: farther from anyone than any radius, with its square still
/// finite in f32. (Their bits are masked off anyway, as are inactive agents'.)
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

    /// `compute` for up to `SMALL` agents (the paper's mall has 14): the positions padded to a
    /// fixed-size array, so that each agent's row of tests has a trip count the compiler knows
    /// and vectorises; the result is the same list as `compute_any`'s.
    fn compute_small(&mut self, pos: &[Vec2], active: &[bool], radius: f32) {
        let mut padded = [Vec2::new(FAR, FAR); SMALL];
        padded[..pos.len()].copy_from_slice(pos);
        let active_mask = active.iter().enumerate().fold(0u32, |mask, (i, &on)| mask | (on as u32) << i);
        let mut words = [0u64; SMALL / 4];
        close_words(&padded, pos.len(), radius * radius, active_mask, &mut words);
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

/// The close pairs of the first `n` of `SMALL` agents, four agents' rows to a word: bit
/// `16·(a % 4) + b` of `words[a / 4]` is set when `a < b`, both are in `active_mask` and they
/// are closer than `sqrt(radius2)`. Four rows to a word, so that walking the set bits ends a
/// loop (and mispredicts its exit) once per four agents rather than once per agent.
fn close_words(
    padded: &[Vec2; SMALL],
    n: usize,
    radius2: f32,
    active_mask: u32,
    words: &mut [u64; SMALL / 4],
) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE2 is part of the x86_64 baseline: every x86_64 CPU has these instructions.
    unsafe {
        close_words_sse2(padded, n, radius2, active_mask, words)
    }
    #[cfg(not(target_arch = "x86_64"))]
    close_words_scalar(padded, n, radius2, active_mask, words)
}

/// Agent `a`'s bits of `close_words`, from its row of distance tests `row` (bit `b` set when
/// `b` is close): only later, active agents, and none at all for an inactive `a`.
fn later_active(row: u32, a: usize, active_mask: u32) -> u64 {
    (row & (!0u32 << a << 1) & active_mask & 0u32.wrapping_sub((active_mask >> a) & 1)) as u64
}

/// The portable reference for `close_words` (and its implementation off x86_64).
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
fn close_words_scalar(
    padded: &[Vec2; SMALL],
    n: usize,
    radius2: f32,
    active_mask: u32,
    words: &mut [u64; SMALL / 4],
) {
    for a in 0..n {
        let mut row = 0u32;
        for (b, p) in padded.iter().enumerate() {
            let (dx, dy) = (p.x - padded[a].x, p.y - padded[a].y);
            row |= ((dx * dx + dy * dy < radius2) as u32) << b;
        }
        words[a / 4] |= later_active(row, a, active_mask) << (16 * (a % 4));
    }
}

/// Four lanes per instruction: LLVM does not turn the scalar loop's bit packing into
/// `movmskps`, and this is twice as fast (`cargo bench -p bodyguard-actor`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
fn close_words_sse2(
    padded: &[Vec2; SMALL],
    n: usize,
    radius2: f32,
    active_mask: u32,
    words: &mut [u64; SMALL / 4],
) {
    use std::arch::x86_64::*;
    // Two loads of `[x, y, x, y]` and two shuffles give a quad's xs and its ys.
    let (mut xq, mut yq) = ([_mm_setzero_ps(); SMALL / 4], [_mm_setzero_ps(); SMALL / 4]);
    let two = |i: usize| _mm_setr_ps(padded[i].x, padded[i].y, padded[i + 1].x, padded[i + 1].y);
    for q in 0..SMALL / 4 {
        let (lo, hi) = (two(4 * q), two(4 * q + 2));
        xq[q] = _mm_shuffle_ps::<0b10_00_10_00>(lo, hi);
        yq[q] = _mm_shuffle_ps::<0b11_01_11_01>(lo, hi);
    }
    let r2 = _mm_set1_ps(radius2);
    // Row `a` needs the lanes after `a` only, so the quads before its own can be skipped. Rows
    // go in blocks of four, one word each, that share their first quad: within a block the
    // quad loop has a trip count the compiler knows (and unrolls), where one per row would vary
    // from row to row.
    #[target_feature(enable = "sse2")]
    #[allow(clippy::needless_range_loop)] // `a` also places the row's bits in the word
    fn block<const FIRST: usize>(
        quads: (&[__m128; SMALL / 4], &[__m128; SMALL / 4]),
        padded: &[Vec2; SMALL],
        n: usize,
        r2: __m128,
        active_mask: u32,
    ) -> u64 {
        let (xq, yq) = quads;
        let mut word = 0u64;
        for a in 4 * FIRST..n.min(4 * FIRST + 4) {
            let (xa, ya) = (_mm_set1_ps(padded[a].x), _mm_set1_ps(padded[a].y));
            let mut row = 0u32;
            for q in FIRST..SMALL / 4 {
                let (dx, dy) = (_mm_sub_ps(xq[q], xa), _mm_sub_ps(yq[q], ya));
                let d2 = _mm_add_ps(_mm_mul_ps(dx, dx), _mm_mul_ps(dy, dy));
                row |= (_mm_movemask_ps(_mm_cmplt_ps(d2, r2)) as u32) << (4 * q);
            }
            word |= later_active(row, a, active_mask) << (16 * (a - 4 * FIRST));
        }
        word
    }
    let quads = (&xq, &yq);
    words[0] = block::<0>(quads, padded, n, r2, active_mask);
    words[1] = block::<1>(quads, padded, n, r2, active_mask);
    words[2] = block::<2>(quads, padded, n, r2, active_mask);
    words[3] = block::<3>(quads, padded, n, r2, active_mask);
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
    fn the_simd_words_match_the_scalar_words() {
        use rand::{Rng as _, SeedableRng};
        let mut rng = crate::rng::Rng::seed_from_u64(3);
        for n in [1, 4, 5, 14, SMALL] {
            for _ in 0..200 {
                let mut padded = [Vec2::new(FAR, FAR); SMALL];
                for p in &mut padded[..n] {
                    *p = Vec2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                }
                let active_mask = rng.random::<u32>() | rng.random::<u32>();
                let (mut simd, mut scalar) = ([0; SMALL / 4], [0; SMALL / 4]);
                close_words(&padded, n, 0.16, active_mask, &mut simd);
                close_words_scalar(&padded, n, 0.16, active_mask, &mut scalar);
                assert_eq!(simd, scalar);
            }
        }
    }
}
