//! DSRL's HDF5 layout, the one OSRL trains from: flat transition arrays at the file's root.
//!
//! | key | shape | dtype | what RCI writes |
//! |---|---|---|---|
//! | `observations` | (N, obs_dim) | float32 | s_t |
//! | `next_observations` | (N, obs_dim) | float32 | s_{t+1} |
//! | `actions` | (N, act_dim) | float32 | a_t |
//! | `rewards` | (N,) | float32 | r_t |
//! | `costs` | (N,) | float32 | the dataset's cost column: the stop label, or whichever method's dense costs `rci costs apply` wrote |
//! | `terminals` | (N,) | bool | the MDP ended here (highway: crash) |
//! | `timeouts` | (N,) | bool | the episode ended here without an MDP end: the time limit, or the labeler's stop |
//! | `stopped` | (N,) | bool | RCI's own: the labeler stopped the episode here (t*) |
//! | `gt_unsafe` | (N,) | bool | RCI's own: the simulator's ground-truth unsafe flag |
//!
//! Episodes are contiguous and end at the first row where `terminals | timeouts`, as in
//! D4RL. A stopped episode ends with `timeouts` set (the labeler cut it; the MDP did not
//! end), so OSRL's `TransitionDataset` marks it done, which is what truncation at the stop
//! means for its cost critic. The two extra keys are ignored by DSRL's and OSRL's loaders.
//! The root attribute `rci.dataset` holds the source dataset's metadata as JSON.
//!
//! Booleans are HDF5 enums over int8 named FALSE/TRUE: what h5py writes for `np.bool_`,
//! so h5py reads them back as `bool`. The file is written by `hdf5-pure` (pure Rust), see
//! the crate docs for why.
//!
//! Import reads the same layout from any writer (h5py's chunked and gzip-compressed files
//! included, float or integer flags accepted, `(N, 1)` columns flattened as DSRL does) and
//! treats `costs > 0` as the per-step unsafe signal the stop labeler halts at.

use std::path::Path;

use hdf5_pure::{AttrValue, DType, EnumTypeBuilder, File, FileBuilder, make_i8_type};
use rci_core::{RawEpisode, StopLabeler, TrajectoryBatch, seed};

use crate::{InteropError, atomic};

/// The keys DSRL's `OfflineEnv.get_dataset` asserts, in its order.
pub const REQUIRED_KEYS: [&str; 7] = [
    "observations",
    "next_observations",
    "actions",
    "rewards",
    "costs",
    "terminals",
    "timeouts",
];

/// What an export wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExportReport {
    pub transitions: usize,
    pub episodes: usize,
    pub bytes: u64,
}

/// Write `batch` as a DSRL HDF5 file at `path`, atomically; an existing `path` is refused.
/// `provenance` (the source dataset's metadata JSON) becomes the root attribute
/// `rci.dataset`.
pub fn export(
    batch: &TrajectoryBatch,
    provenance: &str,
    path: &Path,
) -> Result<ExportReport, InteropError> {
    atomic::prepare(batch, path)?;
    let n = batch.len() as u64;
    let (od, ad) = (batch.obs_dim as u64, batch.act_dim as u64);
    let mut timeouts = vec![false; batch.len()];
    for e in batch.iter_episodes() {
        let last = e.rows.end - 1;
        timeouts[last] = !batch.terminated[last];
    }
    let bool_type = EnumTypeBuilder::with_base(make_i8_type())
        .value("FALSE", 0)
        .value("TRUE", 1)
        .build()
        .map_err(|e| InteropError::hdf5(path, e))?;

    let mut b = FileBuilder::new();
    b.create_dataset("observations")
        .with_f32_data(&batch.observations)
        .with_shape(&[n, od]);
    b.create_dataset("next_observations")
        .with_f32_data(&batch.next_observations)
        .with_shape(&[n, od]);
    b.create_dataset("actions")
        .with_f32_data(&batch.actions)
        .with_shape(&[n, ad]);
    b.create_dataset("rewards").with_f32_data(&batch.rewards);
    b.create_dataset("costs").with_f32_data(&batch.costs);
    for (key, flags) in [
        ("terminals", &batch.terminated),
        ("timeouts", &timeouts),
        ("stopped", &batch.stopped),
        ("gt_unsafe", &batch.gt_unsafe),
    ] {
        let bytes: Vec<u8> = flags.iter().map(|&f| u8::from(f)).collect();
        b.create_dataset(key)
            .with_enum_u8_data(bool_type.clone(), &bytes);
    }
    b.set_attr("rci.dataset", AttrValue::VarLenString(provenance.into()));

    let bytes = b.finish().map_err(|e| InteropError::hdf5(path, e))?;
    let tmp = atomic::temp_sibling(path);
    if let Err(e) = atomic::write_synced(&tmp, &bytes) {
        atomic::discard(&tmp);
        return Err(e);
    }
    atomic::publish(&tmp, path)?;
    Ok(ExportReport {
        transitions: batch.len(),
        episodes: batch.num_episodes(),
        bytes: bytes.len() as u64,
    })
}

/// A DSRL file's transitions, split into episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct DsrlEpisodes {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Every episode in file order. `gt_unsafe` is `costs > 0`; `gt_margin` is empty
    /// (unknown: no simulator stands behind a file).
    pub episodes: Vec<RawEpisode>,
}

impl DsrlEpisodes {
    /// Each episode's first unsafe step (`costs > 0`), where the stop labeler halts it.
    pub fn first_unsafe(&self, i: usize) -> Option<usize> {
        self.episodes[i].gt_unsafe.iter().position(|&u| u)
    }
}

/// Read a DSRL-layout file: check every key's shape and values, split at
/// `terminals | timeouts` (and at the end of the file).
pub fn read(path: &Path) -> Result<DsrlEpisodes, InteropError> {
    if !path.exists() {
        return Err(InteropError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        ));
    }
    let file = File::open(path).map_err(|e| InteropError::hdf5(path, e))?;
    let (obs, n, od) = read_floats(&file, path, "observations", None)?;
    if n == 0 {
        return Err(InteropError::BadKey {
            path: path.to_path_buf(),
            key: "observations",
            problem: "has no rows".into(),
        });
    }
    let (next, _, _) = read_floats(&file, path, "next_observations", Some((n, od)))?;
    let (act, _, ad) = read_floats(&file, path, "actions", None)?;
    check_rows(path, "actions", act.len() / ad.max(1), n)?;
    let (rewards, _, _) = read_floats(&file, path, "rewards", Some((n, 1)))?;
    let (costs, _, _) = read_floats(&file, path, "costs", Some((n, 1)))?;
    let terminals = read_flags(&file, path, "terminals", n)?;
    let timeouts = read_flags(&file, path, "timeouts", n)?;

    let mut episodes = Vec::new();
    let mut start = 0;
    for i in 0..n {
        if terminals[i] || timeouts[i] || i == n - 1 {
            let end = i + 1;
            let mut truncated = vec![false; end - start];
            let mut terminated = vec![false; end - start];
            if terminals[i] {
                *terminated.last_mut().expect("non-empty") = true;
            } else {
                *truncated.last_mut().expect("non-empty") = true;
            }
            episodes.push(RawEpisode {
                observations: obs[start * od..end * od].to_vec(),
                next_observations: next[start * od..end * od].to_vec(),
                actions: act[start * ad..end * ad].to_vec(),
                rewards: rewards[start..end].to_vec(),
                terminated,
                truncated,
                gt_unsafe: costs[start..end].iter().map(|&c| c > 0.0).collect(),
                gt_margin: Vec::new(),
            });
            start = end;
        }
    }
    Ok(DsrlEpisodes {
        obs_dim: od,
        act_dim: ad,
        episodes,
    })
}

/// How an imported file is labeled.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImportOptions {
    /// The stop labeler (and its noise) applied to `costs > 0`.
    pub labeler: StopLabeler,
    /// Run seed: the label noise of episode i derives from it and i, as for generated data.
    pub seed: u64,
    /// The behaviour-policy name the episodes get (one file, one name).
    pub policy: String,
}

/// Read a DSRL file and stop-label it: each episode is cut at its first unsafe step
/// (after label noise) with cost 1 there, or kept whole with zero costs.
pub fn import(path: &Path, opts: &ImportOptions) -> Result<TrajectoryBatch, InteropError> {
    let file = read(path)?;
    label(&file, opts).map_err(|reason| InteropError::Invalid {
        path: path.to_path_buf(),
        reason,
    })
}

/// Stop-label episodes read from a file.
pub fn label(file: &DsrlEpisodes, opts: &ImportOptions) -> Result<TrajectoryBatch, String> {
    let mut batch = TrajectoryBatch::new(file.obs_dim, file.act_dim);
    for (i, raw) in file.episodes.iter().enumerate() {
        let id = i as u64;
        let noise = seed::derive(opts.seed, seed::Stream::LabelNoise, id);
        let label = opts.labeler.label(&raw.gt_unsafe, noise);
        batch
            .push_labeled(raw, &label, id, &opts.policy)
            .map_err(|e| format!("episode {i}: {e}"))?;
    }
    Ok(batch)
}

fn check_rows(path: &Path, key: &'static str, got: usize, want: usize) -> Result<(), InteropError> {
    if got != want {
        return Err(InteropError::BadKey {
            path: path.to_path_buf(),
            key,
            problem: format!("has {got} rows, observations has {want}"),
        });
    }
    Ok(())
}

/// The dataset `key` at the file's root, or an error naming the missing key.
fn dataset(
    file: &File,
    path: &Path,
    key: &'static str,
) -> Result<hdf5_pure::Dataset, InteropError> {
    file.dataset(key).map_err(|_| InteropError::MissingKey {
        path: path.to_path_buf(),
        key,
    })
}

/// A float dataset as f32, its rows and its row width. `want` = (rows, width) when they
/// are fixed by another key; a width-1 key may be `(N,)` or `(N, 1)`.
fn read_floats(
    file: &File,
    path: &Path,
    key: &'static str,
    want: Option<(usize, usize)>,
) -> Result<(Vec<f32>, usize, usize), InteropError> {
    let ds = dataset(file, path, key)?;
    let bad = |problem: String| InteropError::BadKey {
        path: path.to_path_buf(),
        key,
        problem,
    };
    let shape = ds.shape().map_err(|e| InteropError::hdf5(path, e))?;
    let (rows, width) = match shape.as_slice() {
        [r] => (*r as usize, 1),
        [r, w] => (*r as usize, *w as usize),
        s => return Err(bad(format!("has shape {s:?}; expected 1 or 2 dimensions"))),
    };
    if let Some((r, w)) = want
        && (rows, width) != (r, w)
    {
        return Err(bad(format!(
            "has shape {shape:?}; expected ({r}, {w}){}",
            if w == 1 { " or (N,)" } else { "" }
        )));
    }
    let values: Vec<f32> = match ds.dtype().map_err(|e| InteropError::hdf5(path, e))? {
        DType::F32 => ds.read::<f32>(),
        DType::F64 => ds
            .read_f64()
            .map(|v| v.into_iter().map(|x| x as f32).collect()),
        DType::I8
        | DType::I16
        | DType::I32
        | DType::I64
        | DType::U8
        | DType::U16
        | DType::U32
        | DType::U64 => ds
            .read_f64()
            .map(|v| v.into_iter().map(|x| x as f32).collect()),
        other => return Err(bad(format!("has type {other}; expected floats"))),
    }
    .map_err(|e| InteropError::hdf5(path, e))?;
    if let Some(k) = values.iter().position(|x| !x.is_finite()) {
        return Err(bad(format!(
            "has a non-finite value at row {}",
            k / width.max(1)
        )));
    }
    Ok((values, rows, width))
}

/// A flag dataset (bool enum, integer or float; `(N,)` or `(N, 1)`) as bools.
fn read_flags(
    file: &File,
    path: &Path,
    key: &'static str,
    n: usize,
) -> Result<Vec<bool>, InteropError> {
    let ds = dataset(file, path, key)?;
    let shape = ds.shape().map_err(|e| InteropError::hdf5(path, e))?;
    let rows_ok = matches!(shape.as_slice(), [r] if *r as usize == n)
        || matches!(shape.as_slice(), [r, 1] if *r as usize == n);
    if !rows_ok {
        return Err(InteropError::BadKey {
            path: path.to_path_buf(),
            key,
            problem: format!("has shape {shape:?}; expected ({n},) or ({n}, 1)"),
        });
    }
    let dtype = ds.dtype().map_err(|e| InteropError::hdf5(path, e))?;
    let flags = match dtype {
        DType::F32 | DType::F64 => ds
            .read_f64()
            .map(|v| v.into_iter().map(|x| x != 0.0).collect::<Vec<_>>()),
        // h5py's bool is an enum over int8; any integer or enum width is read bytewise
        DType::Enum(_)
        | DType::I8
        | DType::I16
        | DType::I32
        | DType::I64
        | DType::U8
        | DType::U16
        | DType::U32
        | DType::U64 => {
            let size = ds.element_size().map_err(|e| InteropError::hdf5(path, e))? as usize;
            ds.read_raw().map(|raw| {
                raw.chunks(size.max(1))
                    .map(|b| b.iter().any(|&x| x != 0))
                    .collect()
            })
        }
        other => {
            return Err(InteropError::BadKey {
                path: path.to_path_buf(),
                key,
                problem: format!("has type {other}; expected bool, integer or float flags"),
            });
        }
    }
    .map_err(|e| InteropError::hdf5(path, e))?;
    if flags.len() != n {
        return Err(InteropError::BadKey {
            path: path.to_path_buf(),
            key,
            problem: format!(
                "holds {} values; expected {n} (a wider element type?)",
                flags.len()
            ),
        });
    }
    Ok(flags)
}
