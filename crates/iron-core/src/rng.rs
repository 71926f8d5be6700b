//! Named random streams: a random draw is taken from a generator that is a function of
//! `(seed, stream, counter)` only, so that streams do not depend on each other (adding draws to
//! one leaves the others as they were) and a resumed job draws what the uninterrupted one did.
//! Training's streams are named in `iron_neural::rng`, the synthetic capture's in
//! [`crate::synth::capture`].

use rand::SeedableRng;
use rand_pcg::Pcg64;

/// SplitMix64's finalizer: a bijective mix of 64 bits.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The generator of draw `counter` of `stream` for `seed`.
pub fn stream_rng(seed: u64, stream: u64, counter: u64) -> Pcg64 {
    Pcg64::seed_from_u64(splitmix64(splitmix64(seed ^ stream) ^ counter))
}
