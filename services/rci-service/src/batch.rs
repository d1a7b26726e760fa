//! Cross-request batching: how one flush is gathered from a queue of requests. The
//! redistributor's LSTM inference and the policy server's `Act` both batch this way.

use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Blocks for the first request, then takes whatever else arrives until the requests' total
/// `size` reaches `max_size` or `max_wait` has passed since the first arrived: a lone request
/// pays at most `max_wait` in latency, a busy queue flushes full batches at once. `None` once
/// every sender is gone and the queue is empty.
pub fn gather<T>(
    rx: &mpsc::Receiver<T>,
    max_size: usize,
    max_wait: Duration,
    size: impl Fn(&T) -> usize,
) -> Option<Vec<T>> {
    let first = rx.recv().ok()?;
    let deadline = Instant::now() + max_wait;
    let mut total = size(&first);
    let mut pending = vec![first];
    while total < max_size.max(1) {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(r) => {
                total += size(&r);
                pending.push(r);
            }
            Err(_) => break,
        }
    }
    Some(pending)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flush_stops_at_the_size_and_a_lone_request_waits_at_most_max_wait() {
        let (tx, rx) = mpsc::channel();
        for n in [3, 3, 3, 3] {
            tx.send(n).unwrap();
        }
        // 3 + 3 + 3 reaches 8: the fourth waits for the next flush
        let b = gather(&rx, 8, Duration::from_secs(5), |&n| n).unwrap();
        assert_eq!(b, [3, 3, 3]);
        let t = Instant::now();
        let b = gather(&rx, 8, Duration::from_millis(20), |&n| n).unwrap();
        assert_eq!(b, [3]);
        assert!(t.elapsed() >= Duration::from_millis(20));
        drop(tx);
        assert!(gather(&rx, 8, Duration::from_millis(1), |&n: &usize| n).is_none());
    }
}
