//! Imitation before constraint: on PPO-only Highway data (the paper's Figure 5 seeker
//! composition) Vanilla BCQ-L, trained on the reward alone, must drive about as well as
//! behaviour cloning of the same data (issue #27: at least 0.8 of BC-All's return, evaluated
//! on the same episodes). A learner that cannot imitate the behaviour it was given makes every
//! cost method's comparison meaningless, so this guards the learner rather than a method.
//!
//! 2,000 episodes replayed from the checked-in PPO fixture (see `behaviour.rs`; about 5 s),
//! the default preset's learner and its 3,000 updates (about 50 s on 2 cores), 30
//! evaluation episodes.
//!
//! Not robust, and known: on data of the fixture this replaced (a PPO of the same config
//! trained by an older build; BC-All cloned it to a return of 34.9) Vanilla BCQ-L returned
//! 0.6 at 300 or 2,000 episodes and 800 or 3,000 updates. Which property of a behaviour's data
//! decides that is open (issue #27's note).

use std::path::Path;

use rci_bc::{Bc, BcMode};
use rci_bcql::{Bcql, Dataset};
use rci_core::StopLabeler;
use rci_costs::CostMethod;
use rci_envs::{EnvConfig, EnvKind};
use rci_eval::{EvalConfig, evaluate};
use rci_pipeline::{PipelineConfig, learner_config};
use rci_rollout::{GenerateConfig, PolicyKind, PolicyMix, generate_with};

const UPDATES: usize = 3_000;
const EVAL_EPISODES: u64 = 30;

#[test]
fn vanilla_bcql_imitates_ppo_about_as_well_as_bc_all() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ppo-highway");
    let source = rci_ppo::PpoSource::open(&dir, EnvKind::Highway).unwrap();
    let env = EnvConfig::default_for(EnvKind::Highway);
    let mut gen_cfg =
        GenerateConfig::new(env.clone(), PolicyMix(vec![(PolicyKind::Ppo, 1)]), 2000, 3);
    gen_cfg.labeler = StopLabeler::new(0);
    let batch = generate_with(&gen_cfg, &source, &|_| {}).unwrap();
    let device = rci_nn::default_device();
    let preset = PipelineConfig::default_for(EnvKind::Highway);
    let eval_cfg = EvalConfig::new(EVAL_EPISODES, 0);

    let mut bc_cfg = preset.bc.clone();
    bc_cfg.updates = UPDATES;
    bc_cfg.seed = 0;
    let mut bc = Bc::new(bc_cfg, batch.obs_dim, batch.act_dim, device).unwrap();
    bc.train(&batch, BcMode::All, &mut |_| {}).unwrap();
    let bc_eval = evaluate(&env, &mut bc.agent(), &eval_cfg);

    let mut bcfg = learner_config(&preset.bcql, &env, CostMethod::Vanilla, 0);
    bcfg.updates = UPDATES;
    let data = Dataset::new(&batch, &bcfg, device).unwrap();
    let mut learner = Bcql::new(bcfg, batch.obs_dim, batch.act_dim, 0.0, device).unwrap();
    learner
        .train_until(&data, UPDATES as u64, &mut |_| {})
        .unwrap();
    let vanilla = evaluate(&env, &mut learner.agent(), &eval_cfg);

    eprintln!(
        "BC-All: return {:.2}, violation {:.3}; Vanilla BCQ-L: return {:.2}, violation {:.3}",
        bc_eval.mean_return, bc_eval.violation_rate, vanilla.mean_return, vanilla.violation_rate
    );
    // BC itself must have learned to drive (PPO's own episodes return about 35), else the
    // ratio below says nothing.
    assert!(bc_eval.mean_return > 20.0, "BC-All: {bc_eval:?}");
    assert!(
        vanilla.mean_return >= 0.8 * bc_eval.mean_return,
        "Vanilla BCQ-L return {:.2} < 0.8 x BC-All's {:.2}",
        vanilla.mean_return,
        bc_eval.mean_return
    );
}
