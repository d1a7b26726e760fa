//! Seed derivation. Every random stream of a run derives from (run seed, stream, index), so
//! results do not depend on how episodes are split across threads, actors or hosts.

/// SplitMix64 finalizer: a bijective, well-mixed 64-bit hash.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Independent random streams of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// The simulator's reset.
    Env = 1,
    /// The behaviour policy's sampling.
    Policy = 2,
    /// The label-noise shift.
    LabelNoise = 3,
    /// Which behaviour policy a mixed dataset assigns.
    Mix = 4,
    /// Which trajectories a bounded fit set keeps (a label request larger than it).
    FitSubset = 5,
}

/// The seed of `stream` for episode `episode` of a run seeded with `run_seed`.
pub fn derive(run_seed: u64, stream: Stream, episode: u64) -> u64 {
    mix64(mix64(run_seed ^ mix64(stream as u64)) ^ episode)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_and_episodes_differ() {
        let a = derive(7, Stream::Env, 0);
        assert_ne!(a, derive(7, Stream::Env, 1));
        assert_ne!(a, derive(7, Stream::Policy, 0));
        assert_ne!(a, derive(8, Stream::Env, 0));
        assert_eq!(a, derive(7, Stream::Env, 0));
    }
}
