//! Behaviour policies and labeled dataset generation.
//!
//! [`generate`] rolls out a policy mix in the native simulators (vectorized envs, one block of
//! episodes per rayon task; [`generate_with`] takes any [`EnvSource`], such as envs served by
//! another process), labels each rollout with stop feedback and returns a
//! [`rci_core::TrajectoryBatch`]. Every random stream derives from (seed, episode id), so the
//! result does not depend on the number of threads or how episodes are split.

pub mod generate;
pub mod policy;

pub use generate::{EnvSource, GenerateConfig, GenerateError, PolicyMix, generate, generate_with};
pub use policy::{Builtin, Policy, PolicyKind, PolicySource, RandomPolicy};
