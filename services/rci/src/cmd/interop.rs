//! `rci dataset export|import`: datasets in the formats of DSRL/OSRL and Minari
//! (rci-interop does the work; this is the command line around it).

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, ValueEnum};
use rci_core::{DatasetStats, StopLabeler};
use rci_data::DatasetMeta;
use rci_interop::{dsrl, minari};

use crate::table;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// DSRL's HDF5 layout, what OSRL trains from (one .h5 file).
    Dsrl,
    /// A Minari dataset directory (Arrow storage, Minari 0.5+).
    Minari,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// An RCI dataset (`rci dataset generate`, or `rci costs apply` for a method's dense
    /// costs: the export's costs are the dataset's cost column).
    pub dataset: PathBuf,
    #[arg(long, value_enum)]
    pub format: Format,
    /// The .h5 file (dsrl), or the dataset directory (minari), e.g.
    /// ~/.minari/datasets/rci/highway-mixed-v0. Refused if it exists.
    #[arg(long)]
    pub out: PathBuf,
    /// Minari dataset id `[namespace/]name-v<N>`; default rci/<env>-<file stem>-v0.
    #[arg(long)]
    pub dataset_id: Option<String>,
    /// Minari metadata: author (left out when empty).
    #[arg(long, default_value = "")]
    pub author: String,
    /// Minari metadata: author e-mail (left out when empty).
    #[arg(long, default_value = "")]
    pub author_email: String,
    /// Minari metadata: where the code that made the data lives (left out when empty).
    #[arg(long, default_value = "")]
    pub code_permalink: String,
}

#[derive(Debug, Args)]
pub struct ImportArgs {
    /// A file in the given format: DSRL's keys observations, next_observations, actions,
    /// rewards, costs, terminals, timeouts. `costs > 0` marks the unsafe steps.
    pub input: PathBuf,
    #[arg(long, value_enum, default_value = "dsrl")]
    pub format: Format,
    /// Output Parquet dataset (stop labels; `rci costs apply` redistributes them).
    #[arg(long)]
    pub out: PathBuf,
    /// Label noise: shift each stop index by a uniform integer in [-K, K].
    #[arg(long, default_value_t = 0)]
    pub label_noise: u32,
    /// Run seed (drives the label noise).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Behaviour-policy name the imported episodes get.
    #[arg(long, default_value = "user")]
    pub policy: String,
}

pub fn export(a: &ExportArgs) -> anyhow::Result<()> {
    let (batch, meta) = rci_data::read_dataset(&a.dataset)?;
    let provenance = serde_json::to_value(&meta)?;
    match a.format {
        Format::Dsrl => {
            let r = dsrl::export(&batch, &provenance.to_string(), &a.out)?;
            println!(
                "DSRL file {}: {} transitions, {} episodes, {:.1} MB (costs: {})",
                a.out.display(),
                r.transitions,
                r.episodes,
                r.bytes as f64 / 1e6,
                cost_source(&meta)
            );
        }
        Format::Minari => {
            let id = match &a.dataset_id {
                Some(id) => id.clone(),
                None => default_dataset_id(&meta.env, &a.dataset),
            };
            let opts = minari::MinariOptions {
                dataset_id: id.clone(),
                author: a.author.clone(),
                author_email: a.author_email.clone(),
                code_permalink: a.code_permalink.clone(),
                algorithm_name: format!("rci stop labels ({})", cost_source(&meta)),
                provenance,
            };
            let r = minari::export(&batch, &opts, &a.out)?;
            println!(
                "Minari dataset {id} in {}: {} episodes, {} steps, {:.1} MB",
                a.out.display(),
                r.episodes,
                r.steps,
                r.bytes as f64 / 1e6
            );
            if r.broken_chains > 0 {
                println!(
                    "  note: in {} episodes next_observations[t] != observations[t+1]; Minari keeps one chain",
                    r.broken_chains
                );
            }
            println!(
                "  open it with minari.MinariDataset(\"{}\") or, with MINARI_DATASETS_PATH set to the directory above {id}, minari.load_dataset(\"{id}\")",
                a.out.join("data").display()
            );
        }
    }
    Ok(())
}

pub fn import(a: &ImportArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.format == Format::Dsrl,
        "--format minari: import reads DSRL files only (Minari export is one-way)"
    );
    let labeler = StopLabeler::new(a.label_noise);
    let opts = dsrl::ImportOptions {
        labeler,
        seed: a.seed,
        policy: a.policy.clone(),
    };
    let batch = dsrl::import(&a.input, &opts)?;
    let mut meta = DatasetMeta::new(
        "user",
        serde_json::json!({ "obs_dim": batch.obs_dim, "act_dim": batch.act_dim }),
        labeler,
        a.seed,
        &batch,
    );
    meta.extra.insert("source".into(), "dsrl_import".into());
    meta.extra
        .insert("input".into(), a.input.display().to_string().into());
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let report = rci_data::write_dataset(&a.out, &batch, &meta)?;
    let stats = DatasetStats::of(&batch);
    println!(
        "imported {} into {}: {} episodes, {} steps kept, {:.1} MB",
        a.input.display(),
        a.out.display(),
        batch.num_episodes(),
        batch.len(),
        report.bytes as f64 / 1e6
    );
    println!("{}", table::stats_table(&stats));
    println!("{}", table::stop_histogram(&stats, 10));
    Ok(())
}

/// What the cost column holds: the stop label, or the method that replaced it.
fn cost_source(meta: &DatasetMeta) -> String {
    match meta.extra.get("cost_method").and_then(|m| m.as_str()) {
        Some(m) => format!("{m} costs"),
        None => "sparse stop labels".into(),
    }
}

fn default_dataset_id(env: &str, dataset: &Path) -> String {
    let clean = |s: &str| -> String {
        s.chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                    c
                } else {
                    '-'
                }
            })
            .collect()
    };
    let stem = dataset
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    format!("rci/{}-{}-v0", clean(env), clean(&stem))
}
