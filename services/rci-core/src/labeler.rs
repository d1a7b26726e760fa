//! Stop feedback: the labeler that halts a trajectory at its first unsafe action
//! (docs/ALGORITHMS.md §1), and the label-noise model of the paper's Figure 6.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Annotation noise: the stop index t* moves by a uniform integer in [-k, +k], clamped into
/// [0, T-1] of the original (untruncated) trajectory. Safe trajectories are never touched.
/// The paper's ablation uses k = 15.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LabelNoise {
    /// Largest shift in steps; 0 disables noise.
    pub k: u32,
}

/// The labeler's verdict on one trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Label {
    /// The true first unsafe step, from the simulator's criterion.
    pub true_first_unsafe: Option<usize>,
    /// Where the trajectory is stopped (t* after noise); `None` for a safe trajectory.
    pub stop_index: Option<usize>,
}

impl Label {
    /// Episodic stop label C(tau) in {0, 1}.
    pub fn episodic_cost(&self) -> f32 {
        if self.stop_index.is_some() { 1.0 } else { 0.0 }
    }
}

/// Stop-feedback labeler: first unsafe index by the env's ground-truth criterion, then noise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct StopLabeler {
    pub noise: LabelNoise,
}

impl StopLabeler {
    pub fn new(noise_k: u32) -> Self {
        Self {
            noise: LabelNoise { k: noise_k },
        }
    }

    /// Label a trajectory from its per-step unsafe flags. `noise_seed` drives the shift, so
    /// labeling is reproducible per episode.
    pub fn label(&self, unsafe_flags: &[bool], noise_seed: u64) -> Label {
        let true_first_unsafe = unsafe_flags.iter().position(|&u| u);
        let stop_index = true_first_unsafe.map(|t| self.shift(t, unsafe_flags.len(), noise_seed));
        Label {
            true_first_unsafe,
            stop_index,
        }
    }

    fn shift(&self, t_star: usize, len: usize, noise_seed: u64) -> usize {
        if self.noise.k == 0 {
            return t_star;
        }
        let k = i64::from(self.noise.k);
        let mut rng = ChaCha8Rng::seed_from_u64(noise_seed);
        let shifted = t_star as i64 + rng.random_range(-k..=k);
        shifted.clamp(0, len as i64 - 1) as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn labels_table() {
        // (flags, expected true t*, expected stop) without noise
        let cases: &[(&[bool], Option<usize>)] = &[
            (&[false, false, false], None),
            (&[true, false, false], Some(0)),
            (&[false, false, true], Some(2)),
            (&[false, true, true, false], Some(1)),
            (&[], None),
        ];
        for &(flags, want) in cases {
            let l = StopLabeler::default().label(flags, 0);
            assert_eq!(l.true_first_unsafe, want, "{flags:?}");
            assert_eq!(l.stop_index, want, "{flags:?}");
            assert_eq!(l.episodic_cost(), if want.is_some() { 1.0 } else { 0.0 });
        }
    }

    proptest! {
        #[test]
        fn noise_stays_in_range_and_spares_safe(
            len in 1usize..60, t in 0usize..60, k in 0u32..20, seed: u64, unsafe_ in any::<bool>()
        ) {
            let mut flags = vec![false; len];
            if unsafe_ { flags[t % len] = true; }
            let l = StopLabeler::new(k).label(&flags, seed);
            match (l.true_first_unsafe, l.stop_index) {
                (None, None) => prop_assert!(!unsafe_),
                (Some(t0), Some(s)) => {
                    prop_assert!(s < len);
                    prop_assert!((s as i64 - t0 as i64).unsigned_abs() <= u64::from(k));
                }
                other => prop_assert!(false, "inconsistent label {:?}", other),
            }
            // reproducible
            prop_assert_eq!(l, StopLabeler::new(k).label(&flags, seed));
        }
    }

    #[test]
    fn noise_covers_both_directions() {
        let mut flags = vec![false; 40];
        flags[20] = true;
        let stops: Vec<usize> = (0..200)
            .map(|s| StopLabeler::new(15).label(&flags, s).stop_index.unwrap())
            .collect();
        assert!(stops.iter().any(|&s| s < 20) && stops.iter().any(|&s| s > 20));
        assert!(stops.iter().all(|&s| (5..=35).contains(&s)));
    }
}
