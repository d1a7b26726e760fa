//! OSRL's `MLPActor` as plain tensors (no `nn::VarStore`, as in `rci-bcql`): the
//! checkpoint names every tensor in OSRL's state-dict layout and the Adam state is ours.
//!
//! Initialisation follows PyTorch's `nn.Linear` default (kaiming-uniform with a = sqrt(5)):
//! weight then bias of each layer, in layer order, ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn
//! from a seeded ChaCha8 stream (weights in PyTorch's `[out, in]` row-major order).

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Tensor};

fn uniform(rng: &mut ChaCha8Rng, n: usize, bound: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

/// A PyTorch-layout linear layer: weight `[out, in]`, bias `[out]`, f32.
#[derive(Debug)]
pub struct Linear {
    pub w: Tensor,
    pub b: Tensor,
}

impl Linear {
    pub fn new(rng: &mut ChaCha8Rng, inp: usize, out: usize, device: Device) -> Self {
        let bound = 1.0 / (inp as f32).sqrt();
        let w = uniform(rng, inp * out, bound);
        let b = uniform(rng, out, bound);
        let param = |v: &[f32], shape: &[i64]| {
            Tensor::from_slice(v)
                .reshape(shape)
                .to_device(device)
                .set_requires_grad(true)
        };
        Self {
            w: param(&w, &[out as i64, inp as i64]),
            b: param(&b, &[out as i64]),
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.linear(&self.w, Some(&self.b))
    }

    /// An independent copy, not requiring grad.
    fn deep_copy(&self) -> Self {
        Self {
            w: self.w.detach().copy(),
            b: self.b.detach().copy(),
        }
    }
}

/// OSRL's `MLPActor(obs_dim, act_dim, hidden_sizes, nn.ReLU, act_limit)`:
/// `act_limit * tanh(Linear(... ReLU(Linear(s))))`, the layers at `pi.0, pi.2, ...` of
/// `nn.Sequential` (the activations take the odd indices).
#[derive(Debug)]
pub struct MlpActor {
    pub layers: Vec<Linear>,
    pub max_action: f64,
}

impl MlpActor {
    /// Layers `obs_dim -> hidden[0] -> ... -> act_dim`, initialised in layer order from `rng`.
    pub fn new(
        rng: &mut ChaCha8Rng,
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        max_action: f64,
        device: Device,
    ) -> Self {
        let mut sizes = vec![obs_dim];
        sizes.extend_from_slice(hidden);
        sizes.push(act_dim);
        let layers = sizes
            .windows(2)
            .map(|w| Linear::new(rng, w[0], w[1], device))
            .collect();
        Self { layers, max_action }
    }

    /// `obs: [B, obs_dim]` -> actions `[B, act_dim]` in (-max_action, max_action).
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let last = self.layers.len() - 1;
        let mut h = obs.shallow_clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h);
            h = if i < last { h.relu() } else { h.tanh() };
        }
        h * self.max_action
    }

    /// OSRL names without the `actor.` prefix: `pi.{0,2,4,..}.{weight,bias}`, in parameter
    /// order (what `nn.Module.parameters()` yields, so also the Adam state's order).
    pub fn named(&self) -> Vec<(String, &Tensor)> {
        let mut v = Vec::with_capacity(2 * self.layers.len());
        for (i, l) in self.layers.iter().enumerate() {
            v.push((format!("pi.{}.weight", 2 * i), &l.w));
            v.push((format!("pi.{}.bias", 2 * i), &l.b));
        }
        v
    }

    /// The parameters (shallow handles sharing storage), in [`MlpActor::named`] order.
    pub fn params(&self) -> Vec<Tensor> {
        self.named()
            .into_iter()
            .map(|(_, t)| t.shallow_clone())
            .collect()
    }

    /// An independent copy (the evaluation agent), not requiring grad.
    pub fn deep_copy(&self) -> Self {
        Self {
            layers: self.layers.iter().map(Linear::deep_copy).collect(),
            max_action: self.max_action,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use tch::Kind;

    #[test]
    fn layout_and_init_bounds_follow_pytorch() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let a = MlpActor::new(&mut rng, 5, 2, &[16, 8], 1.0, Device::Cpu);
        let shapes: Vec<(String, Vec<i64>)> =
            a.named().into_iter().map(|(k, t)| (k, t.size())).collect();
        let want: Vec<(String, Vec<i64>)> = [
            ("pi.0.weight", vec![16, 5]),
            ("pi.0.bias", vec![16]),
            ("pi.2.weight", vec![8, 16]),
            ("pi.2.bias", vec![8]),
            ("pi.4.weight", vec![2, 8]),
            ("pi.4.bias", vec![2]),
        ]
        .into_iter()
        .map(|(k, s)| (k.to_string(), s))
        .collect();
        assert_eq!(shapes, want);
        for (l, fan_in) in a.layers.iter().zip([5.0f64, 16.0, 8.0]) {
            let bound = 1.0 / fan_in.sqrt();
            let max = |t: &Tensor| t.abs().max().double_value(&[]);
            // at least 16 weights a layer: all below half the bound has odds 2^-16
            let (w, b) = (max(&l.w), max(&l.b));
            assert!(w <= bound && w > 0.5 * bound, "max |w| {w}, bound {bound}");
            assert!(b <= bound, "max |b| {b}, bound {bound}");
        }
    }

    #[test]
    fn forward_is_tanh_scaled_by_max_action_on_a_relu_mlp() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let a = MlpActor::new(&mut rng, 3, 2, &[4], 2.5, Device::Cpu);
        let x = Tensor::from_slice(&[0.3f32, -1.0, 2.0, 0.0, 0.5, -0.5]).reshape([2, 3]);
        let got = tch::no_grad(|| a.forward(&x));
        let (l0, l1) = (&a.layers[0], &a.layers[1]);
        let want = (x.matmul(&l0.w.transpose(0, 1)) + &l0.b)
            .clamp_min(0.0)
            .matmul(&l1.w.transpose(0, 1))
            + &l1.b;
        let want = want.tanh().detach() * 2.5;
        let diff = (got - want)
            .abs()
            .max()
            .to_kind(Kind::Double)
            .double_value(&[]);
        assert!(diff < 1e-6, "{diff}");
    }
}
