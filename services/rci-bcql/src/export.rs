//! A trained policy as one safetensors file that plain PyTorch loads into an `nn.Module`
//! (`examples/python/rci_policy.py` is that module; `tests/interop/policy_check.py` compares
//! its actions with this crate's).
//!
//! The file holds what OSRL's `act` needs, the VAE decoder and the perturbation actor, in
//! PyTorch's `nn.Linear` layout (`weight [out, in]`, `bias [out]`), f32:
//!
//! | tensor | shape |
//! |---|---|
//! | `decoder.d1.weight`, `.bias` | `[H, S + L]`, `[H]` (`L = 2A`, the latent) |
//! | `decoder.d2.weight`, `.bias` | `[H, H]`, `[H]` |
//! | `decoder.d3.weight`, `.bias` | `[A, H]`, `[A]` |
//! | `actor.pi.{0,2,..}.weight`, `.bias` | `[h1, S + A]` ... `[A, hk]` (an `nn.Sequential` of Linear, Tanh) |
//! | `critics.w.{l}`, `critics.b.{l}` | `[E, in_l, out_l]`, `[E, 1, out_l]`: E Q-nets stacked, reward rows first (`x @ w + b`, relu between layers, `in_0 = S + A`, last `out = 1`) |
//!
//! and in the header's `__metadata__` (strings): `format` ([`POLICY_FORMAT`]), `obs_dim`,
//! `act_dim`, `latent_dim`, `max_action`, `phi`, `latent_clip` (0.5), `lambda`,
//! `reward_nets`, `cost_nets`, `latent_rule` (`zero`, `sampled` or `best:K`: how the training
//! evaluated the policy), plus whatever the caller adds (the learner adds `run_id`, `updates`
//! and the env config as `env`).
//!
//! One candidate for state `s` and latent `z` (`z = 0`, or `N(0, 1)` clipped to
//! +-`latent_clip`): `a0 = max_action * tanh(d3(relu(d2(relu(d1([s, z]))))))`,
//! `a = clip(a0 + phi * max_action * pi([s, a0]), +-max_action)` with tanh after every layer
//! of `pi`. With `best:K`, K candidates per state and the one maximizing
//! `min(Q_r) - lambda * min(Q_c)` over the reward and the cost rows of the critics.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use tch::{Device, Kind, Tensor};

use crate::BcqlError;
use crate::agent::BcqlAgent;
use crate::config::EvalLatent;

/// The `format` metadata value; a reader refuses any other.
pub const POLICY_FORMAT: &str = "rci-bcql-policy/1";

/// The clip of OSRL's sampled decoder latent.
pub const LATENT_CLIP: f64 = 0.5;

/// `zero`, `sampled` or `best:K` (the rule the training evaluated with).
fn latent_rule(l: EvalLatent) -> String {
    match l {
        EvalLatent::Zero => "zero".into(),
        EvalLatent::Sampled => "sampled".into(),
        EvalLatent::Best { candidates } => format!("best:{candidates}"),
    }
}

fn f32_bytes(t: &Tensor) -> (Vec<usize>, Vec<u8>) {
    let t = t
        .detach()
        .to_device(Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous();
    let shape = t.size().iter().map(|&d| d as usize).collect();
    let n = t.numel();
    let mut v = vec![0f32; n];
    t.copy_data(&mut v, n);
    (shape, bytemuck::cast_slice(&v).to_vec())
}

impl BcqlAgent {
    /// The tensors of the export, by name (see the module docs).
    pub fn policy_tensors(&self) -> Vec<(String, &Tensor)> {
        let d = self.decoder();
        let mut v = Vec::new();
        for (name, l) in [("d1", &d.d1), ("d2", &d.d2), ("d3", &d.d3)] {
            v.push((format!("decoder.{name}.weight"), &l.w));
            v.push((format!("decoder.{name}.bias"), &l.b));
        }
        for (k, t) in self.actor().named() {
            v.push((format!("actor.{k}"), t));
        }
        let (q, _, _) = self.critics();
        for (l, (w, b)) in q.w.iter().zip(&q.b).enumerate() {
            v.push((format!("critics.w.{l}"), w));
            v.push((format!("critics.b.{l}"), b));
        }
        v
    }

    /// Write the policy to `path` (atomically: a temp file beside it, then a rename), with
    /// `extra` metadata beside the module docs' keys.
    pub fn export_safetensors(
        &self,
        path: &Path,
        extra: &[(&str, String)],
    ) -> Result<(), BcqlError> {
        let err = |m: String| BcqlError::Checkpoint(format!("{}: {m}", path.display()));
        let mut meta: HashMap<String, String> = HashMap::new();
        for (k, v) in [
            ("format", POLICY_FORMAT.to_string()),
            ("obs_dim", self.obs_dim.to_string()),
            ("act_dim", self.act_dim.to_string()),
            ("latent_dim", (2 * self.act_dim).to_string()),
            ("max_action", self.actor().max_action.to_string()),
            ("phi", self.actor().phi.to_string()),
            ("latent_clip", LATENT_CLIP.to_string()),
            ("lambda", self.lambda().to_string()),
            ("reward_nets", self.critics().1.to_string()),
            ("cost_nets", self.critics().2.to_string()),
            ("latent_rule", latent_rule(self.latent)),
        ] {
            meta.insert(k.to_string(), v);
        }
        for (k, v) in extra {
            meta.insert((*k).to_string(), v.clone());
        }
        let owned: Vec<(String, Vec<usize>, Vec<u8>)> = self
            .policy_tensors()
            .into_iter()
            .map(|(k, t)| {
                let (shape, bytes) = f32_bytes(t);
                (k, shape, bytes)
            })
            .collect();
        let views = owned
            .iter()
            .map(|(k, shape, bytes)| {
                TensorView::new(Dtype::F32, shape.clone(), bytes)
                    .map(|v| (k.clone(), v))
                    .map_err(|e| err(format!("{k}: {e:?}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let bytes =
            safetensors::tensor::serialize(views.iter().map(|(k, v)| (k.as_str(), v)), &Some(meta))
                .map_err(|e| err(format!("{e:?}")))?;
        let name = path
            .file_name()
            .ok_or_else(|| err("is not a file path".into()))?;
        let tmp = path.with_file_name(format!(".{}.tmp", name.to_string_lossy()));
        std::fs::write(&tmp, &bytes).map_err(|e| err(e.to_string()))?;
        std::fs::rename(&tmp, path).map_err(|e| err(e.to_string()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::BcqlConfig;
    use crate::learner::Bcql;

    #[test]
    fn the_export_names_every_tensor_with_its_shape_and_the_sizes_in_its_metadata() {
        let mut c = BcqlConfig::quick();
        (c.actor_hidden, c.critic_hidden, c.vae_hidden) = (vec![8, 6], vec![8], 5);
        let agent = Bcql::new(c, 3, 2, 1.0, Device::Cpu).unwrap().agent();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("policy.safetensors");
        agent
            .export_safetensors(&path, &[("run_id", "run-x".into())])
            .unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let shape = |k: &str| st.tensor(k).unwrap().shape().to_vec();
        assert_eq!(shape("decoder.d1.weight"), [5, 3 + 4]);
        assert_eq!(shape("decoder.d3.weight"), [2, 5]);
        assert_eq!(shape("actor.pi.0.weight"), [8, 3 + 2]);
        assert_eq!(shape("actor.pi.2.weight"), [6, 8]);
        assert_eq!(shape("actor.pi.4.weight"), [2, 6]);
        assert_eq!(shape("critics.w.0"), [8, 3 + 2, 8]);
        assert_eq!(shape("critics.b.1"), [8, 1, 1]);
        assert_eq!(st.names().len(), 16);
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let meta = meta.metadata().clone().unwrap();
        assert_eq!(meta["format"], POLICY_FORMAT);
        assert_eq!(meta["obs_dim"], "3");
        assert_eq!(meta["latent_dim"], "4");
        assert_eq!(meta["run_id"], "run-x");
        assert_eq!(
            (meta["reward_nets"].as_str(), meta["cost_nets"].as_str()),
            ("4", "4")
        );
        // values are the agent's own
        let w = st.tensor("actor.pi.2.weight").unwrap();
        let got: Vec<f32> = bytemuck::pod_collect_to_vec(w.data());
        let (_, want) = f32_bytes(agent.policy_tensors()[8].1);
        assert_eq!(got, bytemuck::pod_collect_to_vec::<u8, f32>(&want));
    }
}
