//! The shared-memory inbox: batches actors publish on the redistributor's iceoryx2 channel,
//! matched with the `PutShard` control messages that announce them.
//!
//! The two arrive independently (the sample through shared memory, the announcement over
//! gRPC), in either order. Whichever comes first leaves a slot keyed by (job key, shard,
//! sequence); the second completes it. Actors wait for the `PutShard` answer before they
//! publish the next batch, so each publisher has at most one batch in flight, well inside the
//! subscriber's queue (`queue_depth` per publisher): that is the flow control, and it keeps
//! clear of rci-shm's known stall on a full queue.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rci_core::TrajectoryBatch;
use rci_shm::{BulkSubscriber, ChannelConfig};
use tokio::sync::{oneshot, watch};

/// (job key, shard, sequence) of a batch header.
pub(crate) type Key = (u64, u32, u64);

/// A decoded batch and its payload size in bytes, or why it could not be decoded.
pub(crate) type Arrival = Result<(TrajectoryBatch, usize), rci_wire::WireError>;

/// Arrivals nobody claims (an actor that died between publish and announce) are dropped
/// after this long.
const UNCLAIMED_TTL: Duration = Duration::from_secs(120);

enum Slot {
    Arrived(Box<Arrival>, Instant),
    Waiting(oneshot::Sender<Arrival>),
}

#[derive(Default)]
pub(crate) struct Inbox {
    slots: Mutex<HashMap<Key, Slot>>,
}

impl std::fmt::Debug for Inbox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Inbox").finish_non_exhaustive()
    }
}

#[derive(Debug, thiserror::Error)]
pub(crate) enum TakeError {
    #[error("no batch with this key arrived over shared memory within {0:?}")]
    Timeout(Duration),
    #[error("superseded by another announcement of the same batch")]
    Superseded,
}

impl Inbox {
    /// A batch came in over shared memory.
    fn deliver(&self, key: Key, arrival: Arrival) {
        let mut slots = self.slots.lock().expect("inbox lock");
        let now = Instant::now();
        slots.retain(|k, s| match s {
            Slot::Arrived(_, at) if now.duration_since(*at) > UNCLAIMED_TTL => {
                tracing::warn!(
                    job_key = k.0,
                    shard = k.1,
                    sequence = k.2,
                    "unclaimed shared-memory batch dropped"
                );
                false
            }
            _ => true,
        });
        match slots.remove(&key) {
            Some(Slot::Waiting(tx)) => {
                // The waiter may have timed out and gone; then the batch is simply dropped,
                // and the actor's shard is re-issued.
                let _ = tx.send(arrival);
            }
            _ => {
                slots.insert(key, Slot::Arrived(Box::new(arrival), now));
            }
        }
    }

    /// The batch announced as `key`, waiting at most `timeout` for it.
    pub async fn take(&self, key: Key, timeout: Duration) -> Result<Arrival, TakeError> {
        let rx = {
            let mut slots = self.slots.lock().expect("inbox lock");
            match slots.remove(&key) {
                Some(Slot::Arrived(a, _)) => return Ok(*a),
                // A retried announcement replaces the earlier waiter (which then fails).
                Some(Slot::Waiting(_)) | None => {
                    let (tx, rx) = oneshot::channel();
                    slots.insert(key, Slot::Waiting(tx));
                    rx
                }
            }
        };
        // Bound to a name so the receiver is dropped before the slot is looked at again.
        let waited = tokio::time::timeout(timeout, rx).await;
        match waited {
            Ok(Ok(a)) => Ok(a),
            Ok(Err(_)) => Err(TakeError::Superseded),
            Err(_) => {
                // Our receiver is gone now, so a closed sender in the slot is ours; a retry's
                // waiter (still open) stays.
                let mut slots = self.slots.lock().expect("inbox lock");
                if let Some(Slot::Waiting(tx)) = slots.get(&key)
                    && tx.is_closed()
                {
                    slots.remove(&key);
                }
                Err(TakeError::Timeout(timeout))
            }
        }
    }
}

/// Open the subscriber (inside the runtime) and spawn the task that drains it into the inbox
/// until `stop` turns true.
pub(crate) fn spawn(
    config: &ChannelConfig,
    mut stop: watch::Receiver<bool>,
) -> Result<Arc<Inbox>, rci_shm::ShmError> {
    let subscriber = BulkSubscriber::create(config)?;
    let inbox = Arc::new(Inbox::default());
    let out = inbox.clone();
    tokio::spawn(async move {
        loop {
            let received = tokio::select! {
                r = subscriber.recv() => r,
                _ = stop.wait_for(|s| *s) => break,
            };
            let received = match received {
                Ok(r) => r,
                Err(e) => {
                    tracing::warn!(error = %e, "shared-memory receive failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            };
            let h = received.header();
            let bytes = received.payload().len();
            // Decoding copies out of the sample (and checks both checksums and every batch
            // invariant); the sample goes back to the publisher's pool right after. It runs
            // inline: at 1-3 GB/s a shard of a few MB takes milliseconds.
            let arrival = match received.decode() {
                Ok(b) => Ok((b, bytes)),
                Err(e) => {
                    tracing::warn!(job_key = h.job_id, shard = h.shard, sequence = h.sequence, error = %e, "refused a shared-memory batch");
                    Err(e)
                }
            };
            drop(received);
            inbox.deliver((h.job_id, h.shard, h.sequence), arrival);
        }
        tracing::info!("shared-memory inbox closed");
    });
    Ok(out)
}
