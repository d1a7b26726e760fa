//! Stacked runs: K independent BCQ-L runs trained as one model.
//!
//! A budget sweep trains many small runs on one dataset (methods x budgets x seeds). Alone,
//! each update of the default preset's 64-wide nets is a few hundred tiny kernels, and the
//! CPU spends its time launching them, not multiplying. Here run k's every weight is slice k
//! of a stacked tensor (`[K, in, out]` for the VAE and actor layers, `[K*E, in, out]` for the
//! E critic nets of each run), so one update of all K runs is the same few hundred kernels,
//! each K times larger (batched matmuls).
//!
//! # Why it equals K runs alone
//! The runs share no parameter: run k's loss reaches only slice k, so the gradient of the sum
//! of the K losses with respect to slice k is run k's own gradient; Adam is elementwise with
//! one step count, and the soft updates are elementwise. What is per run stays per run:
//! * the RNG: each run draws its minibatch indices and latents from its own [`Bcql`]'s ChaCha
//!   streams, in the order [`Bcql::update`] draws them;
//! * the budget (`q_thres`), the multiplier rule and its state (lambda, PID integral), and the
//!   dataset (run k reads the table of `datasets[which[k]]`: methods differ in their costs);
//! * initialisation: the stack is built from K [`Bcql`]s made by [`Bcql::new`] (or loaded).
//!
//! Only float rounding differs (batched kernels sum in another order), so a stacked run
//! matches the same run alone to about 1e-6 relative over hundreds of updates
//! (`tests/stacked.rs` holds it to 1e-4). [`StackedBcql::into_runs`] writes everything back
//! (weights, targets, Adam moments, multiplier, update count), so checkpoints, agents and
//! evaluation are the single-run code.
//!
//! The update is the Fused one (one target pass for both critics, see the crate docs);
//! a stack refuses `Implementation::Faithful`.

use rci_nn::Matmul;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::config::{BcqlConfig, EvalLatent, Implementation, Multiplier};
use crate::learner::{Bcql, Dataset};
use crate::nets::soft_update;
use crate::{BcqlError, TrainLog};

/// How one single-run parameter maps into its stacked tensor.
#[derive(Debug, Clone, Copy)]
enum Layout {
    /// A PyTorch `Linear` weight `[out, in]`: stacked as `[K, in, out]` (for `baddbmm`).
    Weight,
    /// A `Linear` bias `[out]`: stacked as `[K, 1, out]`.
    Bias,
    /// A [`crate::nets::QEnsemble`] tensor `[E, ...]`: runs concatenated, `[K*E, ...]`.
    Ensemble,
}

/// VAE and actor parameters alternate weight, bias (their `params()` order).
fn linear_layout(i: usize) -> Layout {
    if i.is_multiple_of(2) {
        Layout::Weight
    } else {
        Layout::Bias
    }
}

fn stack(ts: &[Tensor], layout: Layout) -> Tensor {
    let parts: Vec<Tensor> = ts
        .iter()
        .map(|t| {
            let t = t.detach();
            match layout {
                Layout::Weight => t.transpose(0, 1).unsqueeze(0),
                Layout::Bias => t.view([1, 1, -1]),
                Layout::Ensemble => t,
            }
        })
        .collect();
    Tensor::cat(&parts, 0).contiguous()
}

/// Run `k`'s slice of a stacked tensor, in the single-run layout (`e`: nets per run).
fn unstack(t: &Tensor, k: i64, e: i64, layout: Layout) -> Tensor {
    match layout {
        Layout::Weight => t.get(k).transpose(0, 1),
        Layout::Bias => t.get(k).view([-1]),
        Layout::Ensemble => t.narrow(0, k * e, e),
    }
}

/// The stacked parameters and optimizer of one network family.
#[derive(Debug)]
struct Family {
    params: Vec<Tensor>,
    opt: Adam,
    layout: fn(usize) -> Layout,
}

impl Family {
    /// Stack each run's parameters and Adam moments (`get` picks the family of a run).
    fn new(runs: &[Bcql], layout: fn(usize) -> Layout, get: fn(&Bcql) -> &Adam) -> Self {
        let first = get(&runs[0]);
        let each = |f: fn(&Adam) -> &Vec<Tensor>| -> Vec<Tensor> {
            (0..first.params.len())
                .map(|i| {
                    let ts: Vec<Tensor> =
                        runs.iter().map(|r| f(get(r))[i].shallow_clone()).collect();
                    stack(&ts, layout(i))
                })
                .collect()
        };
        let params: Vec<Tensor> = each(|a| &a.params)
            .into_iter()
            .map(|t| t.set_requires_grad(true))
            .collect();
        let mut opt = Adam::new(params.iter().map(|p| p.shallow_clone()).collect(), first.lr);
        opt.exp_avg = each(|a| &a.exp_avg);
        opt.exp_avg_sq = each(|a| &a.exp_avg_sq);
        opt.step = first.step;
        Self {
            params,
            opt,
            layout,
        }
    }

    /// Write run `k`'s slice of the parameters and moments into `run_opt` (whose `params` are
    /// the run's own tensors).
    fn write_back(&self, k: i64, e: i64, run_opt: &mut Adam) {
        for i in 0..self.params.len() {
            let l = (self.layout)(i);
            run_opt.params[i].copy_(&unstack(&self.params[i], k, e, l));
            run_opt.exp_avg[i].copy_(&unstack(&self.opt.exp_avg[i], k, e, l));
            run_opt.exp_avg_sq[i].copy_(&unstack(&self.opt.exp_avg_sq[i], k, e, l));
        }
        run_opt.step = self.opt.step;
    }
}

/// A stacked linear layer: `x [K, M, in] -> [K, M, out]`.
fn linear(mm: Matmul, x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
    mm.baddbmm(b, x, w)
}

/// The decoder (`p`: d1.w, d1.b, d2.w, d2.b, d3.w, d3.b).
fn decode(mm: Matmul, p: &[Tensor], obs: &Tensor, z: &Tensor, max_action: f64) -> Tensor {
    let h = linear(mm, &Tensor::cat(&[obs, z], 2), &p[0], &p[1]).relu();
    let h = linear(mm, &h, &p[2], &p[3]).relu();
    linear(mm, &h, &p[4], &p[5]).tanh() * max_action
}

/// The perturbation actor: `clamp(a + phi * max * pi([s, a]))`, tanh after every layer.
fn act(mm: Matmul, p: &[Tensor], obs: &Tensor, a: &Tensor, phi: f64, max_action: f64) -> Tensor {
    let mut h = Tensor::cat(&[obs, a], 2);
    for l in p.chunks(2) {
        h = linear(mm, &h, &l[0], &l[1]).tanh();
    }
    (h * (phi * max_action) + a).clamp(-max_action, max_action)
}

/// Every critic net of every run on its run's input: `x [K, M, in] -> [K, E, M]`.
fn critics_of(mm: Matmul, p: &[Tensor], x: &Tensor, k: i64, e: i64) -> Tensor {
    let (m, inp) = (x.size()[1], x.size()[2]);
    let mut h = x
        .unsqueeze(1)
        .expand([k, e, m, inp], false)
        .reshape([k * e, m, inp]);
    let layers = p.len() / 2;
    for (l, wb) in p.chunks(2).enumerate() {
        h = linear(mm, &h, &wb[0], &wb[1]);
        if l + 1 < layers {
            h = h.relu();
        }
    }
    h.view([k, e, m])
}

/// The nets the target pass reads: the decoder (VAE params 8..14), the target actor, the
/// target critics.
struct TargetNets<'a> {
    decoder: &'a [Tensor],
    actor: &'a [Tensor],
    critics: &'a [Tensor],
}

/// What follows a layer of the no-grad target pass, in place.
#[derive(Debug, Clone, Copy)]
enum Then {
    Nothing,
    Relu,
    Tanh,
}

/// `y += b`, then `then`, in place: with a ReLU one pass over `y` (`_add_relu_`, which has
/// no gradient: the target pass only), where `baddbmm` would copy the bias into the output
/// before the product and a ReLU would pass over it again.
fn add_then(y: &mut Tensor, b: &Tensor, then: Then) {
    match then {
        Then::Relu => {
            let _ = y.internal_add_relu_(b);
        }
        Then::Tanh => {
            // tanh(x) = 2 sigmoid(2x) - 1: ATen's vectorised sigmoid and three cheap passes
            // take 2.4 ms where MKL's tanh takes 6 on a [16, 2560, 64] block (2 cores), and
            // differ from it by at most 2e-7 (tanh's own error is 3e-8)
            *y += b;
            *y *= 2.0;
            let _ = y.sigmoid_();
            *y *= 2.0;
            *y -= 1.0;
        }
        Then::Nothing => *y += b,
    }
}

/// A stacked f32 layer of the target pass: `then(x @ w + b)`.
fn layer(x: &Tensor, w: &Tensor, b: &Tensor, then: Then) -> Tensor {
    let mut y = x.bmm(w);
    add_then(&mut y, b, then);
    y
}

/// A first layer on `[state, x]` for `n` x's per state, the state's part of the product once
/// per state instead of n times: `state [G, B, s]`, `x [G, B*n, dx]` (row `i*n + j` is
/// state i's j-th), `w [G, s+dx, out]`, `b [G, 1, out]` -> `then([G, B*n, out])`. Exact up
/// to float rounding; it saves 9/10 of the target pass's thin first-layer GEMMs and the
/// `[state, x]` copies they read.
fn layer_per_state(
    state: &Tensor,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    n: i64,
    then: Then,
) -> Tensor {
    let (g, rows, s) = (state.size()[0], state.size()[1], state.size()[2]);
    let dx = x.size()[2];
    let from_state = b.baddbmm(state, &w.narrow(1, 0, s), 1.0, 1.0);
    let from_x = x.bmm(&w.narrow(1, s, dx));
    add_then(
        &mut from_x.view([g, rows, n, -1]),
        &from_state.unsqueeze(2),
        then,
    );
    from_x
}

/// The target pass of the Fused update: every target critic of every run on the target
/// actor's perturbation of `n` decoded candidates per next state. `next_obs [K, B, s]`,
/// `z [K, B*n, latent]`, `(e, n)`: critic nets per run and candidates per state ->
/// `[K, e, B*n]`. Runs under `no_grad` (activations in place).
///
/// In f32 the first layers are factored ([`layer_per_state`]). With bf16 operands they are
/// not: a bf16 product rounds its output, so two partial products round twice where the
/// lone run's one product rounds once, and a stacked run would drift from the same run alone
/// (2e-2 of a figure after 200 updates on an AVX512-BF16 CPU, against 1e-6 unfactored).
fn target_q(
    mm: Matmul,
    nets: &TargetNets,
    next_obs: &Tensor,
    z: &Tensor,
    (e, n): (i64, i64),
    (phi, max_action): (f64, f64),
) -> Tensor {
    if mm == Matmul::Bf16 {
        return target_q_plain(mm, nets, next_obs, z, (e, n), (phi, max_action));
    }
    let d = nets.decoder;
    let h = layer_per_state(next_obs, z, &d[0], &d[1], n, Then::Relu);
    let h = layer(&h, &d[2], &d[3], Then::Relu);
    let mut cand = layer(&h, &d[4], &d[5], Then::Tanh);
    cand *= max_action;

    let p = nets.actor;
    let mut h = layer_per_state(next_obs, &cand, &p[0], &p[1], n, Then::Tanh);
    for l in p[2..].chunks(2) {
        h = layer(&h, &l[0], &l[1], Then::Tanh);
    }
    h *= phi * max_action;
    h += &cand;
    let an = h.clamp_(-max_action, max_action);

    // Each run's inputs once per critic net of the run: [K, M, d] -> [K*e, M, d].
    let per_net = |t: &Tensor| {
        let (k, m, d) = (t.size()[0], t.size()[1], t.size()[2]);
        t.unsqueeze(1)
            .expand([k, e, m, d], false)
            .reshape([k * e, m, d])
    };
    let c = nets.critics;
    let last = c.len() / 2 - 1;
    let relu_unless_last = |l: usize| if l == last { Then::Nothing } else { Then::Relu };
    let (states, actions) = (per_net(next_obs), per_net(&an));
    // The critics in chunks of next states whose hidden layer is about CRITIC_CHUNK_BYTES,
    // so that a chunk's activations are still in cache when the next layer reads them.
    let b = next_obs.size()[1];
    let per_state = states.size()[0] * n * c[0].size()[2] * 4;
    let chunk = (CRITIC_CHUNK_BYTES / per_state).clamp(1, b);
    let chunks: Vec<Tensor> = (0..b)
        .step_by(chunk as usize)
        .map(|s0| {
            let len = chunk.min(b - s0);
            let mut h = layer_per_state(
                &states.narrow(1, s0, len),
                &actions.narrow(1, s0 * n, len * n),
                &c[0],
                &c[1],
                n,
                relu_unless_last(0),
            );
            for (l, wb) in c.chunks(2).enumerate().skip(1) {
                h = layer(&h, &wb[0], &wb[1], relu_unless_last(l));
            }
            h
        })
        .collect();
    let k = next_obs.size()[0];
    Tensor::cat(&chunks, 1).view([k, e, -1])
}

/// The target critics' working set per chunk: a few MiB, inside this CPU class's L3. A stack
/// of 16 trained 6-9% faster in chunks of 16-64 states than in one pass (2 cores, 32 MiB
/// L3); the size scales the chunk down for larger stacks.
const CRITIC_CHUNK_BYTES: i64 = 4 << 20;

/// [`target_q`] unfactored: the candidates decoded on the repeated next states, perturbed,
/// and every critic on `[state, action]`, as [`Bcql::update`] computes them.
fn target_q_plain(
    mm: Matmul,
    nets: &TargetNets,
    next_obs: &Tensor,
    z: &Tensor,
    (e, n): (i64, i64),
    (phi, max_action): (f64, f64),
) -> Tensor {
    let rep = next_obs.repeat_interleave_self_int(n, 1, None);
    let cand = decode(mm, nets.decoder, &rep, z, max_action);
    let an = act(mm, nets.actor, &rep, &cand, phi, max_action);
    let k = next_obs.size()[0];
    critics_of(mm, nets.critics, &Tensor::cat(&[&rep, &an], 2), k, e)
}

/// Per-run `[K]` figures of one stacked update (0-dim reads would sync K times).
#[derive(Debug)]
pub struct StackedStats {
    pub loss_vae: Tensor,
    pub loss_critic: Tensor,
    pub loss_cost_critic: Tensor,
    pub loss_actor: Tensor,
    pub qc_penalty: Tensor,
    pub lambda: Tensor,
    pub q_r: Tensor,
    pub q_c: Tensor,
}

impl StackedStats {
    /// Each run's [`TrainLog`] (one device sync).
    fn logs(&self, update: u64, q_thres: &[f64], updates_per_s: f64) -> Vec<TrainLog> {
        let cols: Vec<Vec<f64>> = [
            &self.loss_vae,
            &self.loss_critic,
            &self.loss_cost_critic,
            &self.loss_actor,
            &self.qc_penalty,
            &self.lambda,
            &self.q_r,
            &self.q_c,
        ]
        .iter()
        .map(|t| {
            let t = t.to_device(Device::Cpu).to_kind(Kind::Double).contiguous();
            let mut v = vec![0.0f64; q_thres.len()];
            t.copy_data(&mut v, q_thres.len());
            v
        })
        .collect();
        (0..q_thres.len())
            .map(|k| TrainLog {
                update,
                loss_vae: cols[0][k],
                loss_critic: cols[1][k],
                loss_cost_critic: cols[2][k],
                loss_actor: cols[3][k],
                qc_penalty: cols[4][k],
                lambda: cols[5][k],
                q_r: cols[6][k],
                q_c: cols[7][k],
                q_thres: q_thres[k],
                updates_per_s,
            })
            .collect()
    }
}

/// K BCQ-L runs in training as one stacked model.
#[derive(Debug)]
pub struct StackedBcql {
    /// The runs as [`Bcql`]s: their RNGs are drawn from during training; the rest of their
    /// state is stale until [`StackedBcql::sync`] or [`StackedBcql::into_runs`].
    runs: Vec<Bcql>,
    /// `[D * n, cols]`: the distinct datasets' tables one after another.
    table: Tensor,
    /// Rows per dataset, and run k's dataset.
    n: usize,
    which: Vec<usize>,
    obs_dim: i64,
    act_dim: i64,
    /// The shared hyperparameters (run 0's; the runs differ only in seed and multiplier).
    cfg: BcqlConfig,
    vae: Family,
    actor: Family,
    actor_old: Vec<Tensor>,
    critics: Family,
    critics_old: Vec<Tensor>,
    /// `[K]`: each run's budget on the critic's scale, multiplier state and rule.
    q_thres: Tensor,
    q_thres_host: Vec<f64>,
    lambda: Tensor,
    err_old: Tensor,
    integral: Tensor,
    is_paper: Tensor,
    is_pid: Tensor,
    alpha: Tensor,
    kp: Tensor,
    ki: Tensor,
    kd: Tensor,
    updates_done: u64,
}

/// The config with what may differ between stacked runs set to one value.
fn shared_part(cfg: &BcqlConfig) -> BcqlConfig {
    BcqlConfig {
        seed: 0,
        multiplier: Multiplier::Off,
        eval_latent: EvalLatent::Sampled,
        ..cfg.clone()
    }
}

impl StackedBcql {
    /// Stack `runs` (made by [`Bcql::new`] or loaded; all at the same update) to train run k on
    /// `datasets[which[k]]`. The runs may differ in seed, budget, multiplier and evaluation
    /// latent; everything else (sizes, learning rates, batch, gamma, ...) must be equal.
    pub fn new(runs: Vec<Bcql>, datasets: &[&Dataset], which: &[usize]) -> Result<Self, BcqlError> {
        let bad = |why: String| Err(BcqlError::Config(format!("stacked runs: {why}")));
        let Some(first) = runs.first() else {
            return bad("no runs".into());
        };
        if which.len() != runs.len() {
            return bad(format!(
                "{} runs but {} dataset indices",
                runs.len(),
                which.len()
            ));
        }
        if let Some(w) = which.iter().find(|&&w| w >= datasets.len()) {
            return bad(format!("dataset index {w} of {} datasets", datasets.len()));
        }
        if first.cfg.implementation != Implementation::Fused {
            return bad("a stack runs the Fused update; the config asks for Faithful".into());
        }
        let shared = shared_part(&first.cfg);
        for (k, r) in runs.iter().enumerate() {
            if shared_part(&r.cfg) != shared {
                return bad(format!(
                    "run {k}'s config differs from run 0's in more than seed, multiplier and \
                     evaluation latent"
                ));
            }
            if (r.obs_dim, r.act_dim, r.device, r.updates_done)
                != (
                    first.obs_dim,
                    first.act_dim,
                    first.device,
                    first.updates_done,
                )
            {
                return bad(format!(
                    "run {k} differs from run 0 in dims, device or updates done"
                ));
            }
        }
        let n = datasets[0].n;
        for (i, d) in datasets.iter().enumerate() {
            if (d.n, d.obs_dim, d.act_dim) != (n, first.obs_dim, first.act_dim) {
                return bad(format!(
                    "dataset {i} has {} rows of {}/{} dims; the stack needs {n} rows of {}/{}",
                    d.n, d.obs_dim, d.act_dim, first.obs_dim, first.act_dim
                ));
            }
        }
        let device = first.device;
        let table = Tensor::cat(
            &datasets
                .iter()
                .map(|d| d.table.shallow_clone())
                .collect::<Vec<_>>(),
            0,
        );
        let vae = Family::new(&runs, linear_layout, |r| &r.opt_vae);
        let actor = Family::new(&runs, linear_layout, |r| &r.opt_actor);
        let critics = Family::new(&runs, |_| Layout::Ensemble, |r| &r.opt_critic);
        let actor_old = (0..actor.params.len())
            .map(|i| {
                let ts: Vec<Tensor> = runs
                    .iter()
                    .map(|r| r.actor_old.params()[i].shallow_clone())
                    .collect();
                stack(&ts, linear_layout(i))
            })
            .collect();
        let critics_old = (0..critics.params.len())
            .map(|i| {
                let ts: Vec<Tensor> = runs
                    .iter()
                    .map(|r| r.critics_old.params()[i].shallow_clone())
                    .collect();
                stack(&ts, Layout::Ensemble)
            })
            .collect();
        let per_run = |f: &dyn Fn(&Bcql) -> f64| -> Tensor {
            let v: Vec<f32> = runs.iter().map(|r| f(r) as f32).collect();
            Tensor::from_slice(&v).to_device(device)
        };
        let gains = |r: &Bcql| match r.cfg.multiplier {
            Multiplier::Paper { alpha, .. } => (alpha, 0.0, 0.0, 0.0),
            Multiplier::Pid { kp, ki, kd } => (0.0, kp, ki, kd),
            Multiplier::Off => (0.0, 0.0, 0.0, 0.0),
        };
        let flag = |f: &dyn Fn(&Multiplier) -> bool| -> Tensor {
            let v: Vec<bool> = runs.iter().map(|r| f(&r.cfg.multiplier)).collect();
            Tensor::from_slice(&v).to_device(device)
        };
        let state = |f: &dyn Fn(&Bcql) -> &Tensor| -> Tensor {
            let ts: Vec<Tensor> = runs.iter().map(|r| f(r).detach().view([1])).collect();
            Tensor::cat(&ts, 0).to_kind(Kind::Float)
        };
        Ok(Self {
            table,
            n,
            which: which.to_vec(),
            obs_dim: first.obs_dim as i64,
            act_dim: first.act_dim as i64,
            cfg: first.cfg.clone(),
            vae,
            actor,
            actor_old,
            critics,
            critics_old,
            q_thres: per_run(&|r| r.q_thres),
            q_thres_host: runs.iter().map(|r| r.q_thres).collect(),
            lambda: state(&|r| &r.mult.lambda),
            err_old: state(&|r| &r.mult.err_old),
            integral: state(&|r| &r.mult.integral),
            is_paper: flag(&|m| matches!(m, Multiplier::Paper { .. })),
            is_pid: flag(&|m| matches!(m, Multiplier::Pid { .. })),
            alpha: per_run(&|r| gains(r).0),
            kp: per_run(&|r| gains(r).1),
            ki: per_run(&|r| gains(r).2),
            kd: per_run(&|r| gains(r).3),
            updates_done: first.updates_done,
            runs,
        })
    }

    pub fn len(&self) -> usize {
        self.runs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.runs.is_empty()
    }

    pub fn updates_done(&self) -> u64 {
        self.updates_done
    }

    /// One update of every run: each run's minibatch and latents from its own RNG (as
    /// [`Bcql::update`]), then the Fused update on all runs at once.
    pub fn update(&mut self) -> StackedStats {
        let cfg = &self.cfg;
        let k = self.runs.len() as i64;
        let (b, s, a) = (cfg.batch_size as i64, self.obs_dim, self.act_dim);
        let nsa = cfg.sample_action_num as i64;
        let (er, ec) = (cfg.reward_nets() as i64, cfg.cost_nets() as i64);
        let e = er + ec;
        let (nq, nqc) = (cfg.num_q as i64, cfg.num_qc as i64);
        let (gamma, beta, tau) = (cfg.gamma, cfg.beta, cfg.tau);
        let (phi, max_a) = (cfg.phi, cfg.max_action);
        let device = self.table.device();
        let mm = cfg.matmul.resolve(device);

        // Per-run draws, in Bcql::update's order: indices, then the latents.
        let mut idx = Vec::with_capacity((k * b) as usize);
        let (mut eps, mut zt, mut za) = (Vec::new(), Vec::new(), Vec::new());
        for (r, &w) in self.runs.iter_mut().zip(&self.which) {
            let off = (w * self.n) as i64;
            idx.extend(r.sample_indices(self.n).into_iter().map(|i| i + off));
            let noise = r.sample_noise();
            eps.push(noise.vae_eps);
            zt.push(noise.z_target);
            za.push(noise.z_actor);
        }
        let rows = self
            .table
            .index_select(0, &Tensor::from_slice(&idx).to_device(device))
            .view([k, b, -1]);
        let col = |start: i64, len: i64| rows.narrow(2, start, len);
        let one = |start: i64| rows.select(2, start);
        let (obs, next_obs, actions) = (col(0, s), col(s, s), col(2 * s, a));
        let (rew, cost) = (one(2 * s + a), one(2 * s + a + 1));
        let (mask_r, mask_c) = (one(2 * s + a + 2), one(2 * s + a + 3));
        let (eps, zt, za) = (
            Tensor::stack(&eps, 0),
            Tensor::stack(&zt, 0),
            Tensor::stack(&za, 0),
        );

        // 1. VAE: per run the mean over its batch, summed over runs.
        let p = &self.vae.params;
        let h = linear(mm, &Tensor::cat(&[&obs, &actions], 2), &p[0], &p[1]).relu();
        let h = linear(mm, &h, &p[2], &p[3]).relu();
        let mean = linear(mm, &h, &p[4], &p[5]);
        let std = linear(mm, &h, &p[6], &p[7]).clamp(-4.0, 15.0).exp();
        let z = &mean + &std * &eps;
        let recon = decode(mm, &p[8..14], &obs, &z, max_a);
        let per_run_mean = |t: Tensor| t.mean_dim([1i64, 2].as_slice(), false, Kind::Float);
        let recon_loss = per_run_mean((&recon - &actions).square());
        let kl = per_run_mean((std.square().log() + 1.0) - mean.square() - std.square()) * -0.5;
        let loss_vae = recon_loss + kl * beta;
        let g = Tensor::run_backward(
            &[&loss_vae.sum(Kind::Float)],
            &self.vae.opt.params,
            false,
            false,
        );
        self.vae.opt.step(&g);

        // 2. Critics: one target pass for both (Fused), then the squared Bellman errors.
        let (backup_r, backup_c) = tch::no_grad(|| {
            let qt = target_q(
                mm,
                &TargetNets {
                    decoder: &self.vae.params[8..14],
                    actor: &self.actor_old,
                    critics: &self.critics_old,
                },
                &next_obs,
                &zt,
                (e, nsa),
                (phi, max_a),
            );
            let mix = |q: Tensor, nets: i64| {
                let q1 = q.narrow(1, 0, nets).amin(1, false);
                let q2 = q.narrow(1, nets, nets).amin(1, false);
                let m = q1.minimum(&q2) * cfg.lmbda + q1.maximum(&q2) * (1.0 - cfg.lmbda);
                m.view([k, b, nsa]).amax(2, false)
            };
            let tr = mix(qt.narrow(1, 0, er), nq);
            let tc = mix(qt.narrow(1, er, ec), nqc);
            (
                &rew + (&mask_r * tr) * gamma,
                &cost + (&mask_c * tc) * gamma,
            )
        });
        let q = critics_of(
            mm,
            &self.critics.params,
            &Tensor::cat(&[&obs, &actions], 2),
            k,
            e,
        );
        let target = Tensor::cat(
            &[
                backup_r.unsqueeze(1).expand([k, er, b], false),
                backup_c.unsqueeze(1).expand([k, ec, b], false),
            ],
            1,
        );
        let per_net = (q - target).square().mean_dim(2, false, Kind::Float);
        let loss_critic = per_net
            .narrow(1, 0, er)
            .sum_dim_intlist(1, false, Kind::Float);
        let loss_cost_critic = per_net
            .narrow(1, er, ec)
            .sum_dim_intlist(1, false, Kind::Float);
        let g = Tensor::run_backward(
            &[&(&loss_critic + &loss_cost_critic).sum(Kind::Float)],
            &self.critics.opt.params,
            false,
            false,
        );
        self.critics.opt.step(&g);

        // 3. Actor (critics and VAE frozen), the multiplier updated inside, as Bcql.
        let a_dec = tch::no_grad(|| decode(mm, &self.vae.params[8..14], &obs, &za, max_a));
        let pi = act(mm, &self.actor.params, &obs, &a_dec, phi, max_a);
        let frozen: Vec<Tensor> = self.critics.params.iter().map(|t| t.detach()).collect();
        let q = critics_of(mm, &frozen, &Tensor::cat(&[&obs, &pi], 2), k, e);
        let q_pi = q.narrow(1, 0, er).amin(1, false);
        let qc_pi = q.narrow(1, er, ec).amin(1, false);
        let lambda = tch::no_grad(|| self.multiplier_step(&qc_pi.detach()));
        let qc_penalty = ((&qc_pi - self.q_thres.unsqueeze(1)) * lambda.unsqueeze(1)).mean_dim(
            1,
            false,
            Kind::Float,
        );
        let loss_actor = -q_pi.mean_dim(1, false, Kind::Float) + &qc_penalty;
        let g = Tensor::run_backward(
            &[&loss_actor.sum(Kind::Float)],
            &self.actor.opt.params,
            false,
            false,
        );
        self.actor.opt.step(&g);

        // 4. Soft target updates.
        let pairs = self
            .critics_old
            .iter_mut()
            .zip(&self.critics.params)
            .chain(self.actor_old.iter_mut().zip(&self.actor.params));
        soft_update(pairs, tau);
        self.updates_done += 1;
        StackedStats {
            loss_vae: loss_vae.detach(),
            loss_critic: loss_critic.detach(),
            loss_cost_critic: loss_cost_critic.detach(),
            loss_actor: loss_actor.detach(),
            qc_penalty: qc_penalty.detach(),
            lambda,
            q_r: q_pi.detach().mean_dim(1, false, Kind::Float),
            q_c: qc_pi.detach().mean_dim(1, false, Kind::Float),
        }
    }

    /// Every run's multiplier from its batch of `qc_pi` (`[K, B]`), by its own rule.
    fn multiplier_step(&mut self, qc_pi: &Tensor) -> Tensor {
        let err = (qc_pi - self.q_thres.unsqueeze(1)).mean_dim(1, false, Kind::Float);
        let paper = (&self.lambda + &err * &self.alpha).relu();
        let diff = (&err - &self.err_old).relu();
        let integral = (&self.integral + &err).relu();
        let pid = (err.relu() * &self.kp + &integral * &self.ki + diff * &self.kd).relu();
        self.lambda = paper.where_self(&self.is_paper, &pid.where_self(&self.is_pid, &self.lambda));
        self.integral = integral.where_self(&self.is_pid, &self.integral);
        self.err_old = err.where_self(&self.is_pid, &self.err_old);
        self.lambda.shallow_clone()
    }

    /// Train every run until `updates_done == until`; `progress(k, log)` gets run k's
    /// [`TrainLog`] every `log_every` updates and after the last one.
    pub fn train_until(
        &mut self,
        until: u64,
        progress: &mut dyn FnMut(usize, &TrainLog),
    ) -> Result<(), BcqlError> {
        let every = self.cfg.log_every as u64;
        let mut t0 = std::time::Instant::now();
        let mut since = 0u64;
        while self.updates_done < until {
            let stats = self.update();
            since += 1;
            let u = self.updates_done;
            if (every > 0 && u.is_multiple_of(every)) || u == until {
                let ups = since as f64 / t0.elapsed().as_secs_f64().max(1e-9);
                let logs = stats.logs(u, &self.q_thres_host, ups);
                if let Some(run) = logs.iter().position(|l| !l.finite()) {
                    return Err(BcqlError::StackedDiverged { run, update: u });
                }
                for (k, log) in logs.iter().enumerate() {
                    progress(k, log);
                }
                t0 = std::time::Instant::now();
                since = 0;
            }
        }
        Ok(())
    }

    /// Write the stacked state back into the runs (weights, targets, Adam moments and step,
    /// multiplier state, update count).
    pub fn sync(&mut self) {
        let e = self.cfg.reward_nets() as i64 + self.cfg.cost_nets() as i64;
        tch::no_grad(|| {
            for (k, r) in self.runs.iter_mut().enumerate() {
                let k = k as i64;
                self.vae.write_back(k, 1, &mut r.opt_vae);
                self.actor.write_back(k, 1, &mut r.opt_actor);
                self.critics.write_back(k, e, &mut r.opt_critic);
                for (i, mut t) in r.actor_old.params().into_iter().enumerate() {
                    t.copy_(&unstack(&self.actor_old[i], k, 1, linear_layout(i)));
                }
                for (i, mut t) in r.critics_old.params().into_iter().enumerate() {
                    t.copy_(&unstack(&self.critics_old[i], k, e, Layout::Ensemble));
                }
                r.mult.lambda = self.lambda.get(k).copy();
                r.mult.err_old = self.err_old.get(k).copy();
                r.mult.integral = self.integral.get(k).copy();
                r.updates_done = self.updates_done;
            }
        });
    }

    /// The runs, synced (see [`StackedBcql::sync`]).
    pub fn runs(&mut self) -> &[Bcql] {
        self.sync();
        &self.runs
    }

    /// The runs, synced, each as if it had been trained alone.
    pub fn into_runs(mut self) -> Vec<Bcql> {
        self.sync();
        self.runs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The factored target pass equals the plain one: candidates decoded on the repeated next
    /// states, perturbed, and every critic on `[state, action]`.
    #[test]
    fn the_factored_target_pass_equals_the_plain_one() {
        tch::manual_seed(7);
        let (k, e, b, n, s, a, lat, hv, h) =
            (3i64, 4i64, 300i64, 10i64, 35i64, 2i64, 4i64, 16i64, 64i64);
        // a stacked MLP's weights and biases, `g` nets of in -> hidden -> hidden -> out
        let mlp = |g: i64, inp: i64, hid: i64, out: i64| -> Vec<Tensor> {
            [(inp, hid), (hid, hid), (hid, out)]
                .iter()
                .flat_map(|&(i, o)| {
                    let w =
                        |rows: i64| Tensor::randn([g, rows, o], (Kind::Float, Device::Cpu)) * 0.3;
                    [w(i), w(1)]
                })
                .collect()
        };
        // enough states that the target critics run in several chunks, the last one short
        assert!(CRITIC_CHUNK_BYTES / (k * e * n * h * 4) < b / 2);
        let decoder = mlp(k, s + lat, hv, a);
        let actor = mlp(k, s + a, h, a);
        let critics = mlp(k * e, s + a, h, 1);
        let next_obs = Tensor::randn([k, b, s], (Kind::Float, Device::Cpu));
        let z = Tensor::randn([k, b * n, lat], (Kind::Float, Device::Cpu));
        let (phi, max_a) = (0.05, 1.0);
        let nets = TargetNets {
            decoder: &decoder,
            actor: &actor,
            critics: &critics,
        };
        let (fast, plain) = tch::no_grad(|| {
            (
                target_q(Matmul::F32, &nets, &next_obs, &z, (e, n), (phi, max_a)),
                target_q_plain(Matmul::F32, &nets, &next_obs, &z, (e, n), (phi, max_a)),
            )
        });
        assert_eq!(fast.size(), [k, e, b * n]);
        assert_eq!(plain.size(), [k, e, b * n]);
        let err = (&fast - &plain).abs().max().double_value(&[]);
        let scale = plain.abs().max().double_value(&[]);
        assert!(err <= 1e-5 * scale, "{err} of {scale}");
        assert!(scale > 0.1, "a test on near-zero values: {scale}");
    }
}
