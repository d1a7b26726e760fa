//! Cross-check against the PyTorch re-implementation of OSRL's update in
//! `benchmarks/bcql_update.py`: writes initial weights, one minibatch with its latent noise,
//! and the losses and weights after two Faithful updates into DIR; then
//! `PYTHONPATH=/root/.cache/rci/torch-2.11.0 python3 benchmarks/bcql_update.py --crosscheck DIR`
//! replays the same updates in PyTorch and prints the differences.
//!
//! `cargo run -p rci-bcql --example osrl_crosscheck -- DIR`

use rci_bcql::*;
use tch::{Device, Kind, Tensor};
fn main() {
    let dir = std::path::PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "/tmp/bcql_crosscheck".into()),
    );
    tch::set_num_threads(1);
    let cfg = BcqlConfig {
        vae_hidden: 32,
        actor_hidden: vec![32, 32],
        critic_hidden: vec![32, 32],
        batch_size: 16,
        sample_action_num: 10,
        multiplier: Multiplier::osrl_pid(),
        implementation: Implementation::Faithful,
        // OSRL never masks the cost backup; the replay in benchmarks/bcql_update.py neither.
        cost_mask: rci_bcql::CostMask::Never,
        ..BcqlConfig::paper_highway()
    };
    let (s, a, b) = (5i64, 2i64, 16i64);
    let mut l = Bcql::new(cfg, 5, 2, 0.01, Device::Cpu).unwrap();
    l.save(&dir.join("init")).unwrap();
    tch::manual_seed(1);
    let o = (Kind::Float, Device::Cpu);
    let mb = Minibatch {
        obs: Tensor::randn([b, s], o),
        next_obs: Tensor::randn([b, s], o),
        act: Tensor::rand([b, a], o) * 2 - 1,
        rew: Tensor::rand([b], o),
        cost: Tensor::rand([b], o).gt(0.5).to_kind(Kind::Float),
        mask_r: Tensor::ones([b], o),
        mask_c: Tensor::ones([b], o),
    };
    let nz = Noise {
        vae_eps: Tensor::randn([b, 4], o),
        z_target: Tensor::randn([b * 10, 4], o).clamp(-0.5, 0.5),
        z_target_cost: Some(Tensor::randn([b * 10, 4], o).clamp(-0.5, 0.5)),
        z_actor: Tensor::randn([b, 4], o).clamp(-0.5, 0.5),
    };
    let mut all = vec![
        ("obs", mb.obs.copy()),
        ("next_obs", mb.next_obs.copy()),
        ("act", mb.act.copy()),
        ("rew", mb.rew.copy()),
        ("cost", mb.cost.copy()),
        ("vae_eps", nz.vae_eps.copy()),
        ("z_target", nz.z_target.copy()),
        ("z_target_cost", nz.z_target_cost.as_ref().unwrap().copy()),
        ("z_actor", nz.z_actor.copy()),
    ];
    let st = l.update_with(&mb, &nz);
    let st2 = l.update_with(&mb, &nz);
    for (k, t) in [
        ("loss_vae", &st.loss_vae),
        ("loss_critic", &st.loss_critic),
        ("loss_cost_critic", &st.loss_cost_critic),
        ("loss_actor", &st.loss_actor),
        ("lambda", &st.lambda),
        ("loss_actor2", &st2.loss_actor),
        ("lambda2", &st2.lambda),
        ("loss_critic2", &st2.loss_critic),
    ] {
        all.push((k, t.reshape([1])));
    }
    Tensor::write_safetensors(&all, dir.join("io.safetensors")).unwrap();
    l.save(&dir.join("after2")).unwrap();
    println!("wrote {}", dir.display());
}
