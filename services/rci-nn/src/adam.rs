//! A small Adam over explicit tensors, shared by the learners that checkpoint their optimizer
//! (`rci-bcql`, which re-exports it as `rci_bcql::adam`, and `rci-bc`). tch's `nn::Optimizer`
//! keeps its moments inside libtorch and does not expose them, so a checkpoint could not
//! restore them; this one holds `exp_avg`, `exp_avg_sq` and the step count itself, which
//! makes resuming bit-exact.
//!
//! The arithmetic is `torch.optim.Adam`'s single-tensor path with its defaults (betas 0.9 and
//! 0.999, eps 1e-8, no weight decay, no amsgrad):
//! `m <- lerp(m, g, 1 - b1)`, `v <- b2 v + (1 - b2) g^2`, `denom = sqrt(v) / sqrt(1 - b2^t) + eps`,
//! `p <- p - lr / (1 - b1^t) * m / denom` (bias corrections in f64 on the host, as PyTorch).

use tch::Tensor;

#[derive(Debug)]
pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Completed steps (PyTorch's per-parameter `state['step']`, equal for all here).
    pub step: u64,
    pub params: Vec<Tensor>,
    pub exp_avg: Vec<Tensor>,
    pub exp_avg_sq: Vec<Tensor>,
}

impl Adam {
    pub fn new(params: Vec<Tensor>, lr: f64) -> Self {
        let zeros = |p: &Tensor| p.detach().zeros_like();
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            exp_avg: params.iter().map(zeros).collect(),
            exp_avg_sq: params.iter().map(zeros).collect(),
            params,
        }
    }

    /// One step with `grads` (one per parameter, same order; an undefined gradient counts as
    /// zero, as for a parameter the loss does not reach).
    pub fn step(&mut self, grads: &[Tensor]) {
        assert_eq!(grads.len(), self.params.len(), "one gradient per parameter");
        self.step += 1;
        let t = self.step as f64;
        let bc1 = 1.0 - self.beta1.powf(t);
        let bc2_sqrt = (1.0 - self.beta2.powf(t)).sqrt();
        let step_size = self.lr / bc1;
        tch::no_grad(|| {
            for i in 0..self.params.len() {
                let g = if grads[i].defined() {
                    grads[i].shallow_clone()
                } else {
                    self.params[i].zeros_like()
                };
                let _ = self.exp_avg[i].lerp_(&g, 1.0 - self.beta1);
                let _ = self.exp_avg_sq[i].g_mul_scalar_(self.beta2);
                let _ = self.exp_avg_sq[i].addcmul_(&g, &(&g * (1.0 - self.beta2)));
                let denom = self.exp_avg_sq[i].sqrt() / bc2_sqrt + self.eps;
                let _ = self.params[i].addcdiv_(&(&self.exp_avg[i] * -step_size), &denom);
            }
        });
    }
}
