//! A label request costs the services memory of a few windows, whatever its size: a request
//! many times larger than the window is labeled, costed and written while the peak resident
//! memory of the whole process (coordinator, redistributor and client in one) grows by a
//! small multiple of the window (`rci_e2e::label_memory`). Before labeling went in windows,
//! the coordinator held the request 2x over (1.8-2x the bytes sent, measured in the issue).
//! label_memory_wide.rs is the same at obs_dim 4096.
//!
//! Its own test binary, so that the peak RSS (`VmHWM`, reset through `/proc/self/clear_refs`)
//! belongs to this scenario alone.

use rci_e2e::label_memory::{Shape, assert_bounded};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_label_request_costs_the_services_a_few_windows() {
    // 500-step trajectories of 32 features, 240 MiB on the wire, 4 MiB windows
    assert_bounded(Shape { obs: 32, len: 500 }, 4 << 20, 240 << 20).await;
}
