//! The receiving end, awaited from tokio.

use std::os::fd::{AsRawFd, RawFd};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use rci_core::TrajectoryBatch;
use rci_wire::{BatchHeader, WireError};
use tokio::io::unix::AsyncFd;

use crate::channel::Channel;
use crate::{ChannelConfig, ShmError, ShmHeader, Svc, ice};

/// The listener's socket descriptor, as tokio wants it. Owned by the [`Listener`]; the
/// `AsyncFd` holding it is declared (and so dropped) before the listener.
struct ListenerFd(RawFd);

impl AsRawFd for ListenerFd {
    fn as_raw_fd(&self) -> RawFd {
        self.0
    }
}

/// Receives batches of one channel.
///
/// Waiting: the iceoryx2 event listener (a Unix datagram socket for `ipc` services) is
/// registered with tokio's reactor through `AsyncFd`, so `recv` parks the task until a
/// publisher signals and costs no thread. We chose this over a blocking wait on a dedicated
/// thread feeding a channel because the sample can then stay in shared memory until the
/// caller is done with it (a borrowed view, no copy into a queue) and there is no extra
/// thread to shut down.
pub struct BulkSubscriber {
    // Field order matters: the AsyncFd must deregister before the listener closes the fd.
    ready: AsyncFd<ListenerFd>,
    listener: Listener<Svc>,
    subscriber: Subscriber<Svc, [u8], ShmHeader>,
    channel: Channel,
    config: ChannelConfig,
}

impl std::fmt::Debug for BulkSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BulkSubscriber")
            .field("service", &self.config.data_service())
            .finish_non_exhaustive()
    }
}

/// A received sample: a view of the batch in shared memory, returned to the publisher's
/// pool when dropped. Decode it, or verify and forward its bytes.
pub struct Received {
    sample: Sample<Svc, [u8], ShmHeader>,
}

impl std::fmt::Debug for Received {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Received")
            .field("header", &self.header())
            .finish_non_exhaustive()
    }
}

impl Received {
    pub fn header(&self) -> BatchHeader {
        self.sample.user_header().batch_header()
    }

    /// The encoded payload, in shared memory.
    pub fn payload(&self) -> &[u8] {
        self.sample.payload()
    }

    /// Decode and fully validate (see `rci_wire::decode`).
    pub fn decode(&self) -> Result<TrajectoryBatch, WireError> {
        rci_wire::decode(&self.header(), self.payload())
    }

    /// Check header, layout and checksum without decoding.
    pub fn verify(&self) -> Result<(), WireError> {
        rci_wire::verify(&self.header(), self.payload())
    }
}

/// Register the listener's descriptor with tokio's reactor.
///
/// Both calls are `unsafe` only because they deal in a raw descriptor. SAFETY: the descriptor
/// is borrowed, never closed here: the `Listener` owns it and keeps it open for its whole
/// life, and the returned `AsyncFd` is stored next to that listener in [`BulkSubscriber`],
/// declared before it, so it is dropped (deregistered) first; `ListenerFd::as_raw_fd` always
/// returns that same descriptor.
#[allow(unsafe_code)]
fn register(listener: &Listener<Svc>) -> std::io::Result<AsyncFd<ListenerFd>> {
    let fd = unsafe { listener.file_descriptor().native_handle() };
    unsafe { AsyncFd::register_with_interest(ListenerFd(fd), tokio::io::Interest::READABLE) }
        .map_err(std::io::Error::from)
}

impl BulkSubscriber {
    /// Must be called inside a tokio runtime (the listener registers with its reactor).
    pub fn create(config: &ChannelConfig) -> Result<Self, ShmError> {
        if tokio::runtime::Handle::try_current().is_err() {
            return Err(ShmError::Config(
                "BulkSubscriber::create must run inside a tokio runtime".into(),
            ));
        }
        let channel = Channel::open(config, "subscriber")?;
        let subscriber = channel
            .data
            .subscriber_builder()
            .buffer_size(config.queue_depth)
            .create()
            .map_err(ice("subscriber create"))?;
        let listener = channel
            .event
            .listener_builder()
            .create()
            .map_err(ice("listener create"))?;
        let ready = register(&listener)?;
        tracing::info!(service = %config.data_service(), "bulk subscriber ready");
        Ok(Self {
            ready,
            listener,
            subscriber,
            channel,
            config: config.clone(),
        })
    }

    pub fn config(&self) -> &ChannelConfig {
        &self.config
    }

    /// Number of publishers currently connected to the data service.
    pub fn publishers(&self) -> usize {
        self.channel.data.dynamic_config().number_of_publishers()
    }

    /// The next sample if one is waiting.
    pub fn try_recv(&self) -> Result<Option<Received>, ShmError> {
        Ok(self
            .subscriber
            .receive()
            .map_err(ice("receive"))?
            .map(|sample| Received { sample }))
    }

    /// Wait for the next sample. Cancel-safe: dropping the future loses nothing.
    pub async fn recv(&self) -> Result<Received, ShmError> {
        loop {
            // Publishers send before they notify, so checking here first and waiting on the
            // event only when empty cannot miss a sample.
            if let Some(received) = self.try_recv()? {
                return Ok(received);
            }
            let mut guard = self.ready.readable().await?;
            // Clear first, then drain, and drain until a pass finds no notification. iceoryx2's
            // notifier skips the datagram while the listener's state says "notified"; a notify
            // landing inside a drain can leave that state set with its datagram already
            // consumed, and with no datagram the reactor would never wake us again. A notify
            // activates its event bit before sending, so a pass that drained no bit overlapped
            // no notify and leaves the state idle: the next notify sends a datagram, which
            // raises readiness after the clear.
            guard.clear_ready();
            while self
                .listener
                .try_wait(|_| {})
                .map_err(ice("listener try_wait"))?
                > 0
            {}
        }
    }

    /// Wait for the next batch and decode it.
    pub async fn recv_batch(&self) -> Result<(BatchHeader, TrajectoryBatch), ShmError> {
        let received = self.recv().await?;
        let batch = received.decode()?;
        Ok((received.header(), batch))
    }
}
