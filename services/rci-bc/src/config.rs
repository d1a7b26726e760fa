//! Hyperparameters (CleanRL style: one flat struct, every field says where its value comes
//! from). "OSRL" is `BCTrainConfig` in `examples/configs/bc_configs.py` of liuzuxin/OSRL (the
//! values `examples/train/train_bc.py` passes to `osrl/algorithms/bc.py`); where the class
//! defaults of `bc.py` differ, both are named.

use serde::{Deserialize, Serialize};

use rci_core::EpisodeMeta;

/// Which transitions are cloned: OSRL's `bc_mode` of `process_bc_dataset`, for stop labels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BcMode {
    /// Every transition (OSRL `"all"`, `BCTrainConfig`'s default).
    All,
    /// Only the transitions of trajectories the labeler never stopped. OSRL's `"safe"` keeps
    /// the trajectories whose episodic cost return is at most `cost_limit`; with stop labels
    /// the episodic cost is C(tau) in {0, 1} and the limit is 0, so "safe" is "never stopped"
    /// ([`EpisodeMeta::stop_index`] is `None`, equivalently no `stopped` step). It reads the
    /// labels, not the `costs` column, which cost methods overwrite with dense costs.
    Safe,
}

impl BcMode {
    /// Whether this mode keeps the episode described by `meta`.
    pub fn keeps(self, meta: &EpisodeMeta) -> bool {
        match self {
            BcMode::All => true,
            BcMode::Safe => meta.stop_index.is_none(),
        }
    }

    /// The serialized name (`all`, `safe`).
    pub fn name(self) -> &'static str {
        match self {
            BcMode::All => "all",
            BcMode::Safe => "safe",
        }
    }
}

impl std::fmt::Display for BcMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for BcMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "all" => Ok(BcMode::All),
            "safe" => Ok(BcMode::Safe),
            other => Err(format!("unknown bc mode `{other}` (expected all or safe)")),
        }
    }
}

/// Every knob of behaviour cloning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BcConfig {
    /// Seed of every random draw (initialisation, minibatch indices). OSRL 0 (`seed_all`).
    pub seed: u64,
    /// Hidden sizes of the actor MLP (`Linear ReLU ... Linear Tanh`). OSRL `a_hidden_sizes`
    /// [256, 256] (the `BC` class default is [128, 128], which `train_bc.py` overrides).
    pub hidden: Vec<usize>,
    /// Adam learning rate of the actor. OSRL `actor_lr` 1e-3 (the `BCTrainer` class default
    /// is 1e-4, which `train_bc.py` overrides).
    pub lr: f64,
    /// Minibatch size, drawn uniformly with replacement (OSRL's `TransitionDataset` draws
    /// every index with `np.random.choice`). OSRL `batch_size` 512.
    pub batch_size: usize,
    /// Gradient updates in all. OSRL `update_steps` 300 000.
    pub updates: usize,
    /// Action bound: the actor's tanh output is scaled by it (OSRL `max_action =
    /// env.action_space.high[0]`). 1 for both RCI tasks.
    pub max_action: f64,
    /// Report a [`crate::BcLog`] every this many updates, and after the last one (0: only
    /// after the last one). OSRL logs every step and evaluates every 2 500 (`eval_every`);
    /// evaluation is the caller's here.
    pub log_every: usize,
}

impl BcConfig {
    /// OSRL's `BCTrainConfig` as `train_bc.py` uses it: hidden [256, 256], lr 1e-3, batch 512,
    /// 300 000 updates, logs every 2 500 (OSRL's `eval_every`).
    pub fn osrl() -> Self {
        Self {
            seed: 0,
            hidden: vec![256, 256],
            lr: 1e-3,
            batch_size: 512,
            updates: 300_000,
            max_action: 1.0,
            log_every: 2_500,
        }
    }

    /// For 2 CPU cores, sized like the project's default BCQ-L preset
    /// (`rci_pipeline::PipelineConfig::default_for`: actor 64x64, batch 256, 3 000 updates,
    /// lr 1e-3): hidden [64, 64] (instead of OSRL's [256, 256]), OSRL's lr 1e-3, batch 256
    /// (instead of 512), 3 000 updates (instead of 3e5), logs every 200.
    pub fn default_preset() -> Self {
        Self {
            hidden: vec![64, 64],
            batch_size: 256,
            updates: 3_000,
            log_every: 200,
            ..Self::osrl()
        }
    }

    /// Check the values that would make training meaningless; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(format!(
                "hidden must be a non-empty list of positive sizes, got {:?}",
                self.hidden
            ));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(format!("lr must be positive and finite, got {}", self.lr));
        }
        if self.batch_size == 0 {
            return Err("batch_size must be positive".into());
        }
        if self.updates == 0 {
            return Err("updates must be positive".into());
        }
        if !(self.max_action.is_finite() && self.max_action > 0.0) {
            return Err(format!(
                "max_action must be positive and finite, got {}",
                self.max_action
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_osrl_matches_bc_configs() {
        let o = BcConfig::osrl();
        o.validate().unwrap();
        assert_eq!(
            (o.hidden.as_slice(), o.lr, o.batch_size, o.updates),
            (&[256, 256][..], 1e-3, 512, 300_000)
        );
        let d = BcConfig::default_preset();
        d.validate().unwrap();
        assert_eq!(
            (d.hidden.as_slice(), d.lr, d.batch_size, d.updates),
            (&[64, 64][..], 1e-3, 256, 3_000)
        );
    }

    #[test]
    fn validate_names_the_field() {
        let base = BcConfig::default_preset();
        let cases: [(&str, BcConfig); 6] = [
            (
                "hidden",
                BcConfig {
                    hidden: vec![],
                    ..base.clone()
                },
            ),
            (
                "hidden",
                BcConfig {
                    hidden: vec![64, 0],
                    ..base.clone()
                },
            ),
            (
                "lr",
                BcConfig {
                    lr: 0.0,
                    ..base.clone()
                },
            ),
            (
                "batch_size",
                BcConfig {
                    batch_size: 0,
                    ..base.clone()
                },
            ),
            (
                "updates",
                BcConfig {
                    updates: 0,
                    ..base.clone()
                },
            ),
            (
                "max_action",
                BcConfig {
                    max_action: f64::NAN,
                    ..base.clone()
                },
            ),
        ];
        for (field, cfg) in cases {
            let err = cfg.validate().unwrap_err();
            assert!(err.starts_with(field), "{field}: {err}");
        }
    }

    #[test]
    fn modes_serialize_snake_case_and_parse() {
        assert_eq!(serde_json::to_string(&BcMode::Safe).unwrap(), "\"safe\"");
        assert_eq!(serde_json::to_string(&BcMode::All).unwrap(), "\"all\"");
        assert_eq!("safe".parse::<BcMode>().unwrap(), BcMode::Safe);
        assert!("risky".parse::<BcMode>().is_err());
    }
}
