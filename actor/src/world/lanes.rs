//! Two agents' 2-D vectors in one `f32x4`, `[x0, y0, x1, y1]`: the world's slices of `Vec2`
//! are already laid out so, and a pair loads and stores as one 16-byte move. Per-agent
//! scalars (a norm, a limit) are carried duplicated, `[s0, s0, s1, s1]`, so that they scale
//! both coordinates of their agent lane by lane.
//!
//! The per-agent arithmetic (steering forces, intents, arrivals, give-way, integration,
//! confinement, the scripted bodyguards' driving) runs two agents per instruction this way
//! instead of gathering agents into lanes one coordinate at a time; the gathers cost as much as
//! the arithmetic they fed. Every operation is the IEEE operation of the one-agent formula in
//! the same order, so the results are the same bits.

use super::Vec2;
use wide::f32x4;

/// `[a.x, a.y, b.x, b.y]`.
#[inline]
pub fn load(pair: &[Vec2; 2]) -> f32x4 {
    f32x4::from([pair[0].x, pair[0].y, pair[1].x, pair[1].y])
}

#[inline]
pub fn store(v: f32x4, pair: &mut [Vec2; 2]) {
    let a = v.to_array();
    *pair = [Vec2::new(a[0], a[1]), Vec2::new(a[2], a[3])];
}

/// `[s0, s0, s1, s1]`.
#[inline]
pub fn per_agent(s0: f32, s1: f32) -> f32x4 {
    f32x4::from([s0, s0, s1, s1])
}

/// `[y0, x0, y1, x1]`.
#[inline]
pub fn swap(v: f32x4) -> f32x4 {
    let a = v.to_array();
    f32x4::from([a[1], a[0], a[3], a[2]])
}

/// Each agent's first lane in both of its lanes, `[v0, v0, v2, v2]`.
#[inline]
pub fn first(v: f32x4) -> f32x4 {
    let a = v.to_array();
    f32x4::from([a[0], a[0], a[2], a[2]])
}

/// Each agent's `a.x·b.y − a.y·b.x`, in both of its lanes.
#[inline]
pub fn cross(a: f32x4, b: f32x4) -> f32x4 {
    let t = a * swap(b);
    first(t - swap(t))
}

/// Each agent's `x + y`, in both of its lanes. (The y lanes add `y + x`: IEEE addition
/// commutes, so both lanes hold the same bits.)
#[inline]
pub fn sum_pairs(v: f32x4) -> f32x4 {
    v + swap(v)
}

/// Each agent's squared norm, `x² + y²`, in both of its lanes: the bits of
/// `Vec2::norm_squared`.
#[inline]
pub fn norm_squared(v: f32x4) -> f32x4 {
    sum_pairs(v * v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_round_trip_and_norms_match_one_agent() {
        let pair = [Vec2::new(0.3, -0.7), Vec2::new(1e-3, 2.5)];
        let v = load(&pair);
        let mut back = [Vec2::zeros(); 2];
        store(v, &mut back);
        assert_eq!(back, pair);
        let n = norm_squared(v).to_array();
        assert_eq!(
            n,
            [pair[0].norm_squared(), pair[0].norm_squared(), pair[1].norm_squared(), pair[1].norm_squared()]
        );
    }
}
