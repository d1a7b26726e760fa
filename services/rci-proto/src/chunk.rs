//! [`TrajectoryBatch`] <-> [`TrajectoryChunk`]: whole episodes per chunk, bounded in rows and
//! bytes, so no message grows with the dataset.

use rci_core::{BatchError, EpisodeMeta, TrajectoryBatch};

use crate::v1;

/// Rows a sender packs into one chunk at most (unless one episode alone is longer).
pub const MAX_CHUNK_ROWS: usize = 4096;
/// Payload bytes a sender packs into one chunk at most (unless one episode alone is larger).
pub const MAX_CHUNK_BYTES: usize = 1024 * 1024;

/// A chunk or a chunk sequence that does not describe a valid batch. `field` names the
/// offending message field, for INVALID_ARGUMENT statuses.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ChunkError {
    #[error("{field}: {problem}")]
    Field { field: String, problem: String },
    #[error("invalid batch: {0}")]
    Batch(#[from] BatchError),
}

impl ChunkError {
    fn field(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self::Field {
            field: field.into(),
            problem: problem.into(),
        }
    }
}

/// Payload bytes of one row of a batch with these dimensions.
pub fn row_bytes(obs_dim: usize, act_dim: usize) -> usize {
    (2 * obs_dim + act_dim + 2) * 4 + 4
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
    v1::TrajectoryChunk {
        obs_dim: s as u32,
        act_dim: a as u32,
        episodes: b.episodes[eps.clone()].iter().map(meta_to_wire).collect(),
        episode_lengths: eps
            .map(|i| (b.episode_starts[i + 1] - b.episode_starts[i]) as u32)
            .collect(),
        observations: b.observations[rows.start * s..rows.end * s].to_vec(),
        next_observations: b.next_observations[rows.start * s..rows.end * s].to_vec(),
        actions: b.actions[rows.start * a..rows.end * a].to_vec(),
        rewards: b.rewards[rows.clone()].to_vec(),
        costs: b.costs[rows.clone()].to_vec(),
        terminated: b.terminated[rows.clone()].to_vec(),
        truncated: b.truncated[rows.clone()].to_vec(),
        stopped: b.stopped[rows.clone()].to_vec(),
        gt_unsafe: b.gt_unsafe[rows].to_vec(),
    }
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
            return Err(ChunkError::field(f("obs_dim"), "must be positive"));
        }
        if c.act_dim == 0 {
            return Err(ChunkError::field(f("act_dim"), "must be positive"));
        }
        let (s, a) = (c.obs_dim as usize, c.act_dim as usize);
        let batch = self.batch.get_or_insert_with(|| TrajectoryBatch::new(s, a));
        if (batch.obs_dim, batch.act_dim) != (s, a) {
            return Err(ChunkError::field(
                f("obs_dim"),
                format!(
                    "dims {s}/{a} differ from the first chunk's {}/{}",
                    batch.obs_dim, batch.act_dim
                ),
            ));
        }
        if c.episodes.is_empty() {
            return Err(ChunkError::field(f("episodes"), "is empty"));
        }
        if c.episode_lengths.len() != c.episodes.len() {
            return Err(ChunkError::field(
                f("episode_lengths"),
                format!(
                    "has {} entries for {} episodes",
                    c.episode_lengths.len(),
                    c.episodes.len()
                ),
            ));
        }
        if let Some(i) = c.episode_lengths.iter().position(|&l| l == 0) {
            return Err(ChunkError::field(
                f(&format!("episode_lengths[{i}]")),
                "is zero",
            ));
        }
        let n: usize = c.episode_lengths.iter().map(|&l| l as usize).sum();
        for (name, got, want) in [
            ("observations", c.observations.len(), n * s),
            ("next_observations", c.next_observations.len(), n * s),
            ("actions", c.actions.len(), n * a),
            ("rewards", c.rewards.len(), n),
            ("costs", c.costs.len(), n),
            ("terminated", c.terminated.len(), n),
            ("truncated", c.truncated.len(), n),
            ("stopped", c.stopped.len(), n),
            ("gt_unsafe", c.gt_unsafe.len(), n),
        ] {
            if got != want {
                return Err(ChunkError::field(
                    f(name),
                    format!("has {got} values, expected {want}"),
                ));
            }
        }
        for (name, v) in [
            ("observations", &c.observations),
            ("next_observations", &c.next_observations),
            ("actions", &c.actions),
            ("rewards", &c.rewards),
            ("costs", &c.costs),
        ] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(ChunkError::field(
                    f(name),
                    format!("non-finite value at index {i}"),
                ));
            }
        }
        batch.observations.extend_from_slice(&c.observations);
        batch
            .next_observations
            .extend_from_slice(&c.next_observations);
        batch.actions.extend_from_slice(&c.actions);
        batch.rewards.extend_from_slice(&c.rewards);
        batch.costs.extend_from_slice(&c.costs);
        batch.terminated.extend_from_slice(&c.terminated);
        batch.truncated.extend_from_slice(&c.truncated);
        batch.stopped.extend_from_slice(&c.stopped);
        batch.gt_unsafe.extend_from_slice(&c.gt_unsafe);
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
        .ok_or_else(|| ChunkError::field("chunks", "no chunk received"))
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
            }
            let l = StopLabeler::new(1).label(&r.gt_unsafe, id as u64);
            b.push_labeled(&r, &l, id as u64 * 7, "random").unwrap();
        }
        b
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
        ];
        for (mutate, field) in cases {
            let mut c = good.clone();
            mutate(&mut c);
            match chunks_to_batch([c]) {
                Err(ChunkError::Field { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{field}: {other:?}"),
            }
        }
        assert!(chunks_to_batch([]).is_err());
    }
}
