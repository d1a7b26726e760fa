//! label_memory.rs at obs_dim 4096: the bound holds in bytes whatever the width. Before wide
//! vectors became one list column (rci-data, format 3) the dataset writer's footer grew by
//! 6.7 MiB per window here: +256 MiB for 159 MiB sent, +484 MiB for 319 MiB (measured in the
//! issue). Its own test binary, so that the peak RSS is this scenario's alone.

use rci_e2e::label_memory::{Shape, assert_bounded};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_label_request_of_wide_trajectories_costs_a_few_windows() {
    // 60-step trajectories of 4096 features (1 MiB each on the wire), 480 MiB, 4 MiB windows
    assert_bounded(Shape { obs: 4096, len: 60 }, 4 << 20, 480 << 20).await;
}
