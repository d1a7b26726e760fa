//! The wire contract of the RCI services, generated from `proto/rci/v1` (the one source of
//! truth), plus the conversions between [`v1::TrajectoryChunk`] and the domain's
//! [`rci_core::TrajectoryBatch`]. No service logic lives here.

pub mod chunk;
pub mod error;
pub mod stream_end;

/// Generated messages, clients (`*_client`) and servers (`*_server`) of package `rci.v1`.
#[allow(missing_debug_implementations, clippy::all)]
pub mod v1 {
    tonic::include_proto!("rci.v1");
}

/// The encoded `FileDescriptorSet` of `rci.v1`, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/rci_v1_descriptor.bin"));

pub use chunk::{
    ChunkError, MAX_CHUNK_BYTES, MAX_CHUNK_ROWS, batch_to_chunks, chunks_to_batch,
    max_episode_steps,
};
pub use error::FieldError;

/// gRPC message-size limit every RCI server and client sets on decoding and encoding: a
/// chunk is at most about 1 MiB ([`MAX_CHUNK_BYTES`]), so 8 MiB leaves room for one long
/// episode without letting a client make a server buffer an unbounded message.
pub const MAX_MESSAGE_BYTES: usize = 8 * 1024 * 1024;

/// A listen or connect address as a URI (`127.0.0.1:50051` -> `http://127.0.0.1:50051`).
pub fn endpoint_uri(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    }
}
