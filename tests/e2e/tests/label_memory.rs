//! A label request costs the services memory of one window, whatever its size: a request
//! many times larger than the window is labeled, costed and written while the peak resident
//! memory of the whole process (coordinator, redistributor and client in one) grows by a
//! small multiple of the window. Before labeling went in windows, the coordinator held the
//! request 2x over (1.8-2x the bytes sent, measured in the issue).
//!
//! Its own test binary, so that the peak RSS (`VmHWM`, reset through `/proc/self/clear_refs`)
//! belongs to this scenario alone.

use rci_e2e::*;
use rci_proto::v1::{self, label_response};

const OBS: usize = 32;
const ACT: usize = 4;
const LEN: usize = 500;
const WINDOW: u64 = 4 << 20;

fn status_kb(key: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = s.lines().find(|l| l.starts_with(key)).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

/// Trajectory `k`, made when the request stream asks for it (the client holds one at a time).
fn trajectory(k: usize) -> v1::UserTrajectory {
    let x = |i: usize| ((i * 31 + k * 7) % 1000) as f32 * 1e-3;
    v1::UserTrajectory {
        observations: (0..LEN * OBS).map(x).collect(),
        next_observations: Vec::new(),
        actions: (0..LEN * ACT).map(|i| x(i) - 0.5).collect(),
        rewards: (0..LEN).map(|t| 1.0 - t as f32 * 1e-3).collect(),
        first_unsafe: k.is_multiple_of(3).then_some((k % LEN) as u32),
        terminated: false,
    }
}

fn request(n: usize) -> impl tokio_stream::Stream<Item = v1::LabelRequest> + Send + 'static {
    use v1::label_request::Msg;
    let header = v1::LabelHeader {
        obs_dim: OBS as u32,
        act_dim: ACT as u32,
        cost_method: "uniform".into(),
        seed: 1,
        ..Default::default()
    };
    let msgs = std::iter::once(Msg::Header(header))
        .chain((0..n).map(|k| Msg::Trajectory(trajectory(k))))
        .chain(std::iter::once(Msg::End(rci_proto::stream_end::end(n))))
        .map(|m| v1::LabelRequest { msg: Some(m) });
    tokio_stream::iter(msgs)
}

/// Label `n` trajectories; (episodes and steps streamed back, the dataset's path). Each
/// chunk is checked (return-equivalent costs) and dropped.
async fn label(
    c: &mut v1::coordinator_client::CoordinatorClient<tonic::transport::Channel>,
    n: usize,
) -> (u64, u64, String) {
    let mut stream = c.label_trajectories(request(n)).await.unwrap().into_inner();
    let (mut episodes, mut steps, mut path) = (0u64, 0u64, String::new());
    while let Some(m) = stream.message().await.unwrap() {
        match m.msg {
            Some(label_response::Msg::Chunk(ch)) => {
                let b = rci_proto::chunk::chunks_to_batch([ch]).unwrap();
                for ep in b.iter_episodes() {
                    assert_eq!(ep.meta.episode_id, episodes);
                    let sum: f64 = ep.costs().iter().map(|&x| f64::from(x)).sum();
                    assert!((sum - f64::from(ep.meta.label())).abs() < 1e-4);
                    episodes += 1;
                }
                steps += b.len() as u64;
            }
            Some(label_response::Msg::Summary(s)) => path = s.output_path,
            None => panic!("empty response"),
        }
    }
    (episodes, steps, path)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_label_request_costs_the_services_a_few_windows() {
    if std::fs::write("/proc/self/clear_refs", "5").is_err() {
        eprintln!("SKIPPED: this kernel cannot reset the peak RSS (/proc/self/clear_refs)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator_from(rci_coordinator::CoordinatorConfig {
        label_window_bytes: WINDOW,
        ..coordinator_config(dir.path().join("coord"), &red)
    })
    .await;
    let mut c = coordinator_client(&coord).await;
    // a small request first: thread pools, connections and allocator arenas are then in the
    // baseline, not counted against the large one
    label(&mut c, 40).await;

    let n = 3000;
    let sent: usize = {
        use prost::Message;
        (0..3).map(|k| trajectory(k).encoded_len()).sum::<usize>() / 3 * n
    };
    std::fs::write("/proc/self/clear_refs", "5").unwrap();
    let base = status_kb("VmRSS:") * 1024;
    let (episodes, steps, path) = label(&mut c, n).await;
    let peak = status_kb("VmHWM:") * 1024;
    let grew = peak.saturating_sub(base);
    let batch_bytes = steps * rci_core::row_bytes(OBS, ACT) as u64;
    eprintln!(
        "label request: {n} trajectories, {steps} steps, {:.0} MiB sent, {:.0} MiB as a batch; \
         window {:.0} MiB; peak RSS grew by {:.0} MiB (base {:.0} MiB)",
        sent as f64 / 1048576.0,
        batch_bytes as f64 / 1048576.0,
        WINDOW as f64 / 1048576.0,
        grew as f64 / 1048576.0,
        base as f64 / 1048576.0
    );
    assert_eq!(episodes, n as u64);
    let (meta, stats) = rci_data::read_meta(std::path::Path::new(&path)).unwrap();
    assert_eq!(meta.episodes, n as u64);
    assert_eq!(stats.unwrap().all.steps as u64, steps);
    // the request is 200+ MiB on the wire and twice that as a batch; the process may grow by
    // a bounded number of windows (each one is copied a few times on its way through)
    assert!(sent > 200 << 20, "the request must dwarf the bound: {sent}");
    assert!(
        grew < 32 * WINDOW,
        "peak RSS grew by {grew} bytes for a window of {WINDOW}"
    );
    coord.stop().await;
    red.stop().await;
}
