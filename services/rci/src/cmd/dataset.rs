//! `rci dataset generate|inspect` (export and import are in `interop`).

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Subcommand};
use rci_core::{DatasetStats, StopLabeler, TrajectoryBatch};
use rci_data::{DatasetMeta, PolicyWeight};
use rci_envs::{EnvConfig, EnvKind};
use rci_ppo::PpoSource;
use rci_rollout::{Builtin, GenerateConfig, PolicyKind, PolicyMix, PolicySource, generate_with};

use crate::{progress, table};

#[derive(Debug, Subcommand)]
pub enum DatasetCmd {
    /// Roll out behaviour policies, label with stop feedback, write Parquet.
    Generate(GenerateArgs),
    /// Write a dataset in another project's format: DSRL/OSRL's HDF5 layout, or Minari.
    Export(crate::cmd::interop::ExportArgs),
    /// Read a DSRL-layout file (your own trajectories), stop-label each episode at its
    /// first `costs > 0` step, and write an RCI dataset.
    Import(crate::cmd::interop::ImportArgs),
    /// Print a dataset's metadata and statistics.
    Inspect {
        /// A dataset written by `rci dataset generate`.
        path: PathBuf,
    },
}

#[derive(Debug, Args)]
pub struct GenerateArgs {
    /// Simulator: highway or reach.
    #[arg(long)]
    pub env: EnvKind,
    /// Behaviour policy: random, scripted, or mixed (equal episodes of each).
    #[arg(long, default_value = "mixed")]
    pub policy: PolicyMix,
    /// Number of episodes.
    #[arg(long, default_value_t = 1000)]
    pub episodes: u64,
    /// Label noise: shift each stop index by a uniform integer in [-K, K] (paper: 15).
    #[arg(long, default_value_t = 0)]
    pub label_noise: u32,
    /// Run seed; every episode's randomness derives from it and the episode id.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A PPO checkpoint (`rci policy train`): `--policy ppo` uses it, and `mixed` becomes
    /// PPO + random as in the paper instead of scripted + random.
    #[arg(long)]
    pub ppo: Option<PathBuf>,
    /// Override parts of the env configuration with a JSON object, e.g.
    /// '{"hazard_radius": 0.05}' (see `EnvConfig`; unknown fields are an error).
    #[arg(long)]
    pub env_config: Option<String>,
    /// Output Parquet file.
    #[arg(long)]
    pub out: PathBuf,
}

/// The default configuration of `kind` with the fields of `overrides` replaced.
pub fn env_config(kind: EnvKind, overrides: Option<&str>) -> anyhow::Result<EnvConfig> {
    let base = EnvConfig::default_for(kind);
    let Some(text) = overrides else {
        return Ok(base);
    };
    let patch: serde_json::Value =
        serde_json::from_str(text).context("--env-config is not valid JSON")?;
    let serde_json::Value::Object(patch) = patch else {
        anyhow::bail!("--env-config must be a JSON object of config fields");
    };
    let mut value = serde_json::to_value(&base)?;
    let obj = value.as_object_mut().expect("configs serialize as objects");
    for (k, v) in patch {
        if k == "env" || !obj.contains_key(&k) {
            anyhow::bail!(
                "--env-config: `{k}` is not a field of the {kind} config (fields: {})",
                obj.keys()
                    .filter(|f| *f != "env")
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        obj.insert(k, v);
    }
    serde_json::from_value(value).context("--env-config has a field of the wrong type")
}

pub fn run(cmd: DatasetCmd) -> anyhow::Result<()> {
    match cmd {
        DatasetCmd::Generate(a) => {
            let labeler = StopLabeler::new(a.label_noise);
            let env = env_config(a.env, a.env_config.as_deref())?;
            let (mix, source) = policy_source(a.policy, a.ppo.as_deref(), a.env)?;
            generate_to(
                env,
                mix,
                a.episodes,
                labeler,
                a.seed,
                &a.out,
                source.as_ref(),
            )?;
            Ok(())
        }
        DatasetCmd::Export(a) => crate::cmd::interop::export(&a),
        DatasetCmd::Import(a) => crate::cmd::interop::import(&a),
        DatasetCmd::Inspect { path } => inspect(&path),
    }
}

/// Generate a labeled dataset with a progress bar, write it atomically, print its table.
pub fn generate_to(
    env: EnvConfig,
    mix: PolicyMix,
    episodes: u64,
    labeler: StopLabeler,
    seed: u64,
    out: &Path,
    source: &dyn PolicySource,
) -> anyhow::Result<(TrajectoryBatch, DatasetStats)> {
    let kind = env.kind();
    let span = tracing::info_span!("generate", env = %kind, episodes, seed);
    let _g = span.enter();
    let mut cfg = GenerateConfig::new(env, mix.clone(), episodes, seed);
    cfg.labeler = labeler;
    let pb = progress::bar(episodes, kind.name());
    let start = std::time::Instant::now();
    let batch = generate_with(&cfg, source, &|n| pb.inc(n)).context("generating episodes")?;
    pb.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    tracing::info!(
        steps = batch.len(),
        seconds = format!("{secs:.2}"),
        episodes_per_s = format!("{:.0}", episodes as f64 / secs),
        "generated"
    );
    let mut meta = DatasetMeta::new(
        kind.name(),
        serde_json::to_value(&cfg.env)?,
        labeler,
        seed,
        &batch,
    );
    meta.policy_mix = mix
        .shares()
        .into_iter()
        .map(|(policy, weight)| PolicyWeight { policy, weight })
        .collect();
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let report = rci_data::write_dataset(out, &batch, &meta)?;
    let stats = DatasetStats::of(&batch);
    println!(
        "\n{} dataset: {} ({} episodes, {} steps, {:.1} MB)",
        kind,
        out.display(),
        batch.num_episodes(),
        batch.len(),
        report.bytes as f64 / 1e6
    );
    println!("{}", table::stats_table(&stats));
    println!("{}", table::stop_histogram(&stats, 10));
    warn_if_degenerate(&stats);
    let png = out.with_extension("tstar.png");
    stop_index_chart(kind.name(), &batch)
        .write_png(&png)
        .with_context(|| format!("writing {}", png.display()))?;
    println!("t* per policy plotted in {}", png.display());
    Ok((batch, stats))
}

/// Built-in policies, plus PPO from a checkpoint (checked once here, so a wrong path or env
/// fails before any rollout). With a checkpoint the goal-seeker of a mix is PPO.
pub fn policy_source(
    mix: PolicyMix,
    ppo: Option<&Path>,
    env: EnvKind,
) -> anyhow::Result<(PolicyMix, Box<dyn PolicySource>)> {
    let Some(dir) = ppo else {
        return Ok((mix, Box::new(Builtin)));
    };
    let source = PpoSource::open(dir, env)
        .with_context(|| format!("loading the PPO checkpoint in {}", dir.display()))?;
    let mix = PolicyMix(
        mix.0
            .into_iter()
            .map(|(k, w)| {
                (
                    if k == PolicyKind::Scripted {
                        PolicyKind::Ppo
                    } else {
                        k
                    },
                    w,
                )
            })
            .collect(),
    );
    Ok((mix, Box::new(source)))
}

/// Where the labeler stopped episodes, per behaviour policy, as a bar chart.
fn stop_index_chart(env: &str, batch: &TrajectoryBatch) -> rci_report::canvas::Canvas {
    let max_len = batch
        .episodes
        .iter()
        .map(|e| e.raw_len as usize)
        .max()
        .unwrap_or(1);
    let mut series: Vec<(String, Vec<f64>)> = Vec::new();
    for e in &batch.episodes {
        let Some(t) = e.stop_index else { continue };
        let i = match series.iter().position(|(p, _)| *p == e.policy) {
            Some(i) => i,
            None => {
                series.push((e.policy.clone(), vec![0.0; max_len]));
                series.len() - 1
            }
        };
        series[i].1[t as usize] += 1.0;
    }
    series.sort_by(|a, b| a.0.cmp(&b.0));
    let x: Vec<String> = (0..max_len).map(|t| t.to_string()).collect();
    crate::bars(
        &format!("{env}: stop index t* of stopped episodes"),
        "t*",
        "episodes",
        &x,
        &series,
    )
}

fn warn_if_degenerate(s: &DatasetStats) {
    if s.all.stop_at_step0_share > 0.25 {
        tracing::warn!(
            share = s.all.stop_at_step0_share,
            "many episodes are unsafe at step 0: stop labels carry little information"
        );
    }
    if s.all.unsafe_share < 0.05 || s.all.unsafe_share > 0.95 {
        tracing::warn!(
            share = s.all.unsafe_share,
            "the unsafe share is extreme: the labels barely separate behaviours"
        );
    }
}

fn inspect(path: &Path) -> anyhow::Result<()> {
    let (batch, meta) = rci_data::read_dataset(path)?;
    println!("{}", path.display());
    println!(
        "  env {}  seed {}  episodes {}  steps {}  obs {}  act {}  label noise k={}",
        meta.env,
        meta.seed,
        meta.episodes,
        batch.len(),
        meta.obs_dim,
        meta.act_dim,
        meta.labeler.noise.k
    );
    let mix: Vec<String> = meta
        .policy_mix
        .iter()
        .map(|p| format!("{} {:.0}%", p.policy, 100.0 * p.weight))
        .collect();
    println!("  policy mix: {}", mix.join(", "));
    println!(
        "  written by {} ({})",
        meta.created_by,
        meta.versions
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let stats = DatasetStats::of(&batch);
    println!("{}", table::stats_table(&stats));
    println!("{}", table::stop_histogram(&stats, 10));
    Ok(())
}
