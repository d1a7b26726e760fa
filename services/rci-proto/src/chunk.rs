//! [`TrajectoryBatch`] <-> [`TrajectoryChunk`]: whole episodes per chunk, bounded in rows and
//! bytes, so no message grows with the dataset.

use rci_core::columns::{Check, ColumnMut};
use rci_core::{BatchError, ColumnRef, ColumnSpec, EpisodeMeta, STEP_COLUMNS, TrajectoryBatch};

use crate::FieldError;
use crate::v1;

/// Rows a sender packs into one chunk at most (unless one episode alone is longer).
pub const MAX_CHUNK_ROWS: usize = 4096;
/// Payload bytes a sender packs into one chunk at most (unless one episode alone is larger).
pub const MAX_CHUNK_BYTES: usize = 1024 * 1024;

/// A chunk or a chunk sequence that does not describe a valid batch. `field` names the
/// offending message field, for INVALID_ARGUMENT statuses.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ChunkError {
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error("invalid batch: {0}")]
    Batch(#[from] BatchError),
}

/// Payload bytes of one row of a batch with these dimensions (the chunk's columns).
pub fn row_bytes(obs_dim: usize, act_dim: usize) -> usize {
    chunk_specs()
        .map(|s| s.width.of(obs_dim, act_dim) * s.ty.size())
        .sum()
}

/// The per-row fields of a chunk, named as [`STEP_COLUMNS`] names them: every column but
/// `step`, which travels as `episode_lengths`. The one hand-written list of this format;
/// `chunk_fields_follow_the_column_table` checks it against the table.
fn chunk_columns(c: &v1::TrajectoryChunk) -> [(&'static str, ColumnRef<'_>); 10] {
    [
        ("observations", ColumnRef::F32(&c.observations)),
        ("next_observations", ColumnRef::F32(&c.next_observations)),
        ("actions", ColumnRef::F32(&c.actions)),
        ("rewards", ColumnRef::F32(&c.rewards)),
        ("costs", ColumnRef::F32(&c.costs)),
        ("terminated", ColumnRef::Bool(&c.terminated)),
        ("truncated", ColumnRef::Bool(&c.truncated)),
        ("stopped", ColumnRef::Bool(&c.stopped)),
        ("gt_unsafe", ColumnRef::Bool(&c.gt_unsafe)),
        ("gt_margin", ColumnRef::F32(&c.gt_margin)),
    ]
}

fn chunk_columns_mut(c: &mut v1::TrajectoryChunk) -> [(&'static str, ColumnMut<'_>); 10] {
    [
        ("observations", ColumnMut::F32(&mut c.observations)),
        (
            "next_observations",
            ColumnMut::F32(&mut c.next_observations),
        ),
        ("actions", ColumnMut::F32(&mut c.actions)),
        ("rewards", ColumnMut::F32(&mut c.rewards)),
        ("costs", ColumnMut::F32(&mut c.costs)),
        ("terminated", ColumnMut::Bool(&mut c.terminated)),
        ("truncated", ColumnMut::Bool(&mut c.truncated)),
        ("stopped", ColumnMut::Bool(&mut c.stopped)),
        ("gt_unsafe", ColumnMut::Bool(&mut c.gt_unsafe)),
        ("gt_margin", ColumnMut::F32(&mut c.gt_margin)),
    ]
}

/// The table's specs of the chunk's columns (all but `step`).
fn chunk_specs() -> impl Iterator<Item = &'static ColumnSpec> {
    STEP_COLUMNS.iter().filter(|s| s.name != "step")
}

fn spec(name: &str) -> &'static ColumnSpec {
    STEP_COLUMNS
        .iter()
        .find(|s| s.name == name)
        .expect("chunk columns are table columns (tested)")
}

/// Write chunks length-delimited to `path` through a temp file, fsynced and renamed: the
/// file is complete or absent. The bytes written. The format of every on-disk spool.
pub fn write_chunk_file(
    path: &std::path::Path,
    chunks: &[v1::TrajectoryChunk],
) -> std::io::Result<u64> {
    use prost::Message;
    use std::io::Write;
    let dir = path.parent().unwrap_or(std::path::Path::new("."));
    std::fs::create_dir_all(dir)?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        path.file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("chunks"),
        std::process::id()
    ));
    let mut buf = Vec::new();
    for c in chunks {
        c.encode_length_delimited(&mut buf)
            .expect("a Vec grows as needed");
    }
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(&buf)?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)?;
    Ok(buf.len() as u64)
}

/// Read back a [`write_chunk_file`] file.
pub fn read_chunk_file(path: &std::path::Path) -> std::io::Result<Vec<v1::TrajectoryChunk>> {
    use prost::Message;
    let data = std::fs::read(path)?;
    let mut rest = &data[..];
    let mut out = Vec::new();
    while !rest.is_empty() {
        let c = v1::TrajectoryChunk::decode_length_delimited(&mut rest)
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))?;
        out.push(c);
    }
    Ok(out)
}

/// What a chunk's encoding adds to its column bytes, over-estimated: field tags and lengths,
/// each episode's metadata and length, and the response message around the chunk.
const CHUNK_FRAMING_BYTES: usize = 64 * 1024;

/// The most steps one episode may have at these widths: a chunk holds whole episodes, so the
/// longest episode must fit one gRPC message ([`crate::MAX_MESSAGE_BYTES`]) by itself,
/// `next_observations` and costs included. Where a trajectory enters (a client's labeling
/// request) longer ones are refused by field, instead of failing mid-answer.
pub fn max_episode_steps(obs_dim: usize, act_dim: usize) -> usize {
    (crate::MAX_MESSAGE_BYTES - CHUNK_FRAMING_BYTES) / row_bytes(obs_dim, act_dim)
}

/// Split `batch` into chunks of whole episodes, each within [`MAX_CHUNK_ROWS`] and
/// [`MAX_CHUNK_BYTES`] (an episode larger than that alone travels alone). An empty batch
/// gives no chunk.
pub fn batch_to_chunks(batch: &TrajectoryBatch) -> Vec<v1::TrajectoryChunk> {
    let max_rows = MAX_CHUNK_ROWS.min(MAX_CHUNK_BYTES / row_bytes(batch.obs_dim, batch.act_dim));
    let mut chunks = Vec::new();
    let mut first = 0;
    while first < batch.num_episodes() {
        let mut last = first + 1;
        while last < batch.num_episodes()
            && batch.episode_starts[last + 1] - batch.episode_starts[first] <= max_rows.max(1)
        {
            last += 1;
        }
        chunks.push(chunk_of(batch, first..last));
        first = last;
    }
    chunks
}

fn chunk_of(b: &TrajectoryBatch, eps: std::ops::Range<usize>) -> v1::TrajectoryChunk {
    let rows = b.episode_starts[eps.start]..b.episode_starts[eps.end];
    let (s, a) = (b.obs_dim, b.act_dim);
    let mut chunk = v1::TrajectoryChunk {
        obs_dim: s as u32,
        act_dim: a as u32,
        episodes: b.episodes[eps.clone()].iter().map(meta_to_wire).collect(),
        episode_lengths: eps
            .map(|i| (b.episode_starts[i + 1] - b.episode_starts[i]) as u32)
            .collect(),
        ..Default::default()
    };
    let columns = b.columns();
    for (name, mut dst) in chunk_columns_mut(&mut chunk) {
        let (spec, src) = columns
            .iter()
            .find(|(spec, _)| spec.name == name)
            .expect("chunk columns are table columns (tested)");
        let w = spec.width.of(s, a);
        dst.extend_from(src.slice(rows.start * w..rows.end * w))
            .expect("same element type (tested)");
    }
    chunk
}

pub fn meta_to_wire(m: &EpisodeMeta) -> v1::EpisodeMeta {
    v1::EpisodeMeta {
        episode_id: m.episode_id,
        policy: m.policy.clone(),
        raw_len: m.raw_len,
        true_first_unsafe: m.true_first_unsafe,
        stop_index: m.stop_index,
    }
}

pub fn meta_from_wire(m: &v1::EpisodeMeta) -> EpisodeMeta {
    EpisodeMeta {
        episode_id: m.episode_id,
        policy: m.policy.clone(),
        raw_len: m.raw_len,
        true_first_unsafe: m.true_first_unsafe,
        stop_index: m.stop_index,
    }
}

/// Builds a batch from a stream of chunks, checking each chunk's shape as it arrives.
#[derive(Debug, Default)]
pub struct Assembler {
    batch: Option<TrajectoryBatch>,
    chunks: usize,
}

impl Assembler {
    pub fn new() -> Self {
        Self::default()
    }

    /// Append one chunk (dimensions must match the first chunk's).
    pub fn push(&mut self, c: v1::TrajectoryChunk) -> Result<(), ChunkError> {
        let k = self.chunks;
        let f = |name: &str| format!("chunk[{k}].{name}");
        if c.obs_dim == 0 {
            return Err(ChunkError::from(FieldError::new(
                f("obs_dim"),
                "must be positive",
            )));
        }
        if c.act_dim == 0 {
            return Err(ChunkError::from(FieldError::new(
                f("act_dim"),
                "must be positive",
            )));
        }
        let (s, a) = (c.obs_dim as usize, c.act_dim as usize);
        let batch = self.batch.get_or_insert_with(|| TrajectoryBatch::new(s, a));
        if (batch.obs_dim, batch.act_dim) != (s, a) {
            return Err(ChunkError::from(FieldError::new(
                f("obs_dim"),
                format!(
                    "dims {s}/{a} differ from the first chunk's {}/{}",
                    batch.obs_dim, batch.act_dim
                ),
            )));
        }
        if c.episodes.is_empty() {
            return Err(ChunkError::from(FieldError::new(f("episodes"), "is empty")));
        }
        if c.episode_lengths.len() != c.episodes.len() {
            return Err(ChunkError::from(FieldError::new(
                f("episode_lengths"),
                format!(
                    "has {} entries for {} episodes",
                    c.episode_lengths.len(),
                    c.episodes.len()
                ),
            )));
        }
        if let Some(i) = c.episode_lengths.iter().position(|&l| l == 0) {
            return Err(ChunkError::from(FieldError::new(
                f(&format!("episode_lengths[{i}]")),
                "is zero",
            )));
        }
        // declared sizes are checked against the data before anything is allocated from them
        let n: usize = c.episode_lengths.iter().map(|&l| l as usize).sum();
        for (name, col) in chunk_columns(&c) {
            let spec = spec(name);
            let Some(want) = n.checked_mul(spec.width.of(s, a)) else {
                return Err(ChunkError::from(FieldError::new(
                    f(name),
                    format!("{n} rows of this width overflow"),
                )));
            };
            let got = col.len();
            // an optional ground-truth column may be left out whole (unknown)
            if got == 0 && spec.check == Check::Any && want > 0 {
                continue;
            }
            if got != want {
                return Err(ChunkError::from(FieldError::new(
                    f(name),
                    format!("has {got} values, expected {want}"),
                )));
            }
            if let (ColumnRef::F32(v), Check::Finite) = (col, spec.check)
                && let Some(i) = v.iter().position(|x| !x.is_finite())
            {
                return Err(ChunkError::from(FieldError::new(
                    f(name),
                    format!("non-finite value at index {i}"),
                )));
            }
        }
        let chunk_cols = chunk_columns(&c);
        let unknown = if c.gt_margin.is_empty() {
            vec![f32::NAN; n]
        } else {
            Vec::new()
        };
        for (spec, mut dst) in batch.columns_mut() {
            if spec.name == "step" {
                continue;
            }
            let (_, src) = chunk_cols
                .iter()
                .find(|(name, _)| *name == spec.name)
                .expect("every column but step travels (tested)");
            let src = match src {
                ColumnRef::F32(v) if v.is_empty() && spec.check == Check::Any => {
                    ColumnRef::F32(&unknown)
                }
                other => *other,
            };
            dst.extend_from(src).expect("same element type (tested)");
        }
        for (m, &l) in c.episodes.iter().zip(&c.episode_lengths) {
            batch.step.extend(0..l);
            let end = batch.episode_starts.last().copied().unwrap_or(0) + l as usize;
            batch.episode_starts.push(end);
            batch.episodes.push(meta_from_wire(m));
        }
        self.chunks += 1;
        Ok(())
    }

    /// Rows received so far.
    pub fn rows(&self) -> usize {
        self.batch.as_ref().map_or(0, TrajectoryBatch::len)
    }

    /// The validated batch; `None` when no chunk arrived.
    pub fn finish(self) -> Result<Option<TrajectoryBatch>, ChunkError> {
        match self.batch {
            None => Ok(None),
            Some(b) => {
                b.validate()?;
                Ok(Some(b))
            }
        }
    }
}

/// Reassemble a batch from chunks (see [`Assembler`]); no chunk is an error.
pub fn chunks_to_batch(
    chunks: impl IntoIterator<Item = v1::TrajectoryChunk>,
) -> Result<TrajectoryBatch, ChunkError> {
    let mut a = Assembler::new();
    for c in chunks {
        a.push(c)?;
    }
    a.finish()?
        .ok_or_else(|| ChunkError::from(FieldError::new("chunks", "no chunk received")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rci_core::{RawEpisode, StopLabeler};

    fn batch(lens: &[usize], obs_dim: usize) -> TrajectoryBatch {
        let mut b = TrajectoryBatch::new(obs_dim, 2);
        for (id, &len) in lens.iter().enumerate() {
            let mut r = RawEpisode::default();
            for t in 0..len {
                r.observations.extend((0..obs_dim).map(|k| (t * k) as f32));
                r.next_observations
                    .extend((0..obs_dim).map(|k| (t + k) as f32));
                r.actions.extend([0.5, -0.25]);
                r.rewards.push(t as f32 * 0.1);
                r.terminated.push(false);
                r.truncated.push(t + 1 == len);
                r.gt_unsafe.push(t == 3);
                r.gt_margin.push(3.0 - t as f32);
            }
            let l = StopLabeler::new(1).label(&r.gt_unsafe, id as u64);
            b.push_labeled(&r, &l, id as u64 * 7, "random").unwrap();
        }
        b
    }

    #[test]
    fn the_longest_allowed_episode_fits_one_message() {
        use prost::Message;
        for obs in [4096usize, 300, 8] {
            let max = max_episode_steps(obs, 2);
            // one safe episode (nothing truncates it) of `max` steps, every column filled
            let raw = RawEpisode {
                observations: vec![0.25; max * obs],
                next_observations: vec![0.5; max * obs],
                actions: vec![0.5; max * 2],
                rewards: vec![1.0; max],
                terminated: vec![false; max],
                truncated: (0..max).map(|t| t + 1 == max).collect(),
                gt_unsafe: vec![false; max],
                gt_margin: vec![2.0; max],
            };
            let l = StopLabeler::new(0).label(&raw.gt_unsafe, 0);
            let mut b = TrajectoryBatch::new(obs, 2);
            b.push_labeled(&raw, &l, 0, "random").unwrap();
            assert_eq!(b.len(), max);
            let chunks = batch_to_chunks(&b);
            assert_eq!(chunks.len(), 1);
            let answer = v1::LabelResponse {
                msg: Some(v1::label_response::Msg::Chunk(chunks[0].clone())),
            };
            let len = answer.encoded_len();
            assert!(len <= crate::MAX_MESSAGE_BYTES, "obs {obs}: {len} bytes");
            // and the bound is not loose by more than the framing allowance
            let one_more = (max + 1) * row_bytes(obs, 2);
            assert!(
                one_more + CHUNK_FRAMING_BYTES > crate::MAX_MESSAGE_BYTES,
                "obs {obs}"
            );
        }
    }

    #[test]
    fn round_trip_and_bounds() {
        for (lens, obs) in [
            (vec![1usize], 1usize),
            (vec![5, 2, 9, 4], 3),
            (vec![50; 400], 35),
            (vec![5000, 3, 3], 2),
        ] {
            let b = batch(&lens, obs);
            let chunks = batch_to_chunks(&b);
            for c in &chunks {
                let rows: u32 = c.episode_lengths.iter().sum();
                let one = c.episodes.len() == 1;
                assert!(one || rows as usize <= MAX_CHUNK_ROWS);
                assert!(one || rows as usize * row_bytes(obs, 2) <= MAX_CHUNK_BYTES);
            }
            assert_eq!(chunks_to_batch(chunks).unwrap(), b);
        }
    }

    #[test]
    fn rejects_bad_chunks_naming_the_field() {
        let good = batch_to_chunks(&batch(&[6, 4], 3)).remove(0);
        type Mutation = Box<dyn Fn(&mut v1::TrajectoryChunk)>;
        let cases: Vec<(Mutation, &str)> = vec![
            (
                Box::new(|c: &mut v1::TrajectoryChunk| c.obs_dim = 0),
                "chunk[0].obs_dim",
            ),
            (
                Box::new(|c: &mut v1::TrajectoryChunk| c.rewards[2] = f32::NAN),
                "chunk[0].rewards",
            ),
            (
                Box::new(|c: &mut v1::TrajectoryChunk| c.actions[0] = f32::INFINITY),
                "chunk[0].actions",
            ),
            (
                Box::new(|c: &mut v1::TrajectoryChunk| {
                    c.observations.pop().map(drop).unwrap_or(())
                }),
                "chunk[0].observations",
            ),
            (
                Box::new(|c: &mut v1::TrajectoryChunk| c.episode_lengths.push(1)),
                "chunk[0].episode_lengths",
            ),
            (
                Box::new(|c: &mut v1::TrajectoryChunk| c.episode_lengths[1] = 0),
                "chunk[0].episode_lengths[1]",
            ),
            (
                Box::new(|c: &mut v1::TrajectoryChunk| c.episodes.clear()),
                "chunk[0].episodes",
            ),
            // declared lengths far beyond the data: refused before anything is sized from
            // them (found by the fuzzer: a 27-byte chunk asked for a 16 GiB allocation)
            (
                Box::new(|c: &mut v1::TrajectoryChunk| c.episode_lengths[0] = u32::MAX),
                "chunk[0].observations",
            ),
            (
                Box::new(|c: &mut v1::TrajectoryChunk| {
                    c.obs_dim = u32::MAX;
                    c.episode_lengths = vec![u32::MAX; 2];
                }),
                "chunk[0].observations",
            ),
        ];
        for (mutate, field) in cases {
            let mut c = good.clone();
            mutate(&mut c);
            match chunks_to_batch([c]) {
                Err(ChunkError::Field(FieldError { field: f, .. })) => assert_eq!(f, field),
                other => panic!("{field}: {other:?}"),
            }
        }
        assert!(chunks_to_batch([]).is_err());
    }

    #[test]
    fn chunk_fields_follow_the_column_table() {
        let c = v1::TrajectoryChunk::default();
        let names: Vec<&str> = chunk_columns(&c).iter().map(|x| x.0).collect();
        let table: Vec<&str> = chunk_specs().map(|s| s.name).collect();
        assert_eq!(names, table);
        for (name, col) in chunk_columns(&c) {
            let ty = match col {
                ColumnRef::F32(_) => rci_core::ColumnType::F32,
                ColumnRef::Bool(_) => rci_core::ColumnType::Bool,
                ColumnRef::U32(_) => rci_core::ColumnType::U32,
            };
            assert_eq!(ty, spec(name).ty, "{name}");
        }
    }

    #[test]
    fn a_chunk_without_margins_reads_as_unknown() {
        let b = batch(&[6, 4], 3);
        let mut c = batch_to_chunks(&b).remove(0);
        c.gt_margin.clear();
        let got = chunks_to_batch([c]).unwrap();
        assert!(got.gt_margin.iter().all(|m| m.is_nan()));
        assert_eq!(got.gt_unsafe, b.gt_unsafe);
    }
}
