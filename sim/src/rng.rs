//! Seed derivation: every random draw of a session comes from a generator seeded by
//! (session seed, robot, stream, index), so any frame can be generated on its own, in any
//! order, and still be bit-identical.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Independent random streams of one robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub(crate) enum Stream {
    Radar = 1,
    Pose = 2,
    Phase = 3,
    Odometry = 4,
}

/// SplitMix64 finaliser: a bijective mix with good avalanche.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

pub(crate) fn rng_for(seed: u64, robot_id: u32, stream: Stream, index: u64) -> ChaCha8Rng {
    let s = mix(mix(mix(seed) ^ u64::from(robot_id)) ^ stream as u64) ^ index;
    ChaCha8Rng::seed_from_u64(mix(s))
}
