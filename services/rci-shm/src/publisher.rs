//! The sending end.

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use rci_core::TrajectoryBatch;
use rci_wire::{BatchHeader, BatchIds};

use crate::channel::Channel;
use crate::{ChannelConfig, ShmError, ShmHeader, Svc, ice};

/// Publishes batches of one channel. `send` is synchronous and short (one encode into shared
/// memory); it waits while a subscriber's queue is full, so a stalled consumer slows the
/// producer instead of losing batches.
pub struct BulkPublisher {
    publisher: Publisher<Svc, [u8], ShmHeader>,
    notifier: Notifier<Svc>,
    channel: Channel,
    config: ChannelConfig,
}

impl std::fmt::Debug for BulkPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BulkPublisher")
            .field("service", &self.config.data_service())
            .finish_non_exhaustive()
    }
}

impl BulkPublisher {
    pub fn create(config: &ChannelConfig) -> Result<Self, ShmError> {
        let channel = Channel::open(config, "publisher")?;
        let publisher = channel
            .data
            .publisher_builder()
            .initial_max_slice_len(config.initial_payload_bytes.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(ice("publisher create"))?;
        let notifier = channel
            .event
            .notifier_builder()
            .create()
            .map_err(ice("notifier create"))?;
        tracing::info!(service = %config.data_service(), "bulk publisher ready");
        Ok(Self {
            publisher,
            notifier,
            channel,
            config: config.clone(),
        })
    }

    pub fn config(&self) -> &ChannelConfig {
        &self.config
    }

    /// Number of subscribers currently connected to the data service.
    pub fn subscribers(&self) -> usize {
        self.channel.data.dynamic_config().number_of_subscribers()
    }

    /// Encode `batch` straight into a shared-memory loan, send it and signal the event.
    pub fn send(&self, batch: &TrajectoryBatch, ids: BatchIds) -> Result<BatchHeader, ShmError> {
        let len = rci_wire::encoded_len(batch)?;
        let mut sample = self.publisher.loan_slice_uninit(len).map_err(ice("loan"))?;
        let header = rci_wire::encode_into_uninit(batch, ids, sample.payload_mut())?;
        *sample.user_header_mut() = ShmHeader::from(header);
        // SAFETY: `encode_into_uninit` returned Ok, and its contract is that it then wrote
        // every byte of the slice it was given (it refuses a slice of any other length than
        // `encoded_len`), so the whole payload is initialised.
        #[allow(unsafe_code)]
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(ice("send"))?;
        self.notify()?;
        Ok(header)
    }

    /// Send an already encoded payload (forwarding bytes received elsewhere); one copy.
    pub fn send_encoded(&self, header: &BatchHeader, payload: &[u8]) -> Result<(), ShmError> {
        rci_wire::check_layout(header, payload)?;
        let mut sample = self
            .publisher
            .loan_slice_uninit(payload.len())
            .map_err(ice("loan"))?;
        *sample.user_header_mut() = ShmHeader::from(*header);
        let sample = sample.write_from_slice(payload);
        sample.send().map_err(ice("send"))?;
        self.notify()
    }

    fn notify(&self) -> Result<(), ShmError> {
        self.notifier.notify().map_err(ice("notify"))?;
        Ok(())
    }

    /// The node's name and id, for logs.
    pub fn node_id(&self) -> String {
        self.channel.node.id().to_string()
    }
}
