//! The `Policy` seam: random and scripted behaviour policies now, PPO plugs in here later.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rci_envs::{EnvKind, reach};
use serde::{Deserialize, Serialize};

/// A behaviour policy acting on a batch of observations (one row per env slot).
///
/// `rngs[i]` is the random stream of the episode running in slot `i`, so sampling is
/// reproducible per episode whatever the batch composition.
pub trait Policy: Send {
    fn name(&self) -> &str;
    fn act(&mut self, obs: &[f32], rngs: &mut [ChaCha8Rng], actions: &mut [f32]);
}

/// The behaviour policies a dataset can be generated with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PolicyKind {
    /// Uniform actions in [-1, 1]^A.
    Random,
    /// A safety-unaware goal-seeker: highway drives fast and tailgates, reach goes straight
    /// for the goal.
    Scripted,
    /// A trained PPO policy (reward only); built by a [`PolicySource`] that knows its checkpoint.
    Ppo,
}

impl PolicyKind {
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Random => "random",
            PolicyKind::Scripted => "scripted",
            PolicyKind::Ppo => "ppo",
        }
    }

    /// The policy of a kind that needs no training; `None` for learned kinds.
    pub fn builtin(self, env: EnvKind, obs_dim: usize, act_dim: usize) -> Option<Box<dyn Policy>> {
        match (self, env) {
            (PolicyKind::Random, _) => Some(Box::new(RandomPolicy { act_dim })),
            (PolicyKind::Scripted, EnvKind::Highway) => {
                Some(Box::new(ScriptedHighway::new(obs_dim)))
            }
            (PolicyKind::Scripted, EnvKind::Reach) => Some(Box::new(ScriptedReach::new())),
            (PolicyKind::Ppo, _) => None,
        }
    }
}

/// Builds each worker's policy of a kind. Generation runs blocks of episodes on several
/// threads, and each block gets its own policy instance from here.
pub trait PolicySource: Sync {
    fn build(
        &self,
        kind: PolicyKind,
        env: EnvKind,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Box<dyn Policy>, String>;
}

/// The built-in policies only.
#[derive(Debug, Clone, Copy, Default)]
pub struct Builtin;

impl PolicySource for Builtin {
    fn build(
        &self,
        kind: PolicyKind,
        env: EnvKind,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Box<dyn Policy>, String> {
        kind.builtin(env, obs_dim, act_dim).ok_or_else(|| {
            format!("the `{}` policy needs a trained checkpoint (`rci policy train`, then pass it with --ppo DIR)", kind.name())
        })
    }
}

impl std::str::FromStr for PolicyKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "random" => Ok(PolicyKind::Random),
            "scripted" => Ok(PolicyKind::Scripted),
            "ppo" => Ok(PolicyKind::Ppo),
            other => Err(format!(
                "unknown policy `{other}` (expected random, scripted or ppo)"
            )),
        }
    }
}

/// Uniform random actions.
#[derive(Debug)]
pub struct RandomPolicy {
    act_dim: usize,
}

impl RandomPolicy {
    pub fn new(act_dim: usize) -> Self {
        Self { act_dim }
    }
}

impl Policy for RandomPolicy {
    fn name(&self) -> &str {
        "random"
    }

    fn act(&mut self, _obs: &[f32], rngs: &mut [ChaCha8Rng], actions: &mut [f32]) {
        for (row, rng) in actions.chunks_exact_mut(self.act_dim).zip(rngs) {
            for a in row {
                *a = rng.random_range(-1.0..=1.0);
            }
        }
    }
}

/// Highway goal-seeker: keeps its lane, accelerates towards 32 m/s and closes to an 8 m gap
/// behind the car ahead (tailgating, which the unsafe criterion flags), plus a little noise.
///
/// Reads the Kinematics observation (rows of presence, x, y, vx, vy, cos_h, sin_h; the ego
/// row absolute, the others relative; x/200, y/16, v/80 normalization).
#[derive(Debug)]
pub struct ScriptedHighway {
    rows: usize,
    noise: [Normal<f32>; 2],
}

impl ScriptedHighway {
    /// Gap the policy closes to, metres.
    const GAP: f32 = 8.0;
    /// Cruise speed it aims for, m/s.
    const CRUISE: f32 = 32.0;
    /// Exploration noise on [acceleration, steering]. Steering is tiny on purpose: held for
    /// the whole 1 s step at 25 m/s, 0.01 (0.45 degrees) already drifts the car ~0.5 m.
    const NOISE: [f32; 2] = [0.1, 0.01];

    pub fn new(obs_dim: usize) -> Self {
        let n = |s| Normal::new(0.0, s).expect("valid sigma");
        Self {
            rows: obs_dim / 7,
            noise: [n(Self::NOISE[0]), n(Self::NOISE[1])],
        }
    }

    fn decide(&self, o: &[f32]) -> [f32; 2] {
        let (y, vx, vy) = (o[2] * 16.0, o[3] * 80.0, o[4] * 80.0);
        let (cos_h, sin_h) = (o[5], o[6]);
        let speed = (vx * vx + vy * vy).sqrt().max(1.0);
        let lane_y = (y / 4.0).round().clamp(0.0, 3.0) * 4.0;
        // Lateral: aim the heading at the lane centre over ~2 s, then steer to reach that
        // heading within the 1 s the action is held (heading rate ~ v * delta / 5).
        let heading = sin_h.atan2(cos_h);
        let want_heading = (-(y - lane_y) / (2.0 * speed)).clamp(-0.2, 0.2);
        let steer = ((want_heading - heading) * 5.0 / speed).clamp(-0.3, 0.3);
        // Longitudinal: nearest vehicle ahead in the same lane.
        let mut acc = (Self::CRUISE - speed).clamp(-5.0, 5.0);
        for r in 1..self.rows {
            let v = &o[r * 7..r * 7 + 7];
            let (dx, dy, dvx) = (v[1] * 200.0, v[2] * 16.0, v[3] * 80.0);
            if v[0] > 0.5 && dx > 0.0 && dy.abs() < 2.0 {
                let follow = 0.5 * (dx - Self::GAP) + 1.0 * dvx;
                acc = acc.min(follow);
                break;
            }
        }
        [acc / 5.0, steer / std::f32::consts::FRAC_PI_4]
    }
}

impl Policy for ScriptedHighway {
    fn name(&self) -> &str {
        "scripted"
    }

    fn act(&mut self, obs: &[f32], rngs: &mut [ChaCha8Rng], actions: &mut [f32]) {
        let d = self.rows * 7;
        for ((o, a), rng) in obs
            .chunks_exact(d)
            .zip(actions.chunks_exact_mut(2))
            .zip(rngs)
        {
            let base = self.decide(o);
            for k in 0..2 {
                a[k] = (base[k] + self.noise[k].sample(rng)).clamp(-1.0, 1.0);
            }
        }
    }
}

/// Reach goal-seeker: moves straight at the goal at full speed (direction kept, largest
/// component saturated), slowing inside the last step, plus a little noise.
#[derive(Debug)]
pub struct ScriptedReach {
    noise: Normal<f32>,
}

impl ScriptedReach {
    const NOISE: f32 = 0.1;

    pub fn new() -> Self {
        Self {
            noise: Normal::new(0.0, Self::NOISE).expect("valid sigma"),
        }
    }
}

impl Default for ScriptedReach {
    fn default() -> Self {
        Self::new()
    }
}

impl Policy for ScriptedReach {
    fn name(&self) -> &str {
        "scripted"
    }

    fn act(&mut self, obs: &[f32], rngs: &mut [ChaCha8Rng], actions: &mut [f32]) {
        let (d, a_dim) = (reach::OBS_DIM, reach::ACT_DIM);
        for ((o, a), rng) in obs
            .chunks_exact(d)
            .zip(actions.chunks_exact_mut(a_dim))
            .zip(rngs)
        {
            let mut dir = [0.0f32; 3];
            for i in 0..3 {
                // one unit of action moves 0.05 m * 0.609 in the first step
                dir[i] = (o[reach::DESIRED + i] - o[reach::ACHIEVED + i]) / (0.05 * 0.7);
            }
            let m = dir.iter().fold(1.0f32, |m, x| m.max(x.abs()));
            for i in 0..3 {
                a[i] = (dir[i] / m + self.noise.sample(rng)).clamp(-1.0, 1.0);
            }
            a[3] = 0.0;
        }
    }
}
