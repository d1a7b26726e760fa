use crate::{Env, EnvError, StepInfo};

/// Many envs of one type stepped in lockstep in one thread.
///
/// Observations and actions are flat row-major buffers (`n * obs_dim`, `n * act_dim`) so a
/// batched policy reads and writes them without copies. There is no auto-reset: the
/// caller decides what a finished env does next (collect, reset with the next seed).
#[derive(Debug)]
pub struct VecEnv<E> {
    envs: Vec<E>,
    obs: Vec<f32>,
    obs_dim: usize,
    act_dim: usize,
}

impl<E: Env> VecEnv<E> {
    pub fn new(envs: Vec<E>) -> Self {
        assert!(!envs.is_empty(), "a VecEnv needs at least one env");
        let obs_dim = envs[0].obs_dim();
        let act_dim = envs[0].act_dim();
        let obs = vec![0.0; envs.len() * obs_dim];
        Self {
            envs,
            obs,
            obs_dim,
            act_dim,
        }
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// [`Env::unsafe_radius`] of the first env (all envs of a `VecEnv` share one config).
    pub fn unsafe_radius(&self) -> f32 {
        self.envs[0].unsafe_radius()
    }

    /// All current observations, `len() * obs_dim()`.
    pub fn observations(&self) -> &[f32] {
        &self.obs
    }

    /// The current observation of env `i`.
    pub fn observation(&self, i: usize) -> &[f32] {
        &self.obs[i * self.obs_dim..(i + 1) * self.obs_dim]
    }

    pub fn reset_one(&mut self, i: usize, seed: u64) {
        let d = self.obs_dim;
        self.envs[i].reset(seed, &mut self.obs[i * d..(i + 1) * d]);
    }

    /// Step only the envs whose `active` flag is set; the others keep their state.
    pub fn step_active(&mut self, actions: &[f32], active: &[bool], infos: &mut [StepInfo]) {
        let (d, a) = (self.obs_dim, self.act_dim);
        assert_eq!(
            actions.len(),
            self.envs.len() * a,
            "actions buffer has the wrong size"
        );
        assert_eq!(
            active.len(),
            self.envs.len(),
            "active mask has the wrong size"
        );
        for (i, ((env, obs), info)) in self
            .envs
            .iter_mut()
            .zip(self.obs.chunks_exact_mut(d))
            .zip(infos)
            .enumerate()
        {
            if active[i] {
                *info = env.step(&actions[i * a..(i + 1) * a], obs);
            }
        }
    }

    pub fn envs(&self) -> &[E] {
        &self.envs
    }
}

/// A fixed number of env slots stepped in lockstep, wherever the envs run: a [`VecEnv`] in
/// this thread, or a session with an env server in another process (`rci-env-rpc`). That is
/// why it is fallible: a remote env can fail where a native one cannot.
pub trait BatchEnv: Send {
    fn slots(&self) -> usize;
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// [`Env::unsafe_radius`] of the slots' envs.
    fn unsafe_radius(&self) -> f32;
    /// All current observations, `slots() * obs_dim()`.
    fn observations(&self) -> &[f32];
    /// Start a new episode in each `(slot, seed)` (one call, so a remote env answers once).
    fn reset_slots(&mut self, resets: &[(usize, u64)]) -> Result<(), EnvError>;
    /// Step only the slots whose `active` flag is set; `infos` of the others are left as
    /// they are.
    fn step_active(
        &mut self,
        actions: &[f32],
        active: &[bool],
        infos: &mut [StepInfo],
    ) -> Result<(), EnvError>;
}

impl<E: Env> BatchEnv for VecEnv<E> {
    fn slots(&self) -> usize {
        self.len()
    }
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.act_dim
    }
    fn unsafe_radius(&self) -> f32 {
        VecEnv::unsafe_radius(self)
    }
    fn observations(&self) -> &[f32] {
        &self.obs
    }
    fn reset_slots(&mut self, resets: &[(usize, u64)]) -> Result<(), EnvError> {
        for &(i, seed) in resets {
            self.reset_one(i, seed);
        }
        Ok(())
    }
    fn step_active(
        &mut self,
        actions: &[f32],
        active: &[bool],
        infos: &mut [StepInfo],
    ) -> Result<(), EnvError> {
        VecEnv::step_active(self, actions, active, infos);
        Ok(())
    }
}
