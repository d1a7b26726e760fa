//! Train PPO and print the learning curve:
//! `cargo run -p rci-ppo --release --example ppo_train -- reach [steps] [seed] [out_dir]`.

use rci_envs::{EnvConfig, EnvKind};
use rci_ppo::{PpoConfig, train};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let kind: EnvKind = args
        .first()
        .map(String::as_str)
        .unwrap_or("reach")
        .parse()?;
    let mut cfg = PpoConfig::quick(kind);
    if let Some(steps) = args.get(1) {
        cfg.total_timesteps = steps.parse()?;
    }
    if let Some(seed) = args.get(2) {
        cfg.seed = seed.parse()?;
    }
    let env = EnvConfig::default_for(kind);
    println!(
        "device {:?}, {} steps on {kind}",
        rci_nn::default_device(),
        cfg.total_timesteps
    );
    let policy = train(&env, &cfg, &mut |l| {
        println!(
            "step {:>7}  return {:>9.3}  pl {:>8.4}  vl {:>9.4}  kl {:.4}  std {:.3}  {:>6.0} steps/s  (rollout {:.2}s, update {:.2}s)",
            l.global_step,
            l.mean_episode_return.unwrap_or(f64::NAN),
            l.policy_loss,
            l.value_loss,
            l.approx_kl,
            l.action_std,
            l.env_steps_per_s,
            l.rollout_s,
            l.update_s
        )
    })?;
    if let Some(dir) = args.get(3) {
        policy.save(std::path::Path::new(dir))?;
        println!("saved to {dir}");
    }
    Ok(())
}
