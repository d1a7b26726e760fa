//! The bulk channel end to end: in one process, across processes, and across a publisher
//! crash. Each test skips (passing, with a message) when /dev/shm is unusable.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use rci_shm::{BulkPublisher, BulkSubscriber, ChannelConfig, cleanup_dead_nodes, shm_available};
use rci_wire::BatchIds;
use rci_wire::testing::{batch_of_size, synthetic_batch};
use tokio::time::timeout;

const PEER: &str = env!("CARGO_BIN_EXE_rci-shm-peer");

fn skip() -> bool {
    match shm_available() {
        Ok(()) => false,
        Err(why) => {
            eprintln!("SKIPPED: shared memory unusable here: {why}");
            true
        }
    }
}

/// A prefix no other test (or test run) shares.
fn prefix(test: &str) -> String {
    format!("rci-test-{}-{test}", std::process::id())
}

fn ids(sequence: u64) -> BatchIds {
    BatchIds {
        job_id: 7,
        shard: 1,
        sequence,
    }
}

const WAIT: Duration = Duration::from_secs(20);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn round_trip_between_tasks() {
    if skip() {
        return;
    }
    let config = ChannelConfig::new(7, "trajectories").with_prefix(&prefix("tasks"));
    let subscriber = BulkSubscriber::create(&config).unwrap();
    // sizes from a few hundred bytes to past the initial segment (1 MiB): the publisher grows.
    // No more than queue_depth in flight: see `backpressure_on_a_full_queue`.
    let batches: Vec<_> = [0usize, 1 << 10, 300 << 10, 3 << 20]
        .iter()
        .enumerate()
        .map(|(i, &bytes)| batch_of_size(bytes, i as u64))
        .collect();
    let sent = batches.clone();
    let cfg = config.clone();
    let producer = tokio::task::spawn_blocking(move || {
        let publisher = BulkPublisher::create(&cfg).unwrap();
        for (i, b) in sent.iter().enumerate() {
            publisher.send(b, ids(i as u64)).unwrap();
        }
        // keep the publisher (and its segment) alive until the consumer is done
        publisher
    });
    // the subscriber future moves to a worker thread: ports must be Send + Sync
    let consumer = tokio::spawn(async move {
        let mut got = Vec::new();
        for _ in 0..4 {
            let (header, batch) = timeout(WAIT, subscriber.recv_batch())
                .await
                .expect("batch within 20 s")
                .unwrap();
            got.push((header, batch));
        }
        got
    });
    let got = consumer.await.unwrap();
    drop(producer.await.unwrap());
    for (i, (header, batch)) in got.iter().enumerate() {
        assert_eq!(header.ids(), ids(i as u64));
        assert_eq!(batch, &batches[i]);
    }
}

#[tokio::test]
async fn recv_waits_then_wakes() {
    if skip() {
        return;
    }
    let config = ChannelConfig::new(8, "dense").with_prefix(&prefix("wake"));
    let subscriber = BulkSubscriber::create(&config).unwrap();
    let publisher = BulkPublisher::create(&config).unwrap();
    assert!(subscriber.try_recv().unwrap().is_none());
    // nothing sent: recv must stay pending (and not spin: one current-thread runtime, so a
    // busy loop would starve the timer and this timeout would never fire)
    assert!(
        timeout(Duration::from_millis(200), subscriber.recv())
            .await
            .is_err()
    );
    let batch = synthetic_batch(4, 2, 3, 5, 1);
    let send = async {
        tokio::time::sleep(Duration::from_millis(50)).await;
        publisher.send(&batch, ids(0)).unwrap();
    };
    let (received, ()) = tokio::join!(timeout(WAIT, subscriber.recv()), send);
    let received = received.unwrap().unwrap();
    received.verify().unwrap();
    assert_eq!(received.decode().unwrap(), batch);
    // the borrowed view is 64-byte aligned, as the channel requests
    assert_eq!(
        received.payload().as_ptr() as usize % rci_wire::SECTION_ALIGN,
        0
    );
}

#[tokio::test]
async fn round_trip_between_processes() {
    if skip() {
        return;
    }
    let p = prefix("procs");
    let config = ChannelConfig::new(9, "trajectories").with_prefix(&p);
    let subscriber = BulkSubscriber::create(&config).unwrap();
    let mut child = Command::new(PEER)
        .args([&p, "9", "trajectories", "3", "100"])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    for i in 0..3u64 {
        let Ok(got) = timeout(WAIT, subscriber.recv_batch()).await else {
            let status = child.try_wait().unwrap();
            let _ = child.kill();
            panic!("no batch {i} from the peer within 20 s (peer status: {status:?})");
        };
        let (header, batch) = got.unwrap();
        assert_eq!(header.sequence, i);
        assert_eq!(batch, synthetic_batch(3, 2, 4, 6, 100 + i));
    }
    drop(child.stdin.take()); // lets the peer exit
    assert!(child.wait().unwrap().success());
}

#[tokio::test]
async fn killed_publisher_is_cleaned_up_and_a_new_one_reconnects() {
    if skip() {
        return;
    }
    let p = prefix("crash");
    let config = ChannelConfig::new(10, "trajectories").with_prefix(&p);
    let subscriber = BulkSubscriber::create(&config).unwrap();
    let mut child = Command::new(PEER)
        .args([&p, "10", "trajectories", "1", "5", "hang"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id() as i32;
    let (_, first) = timeout(WAIT, subscriber.recv_batch())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(first, synthetic_batch(3, 2, 4, 6, 5));
    // wait until the peer has finished sending, then crash it
    for line in BufReader::new(child.stdout.take().unwrap()).lines() {
        if line.unwrap() == "sent 0" {
            break;
        }
    }
    child.kill().unwrap();
    child.wait().unwrap();

    let report = cleanup_dead_nodes().unwrap();
    assert!(
        report.cleaned.iter().any(|n| n.pid == Some(pid)),
        "the killed peer (pid {pid}) should be among the cleaned nodes: {report:?}"
    );
    assert!(report.failed.is_empty(), "{report:?}");

    // a restarted publisher opens the same services and the old subscriber hears it
    let publisher = BulkPublisher::create(&config).unwrap();
    let batch = synthetic_batch(3, 2, 2, 3, 77);
    publisher.send(&batch, ids(1)).unwrap();
    let (header, got) = timeout(WAIT, subscriber.recv_batch())
        .await
        .unwrap()
        .unwrap();
    assert_eq!((header.sequence, got), (1, batch));
}

/// KNOWN ISSUE (ignored), cause found: iceoryx2 0.10 drops a sample, with `send` returning
/// Ok, when the queue is full and the subscriber's side of the connection is not made yet. A
/// subscriber makes its side of a connection to a new publisher only when it next looks at
/// its queue (`receive`); until then `blocking_send` sees a full queue with "no connected
/// receiver", gives up (`NoConnectedReceiverAndBufferIsFull`, to avoid a deadlock) and the
/// publisher swallows that error ("causes no problem"). So a publisher that sends more than
/// `queue_depth` samples before the subscriber first polls loses all but `queue_depth` of
/// them, whatever its backpressure strategy. `examples/full_queue.rs` reproduces it with plain
/// iceoryx2 (2 of 12 arrive in every trial; 12 of 12 once the subscriber has polled once
/// first); `UPSTREAM.md` is the report. The services never reach that path: a publisher has
/// one batch in flight and waits for its credit (the PutShard answer), and `rci-shm-bench`
/// keeps `queue_depth - 1`; `backpressure_holds_once_the_subscriber_is_connected` shows the
/// full-queue path itself delivers everything once both sides are connected.
#[tokio::test]
#[ignore = "iceoryx2 0.10 drops samples sent to a full queue before the subscriber connects (UPSTREAM.md)"]
async fn backpressure_on_a_full_queue() {
    if skip() {
        return;
    }
    let p = prefix("full");
    let config = ChannelConfig::new(12, "trajectories").with_prefix(&p);
    let subscriber = BulkSubscriber::create(&config).unwrap();
    for attempt in 0..10 {
        let mut child = Command::new(PEER)
            .args([&p, "12", "trajectories", "12", "0"])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        for i in 0..12u64 {
            let got = timeout(WAIT, subscriber.recv_batch()).await;
            if got.is_err() {
                let _ = child.kill();
                let out = child.wait_with_output().unwrap();
                panic!(
                    "attempt {attempt}: batch {i} never arrived; peer said:\n{}\n{}",
                    String::from_utf8_lossy(&out.stdout),
                    String::from_utf8_lossy(&out.stderr)
                );
            }
        }
        drop(child.stdin.take());
        assert!(child.wait().unwrap().success());
    }
}

#[test]
fn subscriber_outside_a_runtime_is_an_error() {
    if skip() {
        return;
    }
    let config = ChannelConfig::new(11, "x").with_prefix(&prefix("nort"));
    let err = BulkSubscriber::create(&config).unwrap_err().to_string();
    assert!(err.contains("tokio runtime"), "{err}");
}

#[test]
fn bad_configuration_is_refused() {
    for config in [
        ChannelConfig::new(1, ""),
        ChannelConfig::new(1, "/x"),
        ChannelConfig::new(1, "x").with_prefix("a/"),
        ChannelConfig {
            queue_depth: 0,
            ..ChannelConfig::new(1, "x")
        },
    ] {
        let err = BulkPublisher::create(&config).unwrap_err().to_string();
        assert!(err.contains("invalid channel configuration"), "{err}");
    }
    assert_eq!(ChannelConfig::new(3, "dense").data_service(), "rci/3/dense");
}

/// More batches than `queue_depth` in flight: the publisher blocks on the full queue and
/// every batch arrives, in order, once the subscriber's side is connected (it has polled once
/// after the publisher appeared). See `backpressure_on_a_full_queue` for the case before.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn backpressure_holds_once_the_subscriber_is_connected() {
    if skip() {
        return;
    }
    let config = ChannelConfig::new(13, "trajectories").with_prefix(&prefix("full-connected"));
    let subscriber = BulkSubscriber::create(&config).unwrap();
    let publisher = BulkPublisher::create(&config).unwrap();
    assert!(subscriber.try_recv().unwrap().is_none());
    let n = 4 * config.queue_depth as u64;
    let producer = tokio::task::spawn_blocking(move || {
        for i in 0..n {
            publisher
                .send(&synthetic_batch(3, 2, 4, 6, i), ids(i))
                .unwrap();
        }
        publisher
    });
    for i in 0..n {
        let (header, batch) = timeout(WAIT, subscriber.recv_batch())
            .await
            .unwrap_or_else(|_| panic!("batch {i} of {n} within 20 s"))
            .unwrap();
        assert_eq!(header.sequence, i);
        assert_eq!(batch, synthetic_batch(3, 2, 4, 6, i));
        // a slow consumer: the queue is full while the publisher waits
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    drop(producer.await.unwrap());
}
