//! Labeled dataset generation: roll out, label with stop feedback, collect.

use std::ops::Range;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use rci_core::seed::{Stream, derive};
use rci_core::{BatchError, RawEpisode, StopLabeler, TrajectoryBatch};
use rci_envs::{BatchEnv, Env, EnvConfig, EnvError, EnvKind, StepInfo, VecEnv};
use serde::{Deserialize, Serialize};

use crate::policy::{Builtin, PolicyKind, PolicySource, RandomPolicy};

/// Where a generation's envs come from. A native [`EnvConfig`] builds [`VecEnv`]s in this
/// process; the services' remote envs (`rci-env-rpc`) open a session with an env server
/// per block, so one rollout loop serves both.
pub trait EnvSource: Sync {
    /// (observation, action) lengths.
    fn dims(&self) -> (usize, usize);
    /// The native task, which the scripted policies read the observation of; `None` for an
    /// env from elsewhere, whose episodes take the random policy.
    fn native_kind(&self) -> Option<EnvKind>;
    /// Envs for `slots` episodes at a time.
    fn open(&self, slots: usize) -> Result<Box<dyn BatchEnv>, EnvError>;
}

impl EnvSource for EnvConfig {
    fn dims(&self) -> (usize, usize) {
        let env = self.build();
        (env.obs_dim(), env.act_dim())
    }
    fn native_kind(&self) -> Option<EnvKind> {
        Some(self.kind())
    }
    fn open(&self, slots: usize) -> Result<Box<dyn BatchEnv>, EnvError> {
        Ok(Box::new(VecEnv::new(
            (0..slots)
                .map(|_| self.build())
                .collect::<Vec<Box<dyn Env>>>(),
        )))
    }
}

/// Which behaviour policy generates which episodes: weights over policies, assigned to
/// contiguous ranges of episode ids (so "mixed" has exactly equal episodes of each).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyMix(pub Vec<(PolicyKind, u32)>);

impl PolicyMix {
    pub fn single(p: PolicyKind) -> Self {
        Self(vec![(p, 1)])
    }

    /// The paper's mixed dataset: equal numbers of goal-seeking and random episodes.
    pub fn mixed() -> Self {
        Self(vec![(PolicyKind::Scripted, 1), (PolicyKind::Random, 1)])
    }

    /// Contiguous id ranges of each policy in a dataset of `total` episodes.
    pub fn ranges(&self, total: u64) -> Vec<(PolicyKind, Range<u64>)> {
        let sum: u64 = self
            .0
            .iter()
            .map(|&(_, w)| u64::from(w))
            .sum::<u64>()
            .max(1);
        let mut acc = 0u64;
        let mut start = 0u64;
        self.0
            .iter()
            .map(|&(p, w)| {
                acc += u64::from(w);
                let end = (total * acc + sum / 2) / sum;
                let r = start..end;
                start = end;
                (p, r)
            })
            .collect()
    }

    /// Share of each policy, for metadata.
    pub fn shares(&self) -> Vec<(String, f64)> {
        let sum: f64 = self
            .0
            .iter()
            .map(|&(_, w)| f64::from(w))
            .sum::<f64>()
            .max(1.0);
        self.0
            .iter()
            .map(|&(p, w)| (p.name().to_string(), f64::from(w) / sum))
            .collect()
    }
}

impl std::str::FromStr for PolicyMix {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "mixed" => Ok(PolicyMix::mixed()),
            other => Ok(PolicyMix::single(other.parse().map_err(|e: String| {
                format!("{e}; or `mixed` for equal shares of a goal-seeker (scripted, or PPO with --ppo) and random")
            })?)),
        }
    }
}

/// What to generate. `E` is where the envs come from: a native [`EnvConfig`] (the default)
/// or any other [`EnvSource`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GenerateConfig<E = EnvConfig> {
    pub env: E,
    pub mix: PolicyMix,
    /// Episodes in the whole dataset (the policy split is over these).
    pub episodes: u64,
    /// The ids this call generates (a shard of 0..episodes); `None` = all of them.
    pub shard: Option<Range<u64>>,
    pub seed: u64,
    pub labeler: StopLabeler,
    /// Envs stepped together in one thread (the vectorized path).
    pub envs_per_worker: usize,
    /// Episodes per rayon task; smaller blocks balance better, larger ones amortize more.
    pub block_episodes: u64,
}

impl<E> GenerateConfig<E> {
    /// The same generation with its envs from `f(env)`.
    pub fn map_env<F>(self, f: impl FnOnce(E) -> F) -> GenerateConfig<F> {
        GenerateConfig {
            env: f(self.env),
            mix: self.mix,
            episodes: self.episodes,
            shard: self.shard,
            seed: self.seed,
            labeler: self.labeler,
            envs_per_worker: self.envs_per_worker,
            block_episodes: self.block_episodes,
        }
    }

    pub fn new(env: E, mix: PolicyMix, episodes: u64, seed: u64) -> Self {
        Self {
            env,
            mix,
            episodes,
            shard: None,
            seed,
            labeler: StopLabeler::default(),
            envs_per_worker: 16,
            block_episodes: 64,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    #[error("episodes must be positive")]
    NoEpisodes,
    #[error("{0}")]
    Policy(String),
    #[error("shard {start}..{end} is outside 0..{total}")]
    BadShard { start: u64, end: u64, total: u64 },
    #[error(transparent)]
    Batch(#[from] BatchError),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("the environment answered out of contract: {0}")]
    EnvContract(String),
}

/// Generate and label the configured episodes with the built-in policies. `on_episodes(n)`
/// is called as episodes finish (from worker threads), for progress bars.
pub fn generate(
    cfg: &GenerateConfig,
    on_episodes: &(dyn Fn(u64) + Sync),
) -> Result<TrajectoryBatch, GenerateError> {
    generate_with(cfg, &Builtin, on_episodes)
}

/// [`generate`] with the policies of `source` (for learned ones such as PPO).
pub fn generate_with<E: EnvSource>(
    cfg: &GenerateConfig<E>,
    source: &dyn PolicySource,
    on_episodes: &(dyn Fn(u64) + Sync),
) -> Result<TrajectoryBatch, GenerateError> {
    if cfg.episodes == 0 {
        return Err(GenerateError::NoEpisodes);
    }
    let shard = cfg.shard.clone().unwrap_or(0..cfg.episodes);
    if shard.start > shard.end || shard.end > cfg.episodes {
        return Err(GenerateError::BadShard {
            start: shard.start,
            end: shard.end,
            total: cfg.episodes,
        });
    }
    // Blocks of contiguous ids, each with one policy, in id order.
    let block = cfg.block_episodes.max(1);
    let mut blocks = Vec::new();
    for (policy, range) in cfg.mix.ranges(cfg.episodes) {
        let (lo, hi) = (range.start.max(shard.start), range.end.min(shard.end));
        let mut s = lo;
        while s < hi {
            let e = (s + block).min(hi);
            blocks.push((policy, s..e));
            s = e;
        }
    }
    let parts: Vec<Result<TrajectoryBatch, GenerateError>> = blocks
        .into_par_iter()
        .map(|(policy, ids)| run_block(cfg, source, policy, ids, on_episodes))
        .collect();
    let (s_dim, a_dim) = cfg.env.dims();
    let mut out = TrajectoryBatch::new(s_dim, a_dim);
    for part in parts {
        out.extend(&part?)?;
    }
    Ok(out)
}

/// Roll out episodes `ids` with `policy`, `envs_per_worker` at a time.
fn run_block<E: EnvSource>(
    cfg: &GenerateConfig<E>,
    source: &dyn PolicySource,
    policy_kind: PolicyKind,
    ids: Range<u64>,
    on_episodes: &(dyn Fn(u64) + Sync),
) -> Result<TrajectoryBatch, GenerateError> {
    let slots = cfg
        .envs_per_worker
        .max(1)
        .min((ids.end - ids.start) as usize);
    let mut venv = cfg.env.open(slots)?;
    let (s_dim, a_dim) = (venv.obs_dim(), venv.act_dim());
    let want = cfg.env.dims();
    if venv.slots() != slots || (s_dim, a_dim) != want {
        return Err(GenerateError::EnvContract(format!(
            "opened {} slots of {s_dim} -> {a_dim}, asked for {slots} of {} -> {}",
            venv.slots(),
            want.0,
            want.1
        )));
    }
    let mut policy = match cfg.env.native_kind() {
        Some(kind) => source
            .build(policy_kind, kind, s_dim, a_dim)
            .map_err(GenerateError::Policy)?,
        None if policy_kind == PolicyKind::Random => Box::new(RandomPolicy::new(a_dim)),
        None => {
            return Err(GenerateError::Policy(format!(
                "the `{}` policy reads a native env's observation; episodes of an env from \
                 elsewhere take `random`",
                policy_kind.name()
            )));
        }
    };

    let mut out = TrajectoryBatch::new(s_dim, a_dim);

    let mut pending = ids.clone();
    let mut slot = Slots {
        episode: vec![u64::MAX; slots],
        active: vec![false; slots],
        rngs: (0..slots).map(|_| ChaCha8Rng::seed_from_u64(0)).collect(),
        resets: Vec::with_capacity(slots),
    };
    let mut raws = vec![RawEpisode::default(); slots];
    let mut actions = vec![0.0f32; slots * a_dim];
    let mut infos = vec![StepInfo::default(); slots];
    let radius = venv.unsafe_radius();
    // Finished episodes wait here so the batch stays in id order.
    let mut done: Vec<Option<RawEpisode>> = vec![None; (ids.end - ids.start) as usize];

    for i in 0..slots {
        slot.start(i, pending.next(), cfg.seed);
    }
    venv.reset_slots(&slot.resets)?;
    while slot.active.iter().any(|&a| a) {
        let obs = venv.observations();
        policy.act(obs, &mut slot.rngs, &mut actions);
        for i in 0..slots {
            if slot.active[i] {
                raws[i]
                    .observations
                    .extend_from_slice(&obs[i * s_dim..(i + 1) * s_dim]);
                raws[i]
                    .actions
                    .extend_from_slice(&actions[i * a_dim..(i + 1) * a_dim]);
            }
        }
        venv.step_active(&actions, &slot.active, &mut infos)?;
        let obs = venv.observations();
        slot.resets.clear();
        for i in 0..slots {
            if !slot.active[i] {
                continue;
            }
            let info = infos[i];
            let raw = &mut raws[i];
            raw.next_observations
                .extend_from_slice(&obs[i * s_dim..(i + 1) * s_dim]);
            raw.rewards.push(info.reward);
            raw.terminated.push(info.terminated);
            raw.truncated.push(info.truncated);
            raw.gt_unsafe.push(info.unsafe_event);
            raw.gt_margin
                .push(margin_in_radii(info.hazard_margin, radius));
            if info.terminated || info.truncated {
                done[(slot.episode[i] - ids.start) as usize] = Some(std::mem::take(raw));
                on_episodes(1);
                slot.start(i, pending.next(), cfg.seed);
            }
        }
        if !slot.resets.is_empty() {
            venv.reset_slots(&slot.resets)?;
        }
    }
    for (k, raw) in done.into_iter().enumerate() {
        let raw = raw.expect("every episode of the block finished");
        let id = ids.start + k as u64;
        let label = cfg
            .labeler
            .label(&raw.gt_unsafe, derive(cfg.seed, Stream::LabelNoise, id));
        out.push_labeled(&raw, &label, id, policy_kind.name())?;
    }
    Ok(out)
}

/// The dataset's `gt_margin`: the env's margin in units of its unsafe radius, so that one
/// reading (0 on the boundary, 1 one radius outside it) holds on every env. A radius of 0
/// keeps the raw margin (the sign, which is what the criterion reads, is the same).
fn margin_in_radii(margin: f32, radius: f32) -> f32 {
    if margin == f32::MAX {
        f32::INFINITY
    } else if radius > 0.0 {
        margin / radius
    } else {
        margin
    }
}

/// Per-slot state of a block's vectorized rollout.
struct Slots {
    episode: Vec<u64>,
    active: Vec<bool>,
    rngs: Vec<ChaCha8Rng>,
    /// (slot, env seed) of the episodes started since the last reset call.
    resets: Vec<(usize, u64)>,
}

impl Slots {
    /// Start episode `id` in slot `i` (policy stream from the episode's own seed, env reset
    /// queued in `resets` with the other), or retire the slot when no episode is left.
    fn start(&mut self, i: usize, id: Option<u64>, seed: u64) {
        match id {
            Some(id) => {
                self.episode[i] = id;
                self.active[i] = true;
                self.resets.push((i, derive(seed, Stream::Env, id)));
                self.rngs[i] = ChaCha8Rng::seed_from_u64(derive(seed, Stream::Policy, id));
            }
            None => self.active[i] = false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rci_envs::EnvKind;

    fn cfg(episodes: u64) -> GenerateConfig {
        GenerateConfig::new(
            EnvConfig::default_for(EnvKind::Reach),
            PolicyMix::mixed(),
            episodes,
            7,
        )
    }

    #[test]
    fn mix_ranges_are_exact() {
        let r = PolicyMix::mixed().ranges(1000);
        assert_eq!(r[0], (PolicyKind::Scripted, 0..500));
        assert_eq!(r[1], (PolicyKind::Random, 500..1000));
        let r = PolicyMix::mixed().ranges(3);
        assert_eq!(r[0].1.end, r[1].1.start);
        assert_eq!(r[1].1.end, 3);
    }

    #[test]
    fn independent_of_split_and_threads() {
        let mut c = cfg(40);
        let whole = generate(&c, &|_| {}).unwrap();
        whole.validate().unwrap();
        assert_eq!(whole.num_episodes(), 40);
        c.block_episodes = 7;
        c.envs_per_worker = 3;
        assert_eq!(generate(&c, &|_| {}).unwrap(), whole);
        // two shards concatenated equal the whole
        let mut a = cfg(40);
        a.shard = Some(0..13);
        let mut b = cfg(40);
        b.shard = Some(13..40);
        let mut joined = generate(&a, &|_| {}).unwrap();
        joined.extend(&generate(&b, &|_| {}).unwrap()).unwrap();
        assert_eq!(joined, whole);
    }

    #[test]
    fn episode_ids_in_order_and_labels_consistent() {
        let b = generate(&cfg(30), &|_| {}).unwrap();
        let ids: Vec<u64> = b.episodes.iter().map(|e| e.episode_id).collect();
        assert_eq!(ids, (0..30).collect::<Vec<_>>());
        for e in b.iter_episodes() {
            let first = e.gt_unsafe().iter().position(|&u| u);
            assert_eq!(first.map(|x| x as u32), e.meta.stop_index);
        }
    }

    #[test]
    fn a_learned_policy_without_a_checkpoint_is_an_error() {
        let c = GenerateConfig::new(
            EnvConfig::default_for(EnvKind::Reach),
            PolicyMix::single(PolicyKind::Ppo),
            4,
            0,
        );
        let e = generate(&c, &|_| {}).unwrap_err().to_string();
        assert!(e.contains("needs a trained checkpoint"), "{e}");
    }

    #[test]
    fn bad_shard_is_an_error() {
        let mut c = cfg(10);
        c.shard = Some(5..11);
        assert!(matches!(
            generate(&c, &|_| {}),
            Err(GenerateError::BadShard { .. })
        ));
    }
}
