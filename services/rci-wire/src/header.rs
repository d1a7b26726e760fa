//! The fixed-size header that travels in front of every encoded batch.

use bytemuck::{Pod, Zeroable};

use crate::WireError;

/// `b"RCIW"` read as a little-endian `u32`.
pub const MAGIC: u32 = u32::from_le_bytes(*b"RCIW");
/// Bumped on any change of the header or payload layout.
pub const FORMAT_VERSION: u16 = 2;
/// Every section starts at a multiple of this many bytes from the payload start, so a payload
/// whose base is 64-byte aligned (the shared-memory path asks iceoryx2 for that) can be read
/// as typed slices in place and sections never share a cache line.
pub const SECTION_ALIGN: usize = 64;
/// Size of [`BatchHeader`] in bytes.
pub const HEADER_LEN: usize = core::mem::size_of::<BatchHeader>();

/// The payload sections, in payload order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(usize)]
pub enum SectionKind {
    /// `f32` x rows x obs_dim.
    Observations,
    /// `f32` x rows x obs_dim.
    NextObservations,
    /// `f32` x rows x act_dim.
    Actions,
    /// `f32` x rows.
    Rewards,
    /// `f32` x rows.
    Costs,
    /// `u32` x rows.
    Step,
    /// `u8` (0 or 1) x rows.
    Terminated,
    /// `u8` (0 or 1) x rows.
    Truncated,
    /// `u8` (0 or 1) x rows.
    Stopped,
    /// `u8` (0 or 1) x rows.
    GtUnsafe,
    /// `f32` x rows (NaN = unknown).
    GtMargin,
    /// `u64` x (episodes + 1).
    EpisodeStarts,
    /// [`crate::codec::MetaRecord`] (32 bytes) x episodes.
    Episodes,
    /// UTF-8 policy names of all episodes, concatenated (ends in the meta records).
    PolicyNames,
}

/// Number of payload sections.
pub const NUM_SECTIONS: usize = 14;

impl SectionKind {
    pub const ALL: [SectionKind; NUM_SECTIONS] = [
        SectionKind::Observations,
        SectionKind::NextObservations,
        SectionKind::Actions,
        SectionKind::Rewards,
        SectionKind::Costs,
        SectionKind::Step,
        SectionKind::Terminated,
        SectionKind::Truncated,
        SectionKind::Stopped,
        SectionKind::GtUnsafe,
        SectionKind::GtMargin,
        SectionKind::EpisodeStarts,
        SectionKind::Episodes,
        SectionKind::PolicyNames,
    ];

    /// The column name as `TrajectoryBatch` spells it (used in error messages).
    pub fn name(self) -> &'static str {
        match self {
            SectionKind::Observations => "observations",
            SectionKind::NextObservations => "next_observations",
            SectionKind::Actions => "actions",
            SectionKind::Rewards => "rewards",
            SectionKind::Costs => "costs",
            SectionKind::Step => "step",
            SectionKind::Terminated => "terminated",
            SectionKind::Truncated => "truncated",
            SectionKind::Stopped => "stopped",
            SectionKind::GtUnsafe => "gt_unsafe",
            SectionKind::GtMargin => "gt_margin",
            SectionKind::EpisodeStarts => "episode_starts",
            SectionKind::Episodes => "episodes",
            SectionKind::PolicyNames => "policy_names",
        }
    }
}

/// Where one section lies in the payload, in bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Pod, Zeroable)]
pub struct Section {
    pub offset: u64,
    pub len: u64,
}

/// Identifies a batch within a job: who may consume it and in which order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BatchIds {
    /// The job's numeric id: [`job_key`] of the coordinator's job id string.
    pub job_id: u64,
    /// Which shard of the job (e.g. the actor's slice of episode ids) produced it.
    pub shard: u32,
    /// Position of this batch in its shard's stream, starting at 0.
    pub sequence: u64,
}

/// The header's numeric job id for a job id string (the coordinator's ids are strings):
/// XXH3-64 of its bytes. A receiver matches a batch by (job key, shard, sequence) against
/// the control message that announces it, so a collision alone cannot misroute a batch.
pub fn job_key(job_id: &str) -> u64 {
    xxhash_rust::xxh3::xxh3_64(job_id.as_bytes())
}

/// The `#[repr(C)]` header of an encoded batch: 304 bytes, all fields little-endian, no
/// padding (it is [`Pod`], so `bytemuck` reads and writes it without `unsafe`).
///
/// | offset | field              | type             |
/// |-------:|--------------------|------------------|
/// |      0 | `magic`            | u32 = `b"RCIW"`  |
/// |      4 | `version`          | u16              |
/// |      6 | `header_len`       | u16 = 304        |
/// |      8 | `job_id`           | u64              |
/// |     16 | `sequence`         | u64              |
/// |     24 | `shard`            | u32              |
/// |     28 | `flags`            | u32 (reserved 0) |
/// |     32 | `rows`             | u64              |
/// |     40 | `episodes`         | u64              |
/// |     48 | `obs_dim`          | u32              |
/// |     52 | `act_dim`          | u32              |
/// |     56 | `payload_len`      | u64              |
/// |     64 | `payload_checksum` | u64 (XXH3-64)    |
/// |     72 | `header_checksum`  | u64 (XXH3-64)    |
/// |     80 | `sections`         | 14 x (offset u64, len u64) |
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
pub struct BatchHeader {
    pub magic: u32,
    pub version: u16,
    pub header_len: u16,
    pub job_id: u64,
    pub sequence: u64,
    pub shard: u32,
    pub flags: u32,
    pub rows: u64,
    pub episodes: u64,
    pub obs_dim: u32,
    pub act_dim: u32,
    /// Bytes of payload that follow (or lie in the shared-memory slice).
    pub payload_len: u64,
    /// XXH3-64 of `payload[..payload_len]`, padding included.
    pub payload_checksum: u64,
    /// XXH3-64 of the header's bytes with this field set to 0.
    pub header_checksum: u64,
    /// Indexed by [`SectionKind`] as `usize`.
    pub sections: [Section; NUM_SECTIONS],
}

const _: () = assert!(HEADER_LEN == 304);

#[cfg(target_endian = "big")]
compile_error!("rci-wire's format is little-endian and the crate reads it in place");

impl BatchHeader {
    pub fn ids(&self) -> BatchIds {
        BatchIds {
            job_id: self.job_id,
            shard: self.shard,
            sequence: self.sequence,
        }
    }

    pub fn section(&self, kind: SectionKind) -> Section {
        self.sections[kind as usize]
    }

    /// The checksum `header_checksum` must hold.
    pub fn compute_header_checksum(&self) -> u64 {
        let mut copy = *self;
        copy.header_checksum = 0;
        xxhash_rust::xxh3::xxh3_64(bytemuck::bytes_of(&copy))
    }

    /// The header with `header_checksum` filled in.
    pub fn sealed(mut self) -> Self {
        self.header_checksum = self.compute_header_checksum();
        self
    }

    /// Check magic, version, length and header checksum (not the payload).
    pub fn check(&self) -> Result<(), WireError> {
        if self.magic != MAGIC {
            return Err(WireError::BadMagic { got: self.magic });
        }
        if self.version != FORMAT_VERSION {
            return Err(WireError::UnsupportedVersion {
                got: self.version,
                supported: FORMAT_VERSION,
            });
        }
        if usize::from(self.header_len) != HEADER_LEN {
            return Err(WireError::HeaderLength {
                got: usize::from(self.header_len),
                expected: HEADER_LEN,
            });
        }
        let expected = self.compute_header_checksum();
        if self.header_checksum != expected {
            return Err(WireError::HeaderChecksum {
                got: self.header_checksum,
                expected,
            });
        }
        Ok(())
    }

    /// The header as bytes (for the gRPC path, where it travels in the first message).
    pub fn as_bytes(&self) -> &[u8] {
        bytemuck::bytes_of(self)
    }

    /// Read and [`check`](Self::check) a header from exactly [`HEADER_LEN`] bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, WireError> {
        if bytes.len() != HEADER_LEN {
            return Err(WireError::HeaderLength {
                got: bytes.len(),
                expected: HEADER_LEN,
            });
        }
        let header: BatchHeader = bytemuck::pod_read_unaligned(bytes);
        header.check()?;
        Ok(header)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rci_core::STEP_COLUMNS;

    /// The per-row sections are rci-core's column table, in its order, then the episode
    /// sections: a column added to the batch without a section fails here.
    #[test]
    fn sections_follow_the_column_table() {
        let names: Vec<&str> = SectionKind::ALL.iter().map(|k| k.name()).collect();
        let columns: Vec<&str> = STEP_COLUMNS.iter().map(|c| c.name).collect();
        assert_eq!(&names[..columns.len()], &columns[..]);
        assert_eq!(
            &names[columns.len()..],
            &["episode_starts", "episodes", "policy_names"]
        );
    }
}
