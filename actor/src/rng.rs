//! Seeded random streams. Every random draw in the system comes from a `Rng` whose seed is
//! derived with `mix` from the run seed, so runs replay bit for bit.

/// The generator: small, fast and specified (its output does not change between releases).
pub type Rng = rand_xoshiro::Xoshiro256PlusPlus;

/// Derives an independent 64-bit seed from a seed and a stream index (SplitMix64's finaliser
/// over `a + golden·(b + 1)`), so neighbouring indices give unrelated streams.
pub fn mix(a: u64, b: u64) -> u64 {
    let mut z = a.wrapping_add(0x9e37_79b9_7f4a_7c15u64.wrapping_mul(b.wrapping_add(1)));
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A stable seed for a named stream (an actor id, say).
pub fn mix_str(a: u64, name: &str) -> u64 {
    mix(a, proto::config::fnv1a64(name.as_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neighbouring_streams_differ() {
        assert_ne!(mix(1, 0), mix(1, 1));
        assert_ne!(mix(1, 0), mix(2, 0));
        assert_eq!(mix(7, 3), mix(7, 3));
    }
}
