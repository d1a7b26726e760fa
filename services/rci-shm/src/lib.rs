//! RCI's bulk channel on one host: trajectory batches through iceoryx2 shared memory, with a
//! tokio-friendly face.
//!
//! * [`BulkPublisher::send`] loans a `[u8]` slice of exactly `rci_wire::encoded_len` bytes,
//!   encodes the batch straight into it (no intermediate buffer), puts the
//!   [`rci_wire::BatchHeader`] in the sample's user header ([`ShmHeader`]), sends, and
//!   signals an iceoryx2 event.
//! * [`BulkSubscriber::recv`] is an `async fn` that waits on the event listener's file
//!   descriptor registered with tokio's `AsyncFd` (no busy wait, no extra thread) and yields a
//!   [`Received`] sample: a borrowed view of the shared memory, decoded on demand.
//! * Service names come from [`ChannelConfig`]: `<prefix>/<job>/<stage>` for the data and
//!   `<prefix>/<job>/<stage>/ready` for the event.
//! * Creating either side first removes the stale resources of dead nodes
//!   ([`cleanup_dead_nodes`]) and logs what it removed; a restarted process opens the same
//!   services and reconnects.

mod channel;
mod cleanup;
mod config;
mod header;
mod publisher;
mod subscriber;

pub use cleanup::{CleanupReport, DeadNode, cleanup_dead_nodes};
pub use config::{ChannelConfig, shm_available};
pub use header::ShmHeader;
pub use publisher::BulkPublisher;
pub use subscriber::{BulkSubscriber, Received};

/// The iceoryx2 service flavour: inter-process, and thread-safe so ports can move between
/// tokio worker threads.
pub type Svc = iceoryx2::service::ipc_threadsafe::Service;

#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    /// An iceoryx2 call failed; `op` says which.
    #[error("iceoryx2 {op} failed: {detail}")]
    Iceoryx { op: &'static str, detail: String },
    #[error("invalid channel configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Wire(#[from] rci_wire::WireError),
    #[error("event listener: {0}")]
    Io(#[from] std::io::Error),
}

/// Map any iceoryx2 error into [`ShmError::Iceoryx`] naming the operation.
pub(crate) fn ice<E: std::fmt::Debug>(op: &'static str) -> impl FnOnce(E) -> ShmError {
    move |e| ShmError::Iceoryx {
        op,
        detail: format!("{e:?}"),
    }
}
