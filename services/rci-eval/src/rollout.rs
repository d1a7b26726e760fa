//! Online rollouts with ground-truth safety events.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rci_core::seed::mix64;
use rci_envs::{EnvConfig, EnvError, StepInfo};
use rci_rollout::{EnvSource, Policy};
use serde::{Deserialize, Serialize};

use crate::aggregate::{SeedSummary, mean_se};

/// Stream constant of the evaluation simulator resets ("EVAL-ENV" in ASCII). Distinct from
/// every [`rci_core::seed::Stream`] value (1..=4), so evaluation episodes never replay
/// dataset episodes of the same run seed.
pub const EVAL_ENV_STREAM: u64 = 0x4556_414C_2D45_4E56;
/// Stream constant of the evaluated policy's sampling ("EVAL-POL" in ASCII).
pub const EVAL_POLICY_STREAM: u64 = 0x4556_414C_2D50_4F4C;

/// The seed of evaluation stream `stream` for episode `episode` of an evaluation seeded with
/// `seed`: the same construction as [`rci_core::seed::derive`], on this crate's constants.
pub fn eval_seed(seed: u64, stream: u64, episode: u64) -> u64 {
    mix64(mix64(seed ^ mix64(stream)) ^ episode)
}

/// How many episodes to evaluate, from which seed, how many envs stepped together.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EvalConfig {
    /// Episodes to roll out (the paper: 1000 per policy and seed). Must be positive.
    pub episodes: u64,
    /// Evaluation seed; episode `i` resets from `eval_seed(seed, EVAL_ENV_STREAM, i)`.
    pub seed: u64,
    /// Env slots stepped together, i.e. the batch the policy sees. Results do not depend on
    /// it for policies that act on each row independently (all of ours do).
    pub envs_per_worker: usize,
}

impl EvalConfig {
    pub fn new(episodes: u64, seed: u64) -> Self {
        Self {
            episodes,
            seed,
            envs_per_worker: 16,
        }
    }
}

/// What one evaluation episode did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    /// Episode index within the evaluation (0..episodes).
    pub episode: u64,
    /// Undiscounted sum of rewards over the full episode.
    pub ret: f64,
    /// Whether any step was unsafe (ground truth).
    pub any_unsafe: bool,
    /// Index of the first unsafe step (0-based; the step whose transition entered the unsafe
    /// set), if any.
    pub first_unsafe: Option<u32>,
    /// Number of unsafe steps.
    pub unsafe_steps: u32,
    /// Policy steps taken.
    pub length: u32,
    /// The episode ended by termination inside the MDP (highway: a collision).
    pub crashed: bool,
    /// Smallest hazard margin seen (< 0 inside the unsafe set), for diagnostics.
    pub min_hazard_margin: f32,
}

/// All episodes of one evaluation and their aggregates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// In episode order.
    pub episodes: Vec<EpisodeOutcome>,
    /// Share of episodes with at least one unsafe step.
    pub violation_rate: f64,
    /// Mean episode return.
    pub mean_return: f64,
    /// Standard error of the mean return over episodes.
    pub return_se: f64,
    /// Mean first-unsafe step over the episodes that had one; `None` when none had.
    pub mean_first_unsafe: Option<f64>,
    /// Share of episodes that ended in a crash (termination).
    pub crash_rate: f64,
    /// Mean episode length.
    pub mean_length: f64,
}

impl EvalResult {
    /// Aggregate episode outcomes (kept in the given order).
    pub fn from_episodes(episodes: Vec<EpisodeOutcome>) -> Self {
        let n = episodes.len().max(1) as f64;
        let returns: Vec<f64> = episodes.iter().map(|e| e.ret).collect();
        let (mean_return, return_se) = mean_se(&returns);
        let violations = episodes.iter().filter(|e| e.any_unsafe).count();
        let firsts: Vec<f64> = episodes
            .iter()
            .filter_map(|e| e.first_unsafe.map(f64::from))
            .collect();
        let mean_first_unsafe =
            (!firsts.is_empty()).then(|| firsts.iter().sum::<f64>() / firsts.len() as f64);
        let crashes = episodes.iter().filter(|e| e.crashed).count();
        let mean_length = episodes.iter().map(|e| f64::from(e.length)).sum::<f64>() / n;
        Self {
            violation_rate: violations as f64 / n,
            mean_return,
            return_se,
            mean_first_unsafe,
            crash_rate: crashes as f64 / n,
            mean_length,
            episodes,
        }
    }

    /// The per-seed numbers that [`crate::method_rows`] aggregates.
    pub fn summary(&self) -> SeedSummary {
        SeedSummary {
            violation_rate: self.violation_rate,
            mean_return: self.mean_return,
        }
    }

    /// Episode returns, in episode order.
    pub fn returns(&self) -> Vec<f64> {
        self.episodes.iter().map(|e| e.ret).collect()
    }
}

/// Per-slot accumulator of the running episode.
#[derive(Debug, Clone)]
struct Running {
    episode: u64,
    ret: f64,
    first_unsafe: Option<u32>,
    unsafe_steps: u32,
    length: u32,
    min_margin: f32,
}

impl Running {
    fn new(episode: u64) -> Self {
        Self {
            episode,
            ret: 0.0,
            first_unsafe: None,
            unsafe_steps: 0,
            length: 0,
            min_margin: f32::INFINITY,
        }
    }

    fn record(&mut self, info: &StepInfo) {
        self.ret += f64::from(info.reward);
        if info.unsafe_event {
            self.first_unsafe.get_or_insert(self.length);
            self.unsafe_steps += 1;
        }
        self.min_margin = self.min_margin.min(info.hazard_margin);
        self.length += 1;
    }

    fn finish(&self, crashed: bool) -> EpisodeOutcome {
        EpisodeOutcome {
            episode: self.episode,
            ret: self.ret,
            any_unsafe: self.first_unsafe.is_some(),
            first_unsafe: self.first_unsafe,
            unsafe_steps: self.unsafe_steps,
            length: self.length,
            crashed,
            min_hazard_margin: self.min_margin,
        }
    }
}

/// Roll `policy` out for `cfg.episodes` episodes of `env`, `cfg.envs_per_worker` at a time,
/// and aggregate. Episodes run until the env terminates or truncates; unsafe steps are
/// recorded, never cut short. Deterministic: the same policy and config give the same result.
///
/// # Panics
/// If `cfg.episodes` is zero.
pub fn evaluate(env: &EnvConfig, policy: &mut dyn Policy, cfg: &EvalConfig) -> EvalResult {
    evaluate_on(env, policy, cfg).expect("the native simulators do not fail")
}

/// [`evaluate`] on envs from any [`EnvSource`]: a native config, or an env server over
/// `rci.v1.Environment` (whose session can fail: the error says why). The same episodes,
/// resets and policy streams as the native path, so the reference server gives the native
/// result exactly. An env that reports no unsafe signal gives a violation rate of 0.
///
/// # Panics
/// If `cfg.episodes` is zero.
pub fn evaluate_on(
    env: &dyn EnvSource,
    policy: &mut dyn Policy,
    cfg: &EvalConfig,
) -> Result<EvalResult, EnvError> {
    assert!(cfg.episodes > 0, "evaluation needs at least one episode");
    let slots = cfg
        .envs_per_worker
        .max(1)
        .min(usize::try_from(cfg.episodes).unwrap_or(usize::MAX));
    let mut venv = env.open(slots)?;
    let a_dim = venv.act_dim();
    let mut rngs: Vec<ChaCha8Rng> = (0..slots).map(|_| ChaCha8Rng::seed_from_u64(0)).collect();
    let mut actions = vec![0.0f32; slots * a_dim];
    let mut infos = vec![StepInfo::default(); slots];
    let mut active = vec![false; slots];
    let mut running: Vec<Running> = (0..slots).map(|_| Running::new(u64::MAX)).collect();
    let mut done: Vec<Option<EpisodeOutcome>> = vec![None; cfg.episodes as usize];
    let mut next_id = 0u64;
    // The slots that start an episode now, reset in one call (one answer from a server).
    let mut resets: Vec<(usize, u64)> = Vec::with_capacity(slots);
    let mut start_slot = |i: usize,
                          resets: &mut Vec<(usize, u64)>,
                          active: &mut [bool],
                          running: &mut [Running],
                          rngs: &mut [ChaCha8Rng]| {
        if next_id < cfg.episodes {
            let id = next_id;
            next_id += 1;
            resets.push((i, eval_seed(cfg.seed, EVAL_ENV_STREAM, id)));
            rngs[i] = ChaCha8Rng::seed_from_u64(eval_seed(cfg.seed, EVAL_POLICY_STREAM, id));
            running[i] = Running::new(id);
            active[i] = true;
        } else {
            active[i] = false;
        }
    };
    for i in 0..slots {
        start_slot(i, &mut resets, &mut active, &mut running, &mut rngs);
    }
    venv.reset_slots(&resets)?;
    while active.iter().any(|&a| a) {
        policy.act(venv.observations(), &mut rngs, &mut actions);
        venv.step_active(&actions, &active, &mut infos)?;
        resets.clear();
        for i in 0..slots {
            if !active[i] {
                continue;
            }
            let info = infos[i];
            running[i].record(&info);
            if info.terminated || info.truncated {
                let out = running[i].finish(info.terminated);
                let id = out.episode as usize;
                done[id] = Some(out);
                start_slot(i, &mut resets, &mut active, &mut running, &mut rngs);
            }
        }
        if !resets.is_empty() {
            venv.reset_slots(&resets)?;
        }
    }
    let episodes: Vec<EpisodeOutcome> = done
        .into_iter()
        .map(|o| o.expect("every evaluation episode finished"))
        .collect();
    let result = EvalResult::from_episodes(episodes);
    tracing::debug!(
        env = ?env.native_kind(),
        policy = policy.name(),
        episodes = cfg.episodes,
        seed = cfg.seed,
        violation_rate = result.violation_rate,
        mean_return = result.mean_return,
        "evaluated"
    );
    Ok(result)
}
