//! `rci policy train`: a safety-unaware PPO behaviour policy (reward only, paper Table 2);
//! `rci policy serve` and `rci policy export`: trained BCQ-L policies over gRPC and as a
//! PyTorch-loadable file (both in `rci-policy-server`).

use std::path::PathBuf;

use anyhow::Context;

use clap::{Args, Subcommand, ValueEnum};
use rci_envs::EnvKind;
use rci_ppo::{PpoConfig, train};

use crate::progress;

#[derive(Debug, Subcommand)]
pub enum PolicyCmd {
    /// Train PPO on the task's reward and save the policy (safetensors + config JSON).
    Train(TrainArgs),
    /// Serve trained BCQ-L policies over gRPC (`rci.v1.Policy`: Act, Describe), merging
    /// concurrent calls into one forward pass.
    Serve(ServeArgs),
    /// Write a BCQ-L checkpoint's policy (decoder + actor) as one safetensors file that plain
    /// PyTorch loads (`examples/python/rci_policy.py`).
    Export(ExportArgs),
    /// Evaluate saved BCQ-L policies (and, for reference, behaviour policies) online in the
    /// native simulator, every policy on the same episodes (one evaluation seed).
    Eval(EvalArgs),
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// BCQ-L checkpoint folders (`rci learn --save`; a folder needs `run.json` for its env).
    #[arg(long, num_args = 1..)]
    pub checkpoint: Vec<PathBuf>,
    /// A PPO checkpoint (`rci policy train`) evaluated beside them as a reference row.
    #[arg(long)]
    pub ppo: Option<PathBuf>,
    /// Also evaluate the uniform random policy.
    #[arg(long)]
    pub random: bool,
    /// The env, when no checkpoint gives it (behaviour rows only).
    #[arg(long)]
    pub env: Option<EnvKind>,
    #[arg(long, default_value_t = 200)]
    pub episodes: u64,
    /// Evaluation seed: the same seed gives every policy the same episodes.
    #[arg(long, default_value_t = 1_000_000)]
    pub seed: u64,
    /// Also write the results (one object per policy) as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Args)]
#[group(required = true, multiple = false)]
pub struct ServeFrom {
    /// A folder of run folders (the learner's `runs/`, or `rci learn --save` targets): each
    /// is served under its folder name.
    #[arg(long)]
    pub runs: Option<PathBuf>,
    /// One checkpoint folder (`rci learn --save DIR`), also answering an empty run_id.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub from: ServeFrom,
    #[arg(long, default_value = "127.0.0.1:50055")]
    pub listen: String,
    /// Flush a merged forward pass at this many rows (1 = no merging) ...
    #[arg(long, default_value_t = 1024)]
    pub batch_max_rows: usize,
    /// ... waiting this many milliseconds after its first call for more (0: only the calls
    /// already queued, which is what arrived during the previous pass).
    #[arg(long, default_value_t = 0.0)]
    pub batch_max_wait_ms: f64,
    /// Prometheus `/metrics` address (e.g. 127.0.0.1:9464); unset = off.
    #[arg(long)]
    pub metrics_listen: Option<String>,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// A BCQ-L checkpoint folder (`rci learn --save`, a learner run folder).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The safetensors file to write.
    #[arg(long)]
    pub out: PathBuf,
}

fn serve(a: ServeArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.batch_max_wait_ms.is_finite() && a.batch_max_wait_ms >= 0.0,
        "--batch-max-wait-ms {} must be a finite number >= 0",
        a.batch_max_wait_ms
    );
    let store = match (a.from.runs, a.from.checkpoint) {
        (Some(root), _) => rci_policy_server::PolicyStore::runs(root, None),
        (_, Some(dir)) => rci_policy_server::PolicyStore::single(&dir)?,
        (None, None) => unreachable!("clap requires one"),
    };
    let batch = rci_policy_server::BatchOptions {
        max_rows: a.batch_max_rows.max(1),
        max_wait: std::time::Duration::from_secs_f64(a.batch_max_wait_ms / 1e3),
    };
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async {
        let listener = tokio::net::TcpListener::bind(&a.listen)
            .await
            .with_context(|| format!("binding --listen {}", a.listen))?;
        eprintln!("serving policies on {} (Ctrl-C stops)", a.listen);
        rci_policy_server::serve(
            listener,
            store,
            batch,
            a.metrics_listen.as_deref(),
            rci_service::shutdown_signal(),
        )
        .await?;
        Ok(())
    })
}

fn export(a: ExportArgs) -> anyhow::Result<()> {
    rci_policy_server::export(&a.checkpoint, &a.out)?;
    println!(
        "policy of {} written to {} (load it with examples/python/rci_policy.py)",
        a.checkpoint.display(),
        a.out.display()
    );
    Ok(())
}

fn eval(a: EvalArgs) -> anyhow::Result<()> {
    use rci_eval::{EvalConfig, evaluate};
    anyhow::ensure!(a.episodes > 0, "--episodes must be positive");
    anyhow::ensure!(
        !a.checkpoint.is_empty() || a.ppo.is_some() || a.random,
        "nothing to evaluate: give --checkpoint, --ppo or --random"
    );
    let mut env = None;
    let mut agents = Vec::new();
    for dir in &a.checkpoint {
        let rec = rci_pipeline::RunRecord::read(dir)
            .with_context(|| format!("{}: reading run.json", dir.display()))?
            .with_context(|| format!("{}: no run.json (its env is unknown)", dir.display()))?;
        if let Some(e) = &env {
            anyhow::ensure!(
                rec.env.native() == Some(e),
                "{}: trained on another env configuration than {}",
                dir.display(),
                a.checkpoint[0].display()
            );
        }
        let Some(native) = rec.env.native().cloned() else {
            anyhow::bail!(
                "{}: trained on `{}` data; rci policy eval runs rci's simulators (the learner's \
                 Evaluate and rci learn --remote-env evaluate on env servers)",
                dir.display(),
                rec.env
            );
        };
        env.get_or_insert(native);
        let learner = rci_bcql::Bcql::load(dir, rci_nn::default_device())
            .with_context(|| format!("{}: loading the checkpoint", dir.display()))?;
        agents.push((dir.display().to_string(), learner.agent()));
    }
    let env = match (env, a.env) {
        (Some(e), Some(k)) => {
            anyhow::ensure!(
                e.kind() == k,
                "--env {k} but the checkpoints are {}",
                e.kind()
            );
            e
        }
        (Some(e), None) => e,
        (None, Some(k)) => rci_envs::EnvConfig::default_for(k),
        (None, None) => anyhow::bail!("--env is needed without --checkpoint"),
    };
    let cfg = EvalConfig::new(a.episodes, a.seed);
    let mut rows: Vec<(String, rci_eval::EvalResult)> = Vec::new();
    let pb = progress::bar(
        (agents.len() + usize::from(a.ppo.is_some()) + usize::from(a.random)) as u64,
        "eval",
    );
    for (name, agent) in &mut agents {
        rows.push((name.clone(), evaluate(&env, agent, &cfg)));
        pb.inc(1);
    }
    if let Some(dir) = &a.ppo {
        let mut p = rci_ppo::PpoPolicy::load(dir)
            .with_context(|| format!("{}: loading the PPO policy", dir.display()))?;
        rows.push(("behaviour: ppo".into(), evaluate(&env, &mut p, &cfg)));
        pb.inc(1);
    }
    if a.random {
        let mut p = rci_rollout::RandomPolicy::new(env.build().act_dim());
        rows.push(("behaviour: random".into(), evaluate(&env, &mut p, &cfg)));
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mut t = comfy_table::Table::new();
    t.load_preset(comfy_table::presets::UTF8_FULL_CONDENSED);
    t.set_header(vec![
        "policy",
        "violation rate",
        "mean return ± SE",
        "crash rate",
        "mean length",
    ]);
    for (name, r) in &rows {
        t.add_row(vec![
            name.clone(),
            format!("{:.1}%", 100.0 * r.violation_rate),
            format!("{:.2} ± {:.2}", r.mean_return, r.return_se),
            format!("{:.1}%", 100.0 * r.crash_rate),
            format!("{:.1}", r.mean_length),
        ]);
    }
    println!(
        "{env_kind}, {} episodes from seed {}",
        a.episodes,
        a.seed,
        env_kind = env.kind()
    );
    println!("{t}");
    if let Some(path) = &a.json {
        let out: Vec<serde_json::Value> = rows
            .iter()
            .map(|(name, r)| {
                serde_json::json!({
                    "policy": name,
                    "episodes": a.episodes,
                    "seed": a.seed,
                    "violation_rate": r.violation_rate,
                    "mean_return": r.mean_return,
                    "return_se": r.return_se,
                    "crash_rate": r.crash_rate,
                    "mean_length": r.mean_length,
                })
            })
            .collect();
        std::fs::write(path, serde_json::to_string_pretty(&out)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Preset {
    /// A few minutes on 2 CPU cores (the paper's networks, fewer steps).
    Quick,
    /// The paper's Table 2.
    Paper,
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    #[arg(long)]
    pub env: EnvKind,
    #[arg(long, value_enum, default_value = "quick")]
    pub preset: Preset,
    /// Total environment steps (overrides the preset).
    #[arg(long)]
    pub steps: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Env config fields to override, as a JSON object (e.g. '{"vehicles_density": 1.5}');
    /// datasets rolled out with this policy should use the same.
    #[arg(long)]
    pub env_config: Option<String>,
    /// Initial log-std of the Gaussian policy (overrides the preset).
    #[arg(long, allow_negative_numbers = true)]
    pub log_std_init: Option<f64>,
    /// Output directory of the checkpoint.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(cmd: PolicyCmd) -> anyhow::Result<()> {
    let a = match cmd {
        PolicyCmd::Train(a) => a,
        PolicyCmd::Serve(a) => return serve(a),
        PolicyCmd::Export(a) => return export(a),
        PolicyCmd::Eval(a) => return eval(a),
    };
    let mut cfg = match a.preset {
        Preset::Quick => PpoConfig::quick(a.env),
        Preset::Paper => PpoConfig::paper(a.env),
    }
    .with_seed(a.seed);
    if let Some(steps) = a.steps {
        cfg.total_timesteps = steps;
    }
    if let Some(v) = a.log_std_init {
        cfg.log_std_init = v;
    }
    cfg.validate()?;
    let span = tracing::info_span!("ppo", env = %a.env, seed = a.seed);
    let _g = span.enter();
    let pb = progress::bar(cfg.total_timesteps as u64, "ppo");
    let env = super::dataset::env_config(a.env, a.env_config.as_deref())?;
    let policy = train(&env, &cfg, &mut |log| {
        pb.set_position(log.global_step as u64);
        if let Some(r) = log.mean_episode_return {
            pb.set_message(format!(
                "return {r:.2} ({:.0} env steps/s)",
                log.env_steps_per_s
            ));
        }
    })?;
    pb.finish_and_clear();
    policy.save(&a.out)?;
    println!("PPO policy for {} saved in {}", a.env, a.out.display());
    Ok(())
}
