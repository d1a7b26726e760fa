//! Chunking for transports with a message size limit (the gRPC path): the header travels
//! first, then the payload in chunks of exactly `max_chunk` bytes except the last.

use rci_core::TrajectoryBatch;

use crate::WireError;
use crate::codec::decode;
use crate::header::BatchHeader;

/// Split `payload` into chunks of at most `max_chunk` bytes, all but the last full.
pub fn split(payload: &[u8], max_chunk: usize) -> Result<std::slice::Chunks<'_, u8>, WireError> {
    if max_chunk == 0 {
        return Err(WireError::ChunkSize("max_chunk must be positive".into()));
    }
    Ok(payload.chunks(max_chunk))
}

/// Number of chunks [`split`] yields for a payload of `payload_len` bytes.
pub fn chunk_count(payload_len: usize, max_chunk: usize) -> usize {
    payload_len.div_ceil(max_chunk.max(1))
}

/// Rebuilds a payload from its chunks, checking order and sizes as they arrive.
#[derive(Debug)]
pub struct Reassembler {
    header: BatchHeader,
    max_chunk: usize,
    total: usize,
    next_index: u64,
    buf: Vec<u8>,
}

impl Reassembler {
    /// Start from a checked header; refuses payloads over `max_payload` bytes before
    /// allocating anything.
    pub fn new(
        header: BatchHeader,
        max_chunk: usize,
        max_payload: usize,
    ) -> Result<Self, WireError> {
        header.check()?;
        if max_chunk == 0 {
            return Err(WireError::ChunkSize("max_chunk must be positive".into()));
        }
        let total = usize::try_from(header.payload_len)
            .ok()
            .filter(|&t| t <= max_payload)
            .ok_or(WireError::PayloadTooLarge {
                len: header.payload_len,
                max: max_payload as u64,
            })?;
        Ok(Self {
            header,
            max_chunk,
            total,
            next_index: 0,
            buf: Vec::with_capacity(total),
        })
    }

    pub fn header(&self) -> &BatchHeader {
        &self.header
    }

    /// Bytes received so far.
    pub fn received(&self) -> usize {
        self.buf.len()
    }

    pub fn is_complete(&self) -> bool {
        self.buf.len() == self.total
    }

    /// Append chunk number `index` (0-based, consecutive).
    pub fn push(&mut self, index: u64, chunk: &[u8]) -> Result<(), WireError> {
        if index != self.next_index {
            return Err(WireError::ChunkOrder {
                got: index,
                expected: self.next_index,
            });
        }
        let remaining = self.total - self.buf.len();
        if chunk.is_empty() || chunk.len() > self.max_chunk {
            return Err(WireError::ChunkSize(format!(
                "chunk {index} has {} bytes, expected 1..={}",
                chunk.len(),
                self.max_chunk
            )));
        }
        if chunk.len() > remaining {
            return Err(WireError::ChunkSize(format!(
                "chunk {index} has {} bytes but only {remaining} of {} remain",
                chunk.len(),
                self.total
            )));
        }
        if chunk.len() < self.max_chunk && chunk.len() != remaining {
            return Err(WireError::ChunkSize(format!(
                "chunk {index} has {} bytes: only the last chunk may be shorter than {}",
                chunk.len(),
                self.max_chunk
            )));
        }
        self.buf.extend_from_slice(chunk);
        self.next_index += 1;
        Ok(())
    }

    /// The complete payload (unchecked beyond sizes; [`decode`] checks the rest).
    pub fn into_payload(self) -> Result<(BatchHeader, Vec<u8>), WireError> {
        if !self.is_complete() {
            return Err(WireError::Incomplete {
                received: self.buf.len() as u64,
                expected: self.total as u64,
            });
        }
        Ok((self.header, self.buf))
    }

    /// Decode and validate the reassembled batch.
    pub fn finish(self) -> Result<TrajectoryBatch, WireError> {
        let (header, payload) = self.into_payload()?;
        decode(&header, &payload)
    }
}
