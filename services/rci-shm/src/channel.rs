//! Node and services shared by both ends.

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

use crate::{ChannelConfig, ShmError, ShmHeader, Svc, cleanup_dead_nodes, ice};

/// Payload alignment requested from iceoryx2, so sections can be read in place.
const PAYLOAD_ALIGN: usize = rci_wire::SECTION_ALIGN;

pub(crate) struct Channel {
    pub data: publish_subscribe::PortFactory<Svc, [u8], ShmHeader>,
    pub event: event::PortFactory<Svc>,
    pub node: Node<Svc>,
}

impl Channel {
    /// Clean up after dead nodes, then create this process's node and open (or create) the
    /// channel's two services with identical settings on either end.
    pub fn open(cfg: &ChannelConfig, role: &str) -> Result<Self, ShmError> {
        cfg.check()?;
        // Best effort: a failed sweep (say, another process cleaning the same node at the same
        // moment) must not keep this process from joining the channel.
        match cleanup_dead_nodes() {
            Ok(report) if !report.cleaned.is_empty() || !report.failed.is_empty() => {
                tracing::info!(
                    cleaned = report.cleaned.len(),
                    failed = report.failed.len(),
                    alive = report.alive,
                    "dead-node cleanup before opening {}",
                    cfg.data_service()
                );
            }
            Ok(_) => {}
            Err(e) => tracing::warn!(error = %e, "dead-node cleanup failed; continuing"),
        }
        let node_name = NodeName::new(&format!("rci-{role}"))
            .map_err(|e| ShmError::Config(format!("node name: {e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            // the services own signal handling (tokio); iceoryx2 must not install handlers
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(ice("node create"))?;
        let alignment = Alignment::new(PAYLOAD_ALIGN).expect("a power of two");
        let data = node
            .service_builder(&ChannelConfig::service_name(&cfg.data_service())?)
            .publish_subscribe::<[u8]>()
            .user_header::<ShmHeader>()
            .payload_alignment(alignment)
            .enable_safe_overflow(false)
            .history_size(0)
            .subscriber_max_buffer_size(cfg.queue_depth)
            .subscriber_max_borrowed_samples(cfg.queue_depth)
            .max_publishers(cfg.max_publishers)
            .max_subscribers(cfg.max_subscribers)
            .open_or_create()
            .map_err(ice("publish-subscribe service open_or_create"))?;
        let event = node
            .service_builder(&ChannelConfig::service_name(&cfg.event_service())?)
            .event()
            .open_or_create()
            .map_err(ice("event service open_or_create"))?;
        Ok(Self { data, event, node })
    }
}
