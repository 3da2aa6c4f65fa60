//! The seeded random number generator used everywhere (serialisable, so
//! resumed runs continue exactly).

/// The RNG type the traits take.
pub type Rng = rand_chacha::ChaCha8Rng;

/// A generator from a seed.
pub fn seeded(seed: u64) -> Rng {
    use rand::SeedableRng;
    Rng::seed_from_u64(seed)
}
