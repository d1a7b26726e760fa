//! RCI's bulk payload format, shared by the shared-memory path (`rci-shm`) and the gRPC
//! streaming path. Depends on neither iceoryx2 nor tokio nor tonic.
//!
//! A batch travels as a fixed 304-byte [`BatchHeader`] (`#[repr(C)]`, [`bytemuck::Pod`]) and a
//! payload of column sections (see [`codec`]). The sender computes [`encoded_len`] and encodes
//! straight into its buffer ([`encode_into`], or [`encode_into_uninit`] for a shared-memory
//! loan); the receiver calls [`decode`], which checks magic, version, header checksum,
//! canonical layout, payload checksum, flag bytes, episode records and every
//! `TrajectoryBatch` invariant, and names what is wrong. [`chunk`] splits a payload for
//! message-size-limited transports and reassembles it with order and size checks.

pub mod chunk;
pub mod codec;
pub mod header;
pub mod testing;

pub use chunk::{Reassembler, chunk_count, split};
pub use codec::{
    Layout, MetaRecord, check_layout, decode, encode_into, encode_into_uninit, encode_to_vec,
    encoded_len, payload_checksum, verify,
};
pub use header::{
    BatchHeader, BatchIds, FORMAT_VERSION, HEADER_LEN, MAGIC, NUM_SECTIONS, SECTION_ALIGN, Section,
    SectionKind, job_key,
};

use rci_core::BatchError;

/// Why an encoded batch was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    #[error("bad magic {got:#010x}, expected {MAGIC:#010x} (not an RCI batch)")]
    BadMagic { got: u32 },
    #[error("format version {got} is not supported (this build reads {supported})")]
    UnsupportedVersion { got: u16, supported: u16 },
    #[error("header has {got} bytes, expected {expected}")]
    HeaderLength { got: usize, expected: usize },
    #[error("header checksum {got:#018x} does not match its contents ({expected:#018x})")]
    HeaderChecksum { got: u64, expected: u64 },
    #[error("payload has {got} bytes, expected {expected}")]
    PayloadLength { got: u64, expected: u64 },
    #[error("section `{section}` is at {got:?}, expected {expected:?}")]
    SectionMismatch {
        section: &'static str,
        got: Section,
        expected: Section,
    },
    #[error("payload checksum {got:#018x} does not match the header's {expected:#018x}")]
    PayloadChecksum { got: u64, expected: u64 },
    #[error("column `{column}` has byte {value} at row {row}, expected 0 or 1")]
    BadFlag {
        column: &'static str,
        row: usize,
        value: u8,
    },
    #[error("episode record {index}: {problem}")]
    EpisodeRecord { index: usize, problem: String },
    #[error("size overflow in {0}")]
    SizeOverflow(String),
    #[error("too large: {0}")]
    TooLarge(String),
    #[error("output buffer has {got} bytes, the encoding needs exactly {expected}")]
    BufferSize { got: usize, expected: usize },
    #[error("payload of {len} bytes exceeds the limit of {max}")]
    PayloadTooLarge { len: u64, max: u64 },
    #[error("chunk {got} arrived, expected chunk {expected}")]
    ChunkOrder { got: u64, expected: u64 },
    #[error("{0}")]
    ChunkSize(String),
    #[error("payload incomplete: {received} of {expected} bytes")]
    Incomplete { received: u64, expected: u64 },
    #[error(transparent)]
    Batch(#[from] BatchError),
}
