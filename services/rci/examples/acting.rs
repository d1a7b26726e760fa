//! How a BCQ-L policy acts decides whether it stays on Highway's road: Vanilla BCQ-L (no cost)
//! trained on a dataset, then evaluated under each acting rule, with a road survey.
//!
//! ```sh
//! rci dataset generate --env highway --policy mixed --episodes 2000 --seed 1 --out mixed.parquet
//! rci costs apply --dataset mixed.parquet --method vanilla --out mixed-vanilla.parquet
//! cargo run --release -p rci --example acting -- mixed-vanilla.parquet 3000 sampled,zero,best 2
//! ```
//!
//! Arguments: a costed dataset, updates, acting rules (`sampled`: OSRL's `act`; `zero`: z = 0;
//! `best`: Fujimoto's best of 10 by the critics), seeds. Each line: violation rate and return on
//! 100 episodes, then the share of steps and of episodes off the road over 30 more.

use anyhow::{Context, bail};
use rci_bcql::{Bcql, EvalLatent, learner::Dataset};
use rci_eval::{EvalConfig, evaluate};
use rci_pipeline::{PipelineConfig, RoadSurvey, StoredDataset, highway_rollout, learner_config};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    if a.len() != 4 {
        bail!("usage: acting DATASET UPDATES RULE[,RULE..] SEEDS");
    }
    let ds = StoredDataset::read(std::path::Path::new(&a[0]))?;
    let updates: usize = a[1].parse().context("UPDATES")?;
    let seeds: u64 = a[3].parse().context("SEEDS")?;
    let (kind, env) = ds.native()?;
    let rci_envs::EnvConfig::Highway(road) = env else {
        bail!("{} is not a Highway dataset", a[0]);
    };
    let device = rci_nn::default_device();
    for rule in a[2].split(',') {
        let latent = match rule {
            "sampled" => EvalLatent::Sampled,
            "zero" => EvalLatent::Zero,
            "best" => EvalLatent::BEST_OF_10,
            other => bail!("unknown acting rule {other:?}: sampled, zero or best"),
        };
        for seed in 0..seeds {
            let mut base = PipelineConfig::default_for(kind).bcql;
            base.updates = updates;
            base.eval_latent = latent;
            let cfg = learner_config(&base, env, ds.method, seed);
            let data = Dataset::new(&ds.batch, &cfg, device)?;
            let (s, act) = (ds.batch.obs_dim, ds.batch.act_dim);
            // a budget that never binds (Vanilla has no multiplier anyway)
            let mut l = Bcql::new(cfg, s, act, 1e9, device)?;
            l.train_until(&data, updates as u64, &mut |_| {})?;
            let r = evaluate(env, &mut l.agent(), &EvalConfig::new(100, 77 + seed));
            let agent = l.agent();
            let rolls: Vec<_> = (0..30)
                .map(|k| highway_rollout(&agent, road, 5_000 + k, (ds.method, None, 0.0, seed)))
                .collect();
            let survey = RoadSurvey::of(&rolls).context("no rollouts")?;
            println!(
                "{rule} seed {seed}: violation {:.1}%, return {:.2} ± {:.2}, crash {:.1}% | off road: {:.0}% of steps, {:.0}% of episodes",
                100.0 * r.violation_rate,
                r.mean_return,
                r.return_se,
                100.0 * r.crash_rate,
                100.0 * survey.offroad_step_share,
                100.0 * survey.offroad_episode_share,
            );
        }
    }
    Ok(())
}
