//! Named random streams: every random draw of training comes from a generator that is a function
//! of `(seed, stream, counter)` only, so a resumed run draws exactly what the uninterrupted one
//! does, and the streams do not depend on each other (adding draws to one leaves the others as
//! they were). Initial weights have their own per-parameter streams ([`crate::params::HostRng`]).
//! The generator is [`iron_core::rng::stream_rng`]; the streams of training are named here.

pub use iron_core::rng::stream_rng;

/// The shuffled order of the training images, per cycle through them (both stages).
pub const STREAM_ORDER: u64 = 0x6f72_6465_7273_6875;
/// Stage 1's random pixels, per draw.
pub const STREAM_PIXELS: u64 = 0x7069_7865_6c73_3031;
/// Stage 2's random patches, per draw.
pub const STREAM_PATCH: u64 = 0x7061_7463_6865_7332;
/// Stage 1's jitter of the ray samples, per iteration.
pub const STREAM_JITTER: u64 = 0x6a69_7474_6572_3031;
/// Stage 2's uniform eikonal points, per iteration.
pub const STREAM_EIKONAL: u64 = 0x6569_6b6f_6e61_6c32;

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngCore;

    #[test]
    fn streams_are_functions_of_seed_stream_and_counter() {
        let draw = |s, st, c| stream_rng(s, st, c).next_u64();
        assert_eq!(draw(1, STREAM_JITTER, 5), draw(1, STREAM_JITTER, 5));
        assert_ne!(draw(1, STREAM_JITTER, 5), draw(1, STREAM_JITTER, 6));
        assert_ne!(draw(1, STREAM_JITTER, 5), draw(2, STREAM_JITTER, 5));
        assert_ne!(draw(1, STREAM_JITTER, 5), draw(1, STREAM_EIKONAL, 5));
    }
}
