//! Minari export, in Minari's Arrow storage (`data_format = "arrow"`, Minari 0.5+).
//!
//! A Minari dataset is a directory `<root>/<namespace>/<name>-v<N>/data/` holding
//! `metadata.json` and one directory per episode, `<i>/part-0.arrow` (an Arrow IPC file)
//! plus `<i>/metadata.json`. With `MINARI_DATASETS_PATH=<root>`,
//! `minari.load_dataset("<namespace>/<name>-v<N>")` opens it; `MinariDataset(<dir>/data)`
//! opens it from anywhere.
//!
//! Minari stores an episode of T steps as T + 1 rows: row t holds s_t, and the last row
//! the final s_T with a zero action, reward and flags (Minari drops them on read). RCI's
//! columns go there as:
//!
//! | Minari | RCI |
//! |---|---|
//! | `observations` | s_0 .. s_{T-1}, then `next_observations` of the last step |
//! | `actions`, `rewards`, `terminations` | a_t, r_t, `terminated` |
//! | `truncations` | true at the last step unless the MDP ended there: the time limit, or the labeler's stop |
//! | `infos.cost` | the dataset's cost column (stop label or a method's dense costs) |
//! | `infos.stopped` | the labeler stopped the episode here |
//! | `infos.gt_unsafe` | the simulator's ground-truth unsafe flag |
//!
//! The `infos` struct follows Gymnasium's convention: row 0 is the info `reset` returned
//! (zero cost, no stop), row t + 1 the info `step(a_t)` returned. So step t's cost is
//! `episode.infos["cost"][t + 1]`, where safety-gymnasium puts its per-step cost.
//! Per-episode facts (RCI episode id, behaviour policy, stop index, raw length, stop label)
//! are in each episode's `metadata.json`; the source dataset's metadata is the top
//! `metadata.json`'s `rci_dataset` key. There is no `env_spec`: RCI's simulators are not
//! registered Gymnasium environments, so `recover_environment` is not available.

use std::fs;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, RecordBatch,
    StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use rci_core::TrajectoryBatch;

use crate::{InteropError, atomic};

/// The dataset format version written into `minari_version`: the first Minari release with
/// Arrow storage. Readers accept every later 0.5 release.
pub const MINARI_FORMAT_VERSION: &str = "0.5.0";

/// What the export is called and who made it (empty strings are left out).
#[derive(Debug, Clone, PartialEq)]
pub struct MinariOptions {
    /// `[namespace/]name-v<N>`, as Minari parses dataset ids.
    pub dataset_id: String,
    pub author: String,
    pub author_email: String,
    pub code_permalink: String,
    pub algorithm_name: String,
    /// The source dataset's metadata, kept under `rci_dataset`.
    pub provenance: serde_json::Value,
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MinariReport {
    pub episodes: usize,
    pub steps: usize,
    pub bytes: u64,
    /// Episodes whose `next_observations[t]` differs from `observations[t + 1]`: Minari
    /// keeps one observation chain, so for these only the chain survives.
    pub broken_chains: usize,
}

/// Check a Minari dataset id: `[namespace/]name-v<N>`, names of `[A-Za-z0-9_-]`.
pub fn check_dataset_id(id: &str) -> Result<(), String> {
    let ok_part = |s: &str| {
        !s.is_empty()
            && s.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    };
    let name = match id.split_once('/') {
        Some((ns, name)) if ok_part(ns) => name,
        Some(_) => return Err(format!("dataset id `{id}`: bad namespace")),
        None => id,
    };
    let Some((base, version)) = name.rsplit_once("-v") else {
        return Err(format!(
            "dataset id `{id}` has no version: use `[namespace/]name-v<N>`, e.g. rci/highway-mixed-v0"
        ));
    };
    if !ok_part(base) || version.is_empty() || !version.chars().all(|c| c.is_ascii_digit()) {
        return Err(format!(
            "dataset id `{id}` is not `[namespace/]name-v<N>` with names of [A-Za-z0-9_-]"
        ));
    }
    Ok(())
}

/// Write `batch` as the Minari dataset directory `dir` (its `data/` inside), atomically: it
/// is built in a hidden sibling and renamed into place; an existing `dir` is refused.
pub fn export(
    batch: &TrajectoryBatch,
    opts: &MinariOptions,
    dir: &Path,
) -> Result<MinariReport, InteropError> {
    check_dataset_id(&opts.dataset_id).map_err(|reason| InteropError::Invalid {
        path: dir.to_path_buf(),
        reason,
    })?;
    atomic::prepare(batch, dir)?;
    let tmp = atomic::temp_sibling(dir);
    match write_tree(batch, opts, &tmp) {
        Ok(report) => {
            atomic::publish(&tmp, dir)?;
            Ok(report)
        }
        Err(e) => {
            atomic::discard(&tmp);
            Err(e)
        }
    }
}

fn write_tree(
    batch: &TrajectoryBatch,
    opts: &MinariOptions,
    root: &Path,
) -> Result<MinariReport, InteropError> {
    let data = root.join("data");
    fs::create_dir_all(&data).map_err(|e| InteropError::io(&data, e))?;
    let (od, ad) = (batch.obs_dim, batch.act_dim);
    let schema = Arc::new(episode_schema(od, ad));
    let mut bytes = 0u64;
    let mut broken_chains = 0;
    for (i, e) in batch.iter_episodes().enumerate() {
        let rows = e.rows.clone();
        let t = rows.len();
        let last = rows.end - 1;
        if (rows.start..last).any(|r| {
            batch.next_observations[r * od..(r + 1) * od]
                != batch.observations[(r + 1) * od..(r + 2) * od]
        }) {
            broken_chains += 1;
        }
        let mut obs = batch.observations[rows.start * od..rows.end * od].to_vec();
        obs.extend_from_slice(&batch.next_observations[last * od..(last + 1) * od]);
        let mut act = batch.actions[rows.start * ad..rows.end * ad].to_vec();
        act.extend(std::iter::repeat_n(0.0, ad));
        let mut rewards: Vec<f64> = batch.rewards[rows.clone()]
            .iter()
            .map(|&r| f64::from(r))
            .collect();
        rewards.push(0.0);
        let mut terminations = batch.terminated[rows.clone()].to_vec();
        terminations.push(false);
        let mut truncations = vec![false; t + 1];
        truncations[t - 1] = !batch.terminated[last];
        // infos: row 0 is reset's, row t + 1 is step t's
        let shifted = |col: &[bool]| {
            let mut v = vec![false];
            v.extend_from_slice(&col[rows.clone()]);
            v
        };
        let mut cost = vec![0.0f32];
        cost.extend_from_slice(&batch.costs[rows.clone()]);

        let infos = StructArray::new(
            info_fields(),
            vec![
                Arc::new(Float32Array::from(cost)) as ArrayRef,
                Arc::new(BooleanArray::from(shifted(&batch.stopped))),
                Arc::new(BooleanArray::from(shifted(&batch.gt_unsafe))),
            ],
            None,
        );
        let columns: Vec<ArrayRef> = vec![
            Arc::new(fixed_list(obs, od)),
            Arc::new(fixed_list(act, ad)),
            Arc::new(Float64Array::from(rewards)),
            Arc::new(BooleanArray::from(terminations)),
            Arc::new(BooleanArray::from(truncations)),
            Arc::new(infos),
        ];
        let ep_dir = data.join(i.to_string());
        fs::create_dir_all(&ep_dir).map_err(|e| InteropError::io(&ep_dir, e))?;
        let file_path = ep_dir.join("part-0.arrow");
        let record = RecordBatch::try_new(schema.clone(), columns)
            .map_err(|e| InteropError::arrow(&file_path, e))?;
        let mut buf = Vec::new();
        {
            let mut w = arrow_ipc::writer::FileWriter::try_new(&mut buf, &schema)
                .map_err(|e| InteropError::arrow(&file_path, e))?;
            w.write(&record)
                .map_err(|e| InteropError::arrow(&file_path, e))?;
            w.finish().map_err(|e| InteropError::arrow(&file_path, e))?;
        }
        atomic::write_synced(&file_path, &buf)?;
        let m = e.meta;
        let ep_meta = serde_json::json!({
            "id": i,
            "total_steps": t,
            "rci_episode_id": m.episode_id,
            "policy": m.policy,
            "raw_len": m.raw_len,
            "stop_index": m.stop_index,
            "episode_label": m.label(),
        });
        let p = ep_dir.join("metadata.json");
        let text = serde_json::to_vec(&ep_meta).expect("JSON of plain values");
        atomic::write_synced(&p, &text)?;
        bytes += (buf.len() + text.len()) as u64;
    }

    let mut top = serde_json::Map::new();
    top.insert("total_episodes".into(), batch.num_episodes().into());
    top.insert("total_steps".into(), batch.len().into());
    top.insert("data_format".into(), "arrow".into());
    top.insert("jpeg_encoding".into(), false.into());
    top.insert("observation_space".into(), box_space(od, None).into());
    top.insert(
        "action_space".into(),
        box_space(ad, Some((-1.0, 1.0))).into(),
    );
    top.insert("dataset_id".into(), opts.dataset_id.clone().into());
    // Minari's optional provenance keys; an empty one is left out
    if !opts.code_permalink.is_empty() {
        top.insert("code_permalink".into(), opts.code_permalink.clone().into());
    }
    if !opts.author.is_empty() {
        top.insert("author".into(), serde_json::json!([opts.author]));
    }
    if !opts.author_email.is_empty() {
        top.insert(
            "author_email".into(),
            serde_json::json!([opts.author_email]),
        );
    }
    if !opts.algorithm_name.is_empty() {
        top.insert("algorithm_name".into(), opts.algorithm_name.clone().into());
    }
    top.insert("minari_version".into(), MINARI_FORMAT_VERSION.into());
    // MB to one decimal, as Minari reports it
    top.insert(
        "dataset_size".into(),
        ((bytes as f64 / 1e5).round() / 10.0).into(),
    );
    top.insert("rci_dataset".into(), opts.provenance.clone());
    let p = data.join("metadata.json");
    let text = serde_json::to_vec(&serde_json::Value::Object(top)).expect("JSON of plain values");
    atomic::write_synced(&p, &text)?;
    bytes += text.len() as u64;
    Ok(MinariReport {
        episodes: batch.num_episodes(),
        steps: batch.len(),
        bytes,
        broken_chains,
    })
}

/// The list item field pyarrow gives a `FixedSizeList` (what Minari's own files have).
fn item() -> Arc<Field> {
    Arc::new(Field::new("item", DataType::Float32, true))
}

fn fixed_list(values: Vec<f32>, width: usize) -> FixedSizeListArray {
    FixedSizeListArray::new(
        item(),
        width as i32,
        Arc::new(Float32Array::from(values)),
        None,
    )
}

fn info_fields() -> Fields {
    Fields::from(vec![
        Field::new("cost", DataType::Float32, true),
        Field::new("stopped", DataType::Boolean, true),
        Field::new("gt_unsafe", DataType::Boolean, true),
    ])
}

fn episode_schema(od: usize, ad: usize) -> Schema {
    Schema::new(vec![
        Field::new(
            "observations",
            DataType::FixedSizeList(item(), od as i32),
            true,
        ),
        Field::new("actions", DataType::FixedSizeList(item(), ad as i32), true),
        Field::new("rewards", DataType::Float64, true),
        Field::new("terminations", DataType::Boolean, true),
        Field::new("truncations", DataType::Boolean, true),
        Field::new("infos", DataType::Struct(info_fields()), true),
    ])
}

/// Minari's serialization of a float32 `Box` (a JSON string inside the JSON), unbounded
/// when `bounds` is `None`. Python's JSON spells infinities `Infinity`, which serde_json
/// cannot, hence the hand-written text.
fn box_space(dim: usize, bounds: Option<(f32, f32)>) -> String {
    let list = |v: &str| vec![v; dim].join(", ");
    let (low, high) = match bounds {
        None => (list("-Infinity"), list("Infinity")),
        Some((lo, hi)) => (list(&format!("{lo:?}")), list(&format!("{hi:?}"))),
    };
    format!(
        "{{\"type\": \"Box\", \"dtype\": \"float32\", \"shape\": [{dim}], \"low\": [{low}], \"high\": [{high}]}}"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dataset_ids() {
        for ok in ["rci/highway-mixed-v0", "x-v12", "a_b/c-d-v3"] {
            assert!(check_dataset_id(ok).is_ok(), "{ok}");
        }
        for bad in [
            "",
            "rci/",
            "highway",
            "rci/highway-v",
            "rci/high way-v0",
            "a/b/c-v0",
            "/x-v0",
        ] {
            assert!(check_dataset_id(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn box_space_is_minaris_text() {
        assert_eq!(
            box_space(2, Some((-1.0, 1.0))),
            "{\"type\": \"Box\", \"dtype\": \"float32\", \"shape\": [2], \"low\": [-1.0, -1.0], \"high\": [1.0, 1.0]}"
        );
        assert!(box_space(3, None).contains("\"low\": [-Infinity, -Infinity, -Infinity]"));
    }
}
