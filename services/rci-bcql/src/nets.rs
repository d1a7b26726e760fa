//! The networks, as plain tensors (no `nn::VarStore`): the update needs exact control over
//! which parameters get gradients, the Adam state (see [`crate::adam`]) and the stacked
//! ensemble layout, and a checkpoint must name every tensor.
//!
//! Initialisation follows PyTorch's `nn.Linear` default (kaiming-uniform with a = sqrt(5)):
//! weight and bias ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn from our seeded ChaCha RNG.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rci_nn::Matmul;
use tch::{Device, Kind, Tensor};

fn uniform(rng: &mut ChaCha8Rng, n: usize, bound: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

fn param(data: &[f32], shape: &[i64], device: Device) -> Tensor {
    Tensor::from_slice(data)
        .reshape(shape)
        .to_device(device)
        .set_requires_grad(true)
}

/// A PyTorch-layout linear layer: weight `[out, in]`, bias `[out]`.
#[derive(Debug)]
pub struct Linear {
    pub w: Tensor,
    pub b: Tensor,
    /// Operand precision of the forward (and so of its backward) matmul.
    pub mm: Matmul,
}

impl Linear {
    pub fn new(rng: &mut ChaCha8Rng, inp: usize, out: usize, device: Device, mm: Matmul) -> Self {
        let bound = 1.0 / (inp as f32).sqrt();
        let w = uniform(rng, inp * out, bound);
        let b = uniform(rng, out, bound);
        Self {
            w: param(&w, &[out as i64, inp as i64], device),
            b: param(&b, &[out as i64], device),
            mm,
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.mm.linear(x, &self.w, &self.b)
    }

    fn detached(&self) -> Self {
        Self {
            w: self.w.detach(),
            b: self.b.detach(),
            mm: self.mm,
        }
    }

    fn deep_copy(&self) -> Self {
        Self {
            w: self.w.detach().copy().set_requires_grad(true),
            b: self.b.detach().copy().set_requires_grad(true),
            mm: self.mm,
        }
    }
}

/// OSRL's `VAE` (encoder e1, e2 -> mean, log_std; decoder d1, d2, d3), latent 2A.
#[derive(Debug)]
pub struct Vae {
    pub e1: Linear,
    pub e2: Linear,
    pub mean: Linear,
    pub log_std: Linear,
    pub d1: Linear,
    pub d2: Linear,
    pub d3: Linear,
    pub latent: i64,
    pub max_action: f64,
}

impl Vae {
    pub fn new(
        rng: &mut ChaCha8Rng,
        s: usize,
        a: usize,
        h: usize,
        max_action: f64,
        device: Device,
        mm: Matmul,
    ) -> Self {
        let l = 2 * a;
        Self {
            e1: Linear::new(rng, s + a, h, device, mm),
            e2: Linear::new(rng, h, h, device, mm),
            mean: Linear::new(rng, h, l, device, mm),
            log_std: Linear::new(rng, h, l, device, mm),
            d1: Linear::new(rng, s + l, h, device, mm),
            d2: Linear::new(rng, h, h, device, mm),
            d3: Linear::new(rng, h, a, device, mm),
            latent: l as i64,
            max_action,
        }
    }

    /// `(recon, mean, std)` with `z = mean + std * eps` (`eps` ~ N(0, 1), `[B, 2A]`).
    pub fn forward(&self, obs: &Tensor, act: &Tensor, eps: &Tensor) -> (Tensor, Tensor, Tensor) {
        let h = self.e1.forward(&Tensor::cat(&[obs, act], 1)).relu();
        let h = self.e2.forward(&h).relu();
        let mean = self.mean.forward(&h);
        let std = self.log_std.forward(&h).clamp(-4.0, 15.0).exp();
        let z = &mean + &std * eps;
        (self.decode(obs, &z), mean, std)
    }

    /// Decoder; OSRL draws `z ~ N(0,1)` clamped to [-0.5, 0.5] when none is given: here the
    /// caller passes that draw in.
    pub fn decode(&self, obs: &Tensor, z: &Tensor) -> Tensor {
        let h = self.d1.forward(&Tensor::cat(&[obs, z], 1)).relu();
        let h = self.d2.forward(&h).relu();
        self.d3.forward(&h).tanh() * self.max_action
    }

    /// OSRL state-dict names (without the `vae.` prefix) and tensors.
    pub fn named(&self) -> Vec<(String, &Tensor)> {
        let mut v = Vec::new();
        for (name, l) in [
            ("e1", &self.e1),
            ("e2", &self.e2),
            ("mean", &self.mean),
            ("log_std", &self.log_std),
            ("d1", &self.d1),
            ("d2", &self.d2),
            ("d3", &self.d3),
        ] {
            v.push((format!("{name}.weight"), &l.w));
            v.push((format!("{name}.bias"), &l.b));
        }
        v
    }

    pub fn params(&self) -> Vec<Tensor> {
        self.named()
            .into_iter()
            .map(|(_, t)| t.shallow_clone())
            .collect()
    }

    /// A view of the decoder only, for the no-grad passes and the agent.
    pub fn decoder_detached(&self) -> Decoder {
        Decoder {
            d1: self.d1.detached(),
            d2: self.d2.detached(),
            d3: self.d3.detached(),
            max_action: self.max_action,
        }
    }
}

/// The VAE's decoder (for the evaluation agent).
#[derive(Debug)]
pub struct Decoder {
    pub d1: Linear,
    pub d2: Linear,
    pub d3: Linear,
    pub max_action: f64,
}

impl Decoder {
    pub fn decode(&self, obs: &Tensor, z: &Tensor) -> Tensor {
        let h = self.d1.forward(&Tensor::cat(&[obs, z], 1)).relu();
        let h = self.d2.forward(&h).relu();
        self.d3.forward(&h).tanh() * self.max_action
    }

    pub fn deep_copy(&self) -> Self {
        Self {
            d1: self.d1.deep_copy().detached(),
            d2: self.d2.deep_copy().detached(),
            d3: self.d3.deep_copy().detached(),
            max_action: self.max_action,
        }
    }
}

/// OSRL's `MLPGaussianPerturbationActor`: `clamp(a + phi * max_action * pi([s, a]), +-max)`,
/// pi = Linear tanh ... Linear tanh.
#[derive(Debug)]
pub struct Actor {
    pub layers: Vec<Linear>,
    pub phi: f64,
    pub max_action: f64,
}

impl Actor {
    /// Sizes, phi and max_action from `cfg` (`actor_hidden`, `phi`, `max_action`).
    pub fn new(
        rng: &mut ChaCha8Rng,
        s: usize,
        a: usize,
        cfg: &crate::BcqlConfig,
        device: Device,
        mm: Matmul,
    ) -> Self {
        let (phi, max_action) = (cfg.phi, cfg.max_action);
        let mut sizes = vec![s + a];
        sizes.extend_from_slice(&cfg.actor_hidden);
        sizes.push(a);
        let layers = sizes
            .windows(2)
            .map(|w| Linear::new(rng, w[0], w[1], device, mm))
            .collect();
        Self {
            layers,
            phi,
            max_action,
        }
    }

    pub fn forward(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        let mut h = Tensor::cat(&[obs, act], 1);
        for l in &self.layers {
            h = l.forward(&h).tanh();
        }
        let a = h * (self.phi * self.max_action);
        (a + act).clamp(-self.max_action, self.max_action)
    }

    /// OSRL names without the `actor.` prefix: `pi.{0,2,4,..}.{weight,bias}`.
    pub fn named(&self) -> Vec<(String, &Tensor)> {
        let mut v = Vec::new();
        for (i, l) in self.layers.iter().enumerate() {
            v.push((format!("pi.{}.weight", 2 * i), &l.w));
            v.push((format!("pi.{}.bias", 2 * i), &l.b));
        }
        v
    }

    pub fn params(&self) -> Vec<Tensor> {
        self.named()
            .into_iter()
            .map(|(_, t)| t.shallow_clone())
            .collect()
    }

    /// An independent copy (the target actor), not requiring grad.
    pub fn deep_copy(&self) -> Self {
        Self {
            layers: self
                .layers
                .iter()
                .map(|l| l.deep_copy().detached())
                .collect(),
            phi: self.phi,
            max_action: self.max_action,
        }
    }
}

/// E independent Q-nets `Linear(in, h1) relu ... Linear(hk, 1)` with stacked weights
/// `w[l]: [E, in_l, out_l]`, `b[l]: [E, 1, out_l]`. Both critics of BCQ-L live in one ensemble:
/// rows `0..2*num_q` are the reward critic (`q1_nets` then `q2_nets`), the rest the cost critic.
/// Reward and cost critics have disjoint rows, so one joint Adam equals OSRL's two Adams
/// (same lr, elementwise updates, equal step counts).
#[derive(Debug)]
pub struct QEnsemble {
    pub w: Vec<Tensor>,
    pub b: Vec<Tensor>,
    pub e: i64,
    pub mm: Matmul,
}

impl QEnsemble {
    pub fn new(
        rng: &mut ChaCha8Rng,
        e: usize,
        inp: usize,
        hidden: &[usize],
        device: Device,
        mm: Matmul,
    ) -> Self {
        let mut sizes = vec![inp];
        sizes.extend_from_slice(hidden);
        sizes.push(1);
        let (mut w, mut b) = (Vec::new(), Vec::new());
        for win in sizes.windows(2) {
            let (i, o) = (win[0], win[1]);
            let bound = 1.0 / (i as f32).sqrt();
            let mut wd = Vec::with_capacity(e * i * o);
            let mut bd = Vec::with_capacity(e * o);
            for _ in 0..e {
                // Drawn in PyTorch's [out, in] order, stored transposed as [in, out].
                let wk = uniform(rng, i * o, bound);
                for r in 0..i {
                    for c in 0..o {
                        wd.push(wk[c * i + r]);
                    }
                }
                bd.extend(uniform(rng, o, bound));
            }
            w.push(param(&wd, &[e as i64, i as i64, o as i64], device));
            b.push(param(&bd, &[e as i64, 1, o as i64], device));
        }
        Self {
            w,
            b,
            e: e as i64,
            mm,
        }
    }

    /// All nets at once on a shared input `x: [N, in]` -> `[E, N]` (batched matmuls).
    pub fn forward_fused(&self, x: &Tensor) -> Tensor {
        let n = x.size()[0];
        let inp = x.size()[1];
        let mut h = x.unsqueeze(0).expand([self.e, n, inp], false);
        let last = self.w.len() - 1;
        for (l, (w, b)) in self.w.iter().zip(&self.b).enumerate() {
            h = self.mm.baddbmm(b, &h, w);
            if l < last {
                h = h.relu();
            }
        }
        h.squeeze_dim(-1)
    }

    /// Nets `range` one by one on `x: [N, in]` (OSRL's per-module loop) -> one `[N]` each.
    pub fn forward_each(&self, x: &Tensor, range: std::ops::Range<usize>) -> Vec<Tensor> {
        let ws: Vec<Vec<Tensor>> = self.w.iter().map(|w| w.unbind(0)).collect();
        let bs: Vec<Vec<Tensor>> = self.b.iter().map(|b| b.unbind(0)).collect();
        let last = self.w.len() - 1;
        range
            .map(|k| {
                let mut h = x.shallow_clone();
                for l in 0..=last {
                    h = self.mm.addmm(&bs[l][k], &h, &ws[l][k]);
                    if l < last {
                        h = h.relu();
                    }
                }
                h.squeeze_dim(-1)
            })
            .collect()
    }

    pub fn params(&self) -> Vec<Tensor> {
        self.w
            .iter()
            .zip(&self.b)
            .flat_map(|(w, b)| [w.shallow_clone(), b.shallow_clone()])
            .collect()
    }

    pub fn detached(&self) -> Self {
        Self {
            w: self.w.iter().map(|t| t.detach()).collect(),
            b: self.b.iter().map(|t| t.detach()).collect(),
            e: self.e,
            mm: self.mm,
        }
    }

    /// An independent copy (the target critics), not requiring grad.
    pub fn deep_copy(&self) -> Self {
        Self {
            w: self.w.iter().map(|t| t.detach().copy()).collect(),
            b: self.b.iter().map(|t| t.detach().copy()).collect(),
            e: self.e,
            mm: self.mm,
        }
    }

    /// OSRL state-dict entries for nets `rows` of this ensemble as one
    /// `EnsembleDoubleQCritic` with `num_q = rows.len() / 2` (first half `q1_nets`, second
    /// half `q2_nets`), in PyTorch layout (`weight [out, in]`, `bias [out]`), contiguous.
    pub fn osrl_named(&self, rows: std::ops::Range<usize>) -> Vec<(String, Tensor)> {
        let num_q = rows.len() / 2;
        let mut v = Vec::new();
        for (j, k) in rows.enumerate() {
            let (group, idx) = if j < num_q {
                ("q1_nets", j)
            } else {
                ("q2_nets", j - num_q)
            };
            for (l, (w, b)) in self.w.iter().zip(&self.b).enumerate() {
                let wk = w.get(k as i64).detach().transpose(0, 1).contiguous();
                let bk = b.get(k as i64).detach().squeeze_dim(0).contiguous();
                v.push((format!("{group}.{idx}.{}.weight", 2 * l), wk));
                v.push((format!("{group}.{idx}.{}.bias", 2 * l), bk));
            }
        }
        v
    }
}

/// Soft target update `tgt <- tau * src + (1 - tau) * tgt` over (target, source) pairs.
pub fn soft_update<'a>(pairs: impl Iterator<Item = (&'a mut Tensor, &'a Tensor)>, tau: f64) {
    tch::no_grad(|| {
        for (t, src) in pairs {
            let v = src * tau + &*t * (1.0 - tau);
            t.copy_(&v);
        }
    });
}

/// `kind` helper: a scalar f32 tensor on `device`.
pub fn scalar(v: f64, device: Device) -> Tensor {
    Tensor::from_slice(&[v as f32])
        .to_device(device)
        .to_kind(Kind::Float)
        .squeeze()
}
