//! Bulk-transfer benchmark: this machine's memcpy bandwidth against the iceoryx2 channel, for
//! batches of 64 KiB to 64 MiB.
//!
//!     cargo run --release -p rci-shm --example bulk_bench [-- --quick]
//!
//! Rows per size:
//! * `memcpy`: `copy_from_slice` between two pre-faulted buffers of the payload's size;
//! * `shm decode`: a publisher thread encodes a `TrajectoryBatch` straight into a loan and
//!   sends; the subscriber (a tokio task) awaits it and decodes it into a fully validated
//!   `TrajectoryBatch` (checksum, flags, every invariant): batch in, batch out;
//! * `shm view`: the same, but the subscriber verifies the borrowed view in place (layout +
//!   checksum over every byte) instead of copying it out;
//! * `shm raw`: the transport alone: the publisher copies pre-encoded bytes into the loan,
//!   the subscriber checks header and layout and touches each page (no checksum, no decode).
//!
//! A second table gives the single-threaded cost of encode, verify and decode.
//!
//! Throughput is payload bytes delivered per second of wall time with sender and receiver
//! running concurrently, at most `queue_depth - 1` batches in flight (the receiver hands
//! credits back through a std channel: see the known backpressure issue in
//! `tests/channel.rs`). The machine is shared: compare ratios.

use std::time::{Duration, Instant};

use rci_shm::{BulkPublisher, BulkSubscriber, ChannelConfig, shm_available};
use rci_wire::BatchIds;
use rci_wire::testing::batch_of_size;

const SIZES: [usize; 6] = [64 << 10, 256 << 10, 1 << 20, 4 << 20, 16 << 20, 64 << 20];

#[derive(Clone, Copy, PartialEq)]
enum Receive {
    Decode,
    View,
    /// Transport only: the sender copies pre-encoded bytes into the loan (`send_encoded`), the
    /// receiver checks the header and layout and reads one byte per 4 KiB page.
    Raw,
}

fn gbps(bytes: usize, elapsed: Duration) -> f64 {
    bytes as f64 / elapsed.as_secs_f64() / 1e9
}

/// Iterations so that about `total` bytes move, at least `min`.
fn iterations(size: usize, total: usize, min: usize) -> usize {
    (total / size).max(min)
}

fn memcpy(size: usize, total: usize) -> f64 {
    let src: Vec<u8> = (0..size).map(|i| i as u8).collect();
    let mut dst = vec![1u8; size];
    let n = iterations(size, total, 8);
    dst.copy_from_slice(&src);
    let start = Instant::now();
    for _ in 0..n {
        dst.copy_from_slice(std::hint::black_box(&src));
        std::hint::black_box(&mut dst);
    }
    gbps(size * n, start.elapsed())
}

fn shm(rt: &tokio::runtime::Runtime, size: usize, total: usize, mode: Receive, tag: &str) -> f64 {
    let batch = batch_of_size(size, 1);
    let payload = rci_wire::encoded_len(&batch).expect("encodable");
    let encoded = rci_wire::encode_to_vec(&batch, BatchIds::default()).expect("encode");
    let mut config = ChannelConfig::new(1, &format!("bench-{tag}-{size}"))
        .with_prefix(&format!("rci-bench-{}", std::process::id()));
    config.initial_payload_bytes = payload;
    let n = iterations(payload, total, 16);
    // warm-up: cycle through every chunk of the publisher's pool once, so page faults of the
    // fresh segment are not timed
    let warm = config.queue_depth + 4;
    rt.block_on(async {
        let subscriber = BulkSubscriber::create(&config).expect("subscriber");
        let cfg = config.clone();
        let window = config.queue_depth - 1;
        let (credit_tx, credit_rx) = std::sync::mpsc::channel::<()>();
        let sender = std::thread::spawn(move || {
            let publisher = BulkPublisher::create(&cfg).expect("publisher");
            while publisher.subscribers() == 0 {
                std::thread::sleep(Duration::from_millis(1));
            }
            for i in 0..(warm + n) as u64 {
                if i as usize >= window {
                    credit_rx.recv().expect("receiver alive");
                }
                let ids = BatchIds {
                    job_id: 1,
                    shard: 0,
                    sequence: i,
                };
                if mode == Receive::Raw {
                    publisher
                        .send_encoded(&encoded.0, &encoded.1)
                        .expect("send");
                } else {
                    publisher.send(&batch, ids).expect("send");
                }
            }
            publisher
        });
        let mut start = Instant::now();
        for i in 0..warm + n {
            if i == warm {
                start = Instant::now();
            }
            let received = subscriber.recv().await.expect("recv");
            match mode {
                Receive::Decode => {
                    let b = received.decode().expect("valid batch");
                    std::hint::black_box(&b);
                }
                Receive::View => received.verify().expect("valid payload"),
                Receive::Raw => {
                    rci_wire::check_layout(&received.header(), received.payload())
                        .expect("valid layout");
                    let touched: u64 = received
                        .payload()
                        .iter()
                        .step_by(4096)
                        .map(|&b| u64::from(b))
                        .sum();
                    std::hint::black_box(touched);
                }
            }
            drop(received);
            let _ = credit_tx.send(());
        }
        let elapsed = start.elapsed();
        drop(sender.join().expect("sender thread"));
        gbps(payload * n, elapsed)
    })
}

/// Single-threaded costs of the wire format at one size, GB/s of payload: encode into a
/// pre-faulted buffer (copy + hash), verify (hash), decode (hash + copy into fresh vectors +
/// validate). Shows which step bounds the channel.
fn components(size: usize, total: usize) -> (f64, f64, f64) {
    let batch = batch_of_size(size, 1);
    let len = rci_wire::encoded_len(&batch).expect("encodable");
    let n = iterations(len, total, 8);
    let mut buf = vec![0u8; len];
    let ids = BatchIds::default();
    let mut header = rci_wire::encode_into(&batch, ids, &mut buf).expect("encode");
    let start = Instant::now();
    for _ in 0..n {
        header =
            rci_wire::encode_into(&batch, ids, std::hint::black_box(&mut buf)).expect("encode");
    }
    let encode = gbps(len * n, start.elapsed());
    let start = Instant::now();
    for _ in 0..n {
        rci_wire::verify(&header, std::hint::black_box(&buf)).expect("verify");
    }
    let verify = gbps(len * n, start.elapsed());
    let start = Instant::now();
    for _ in 0..n {
        std::hint::black_box(rci_wire::decode(&header, &buf).expect("decode"));
    }
    let decode = gbps(len * n, start.elapsed());
    (encode, verify, decode)
}

fn main() {
    if let Err(why) = shm_available() {
        eprintln!("shared memory unusable: {why}");
        std::process::exit(2);
    }
    let quick = std::env::args().any(|a| a == "--quick");
    let total = if quick { 256 << 20 } else { 2 << 30 };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    println!(
        "{:>8} | {:>11} | {:>10} | {:>10} | {:>10} | {:>9} | {:>7} | {:>6}",
        "batch", "memcpy GB/s", "shm raw", "shm view", "shm decode", "raw/mc", "view/mc", "dec/mc"
    );
    println!("{}", "-".repeat(92));
    for size in SIZES {
        let mc = memcpy(size, total);
        let decode = shm(&rt, size, total, Receive::Decode, "decode");
        let view = shm(&rt, size, total, Receive::View, "view");
        let raw = shm(&rt, size, total, Receive::Raw, "raw");
        let label = if size >= 1 << 20 {
            format!("{} MiB", size >> 20)
        } else {
            format!("{} KiB", size >> 10)
        };
        println!(
            "{label:>8} | {mc:>11.2} | {raw:>10.2} | {view:>10.2} | {decode:>10.2} | {:>9.2} | {:>7.2} | {:>6.2}",
            raw / mc,
            view / mc,
            decode / mc
        );
    }
    println!();
    println!("single-threaded wire-format costs (GB/s of payload):");
    println!(
        "{:>8} | {:>12} | {:>12} | {:>12}",
        "batch", "encode", "verify", "decode"
    );
    println!("{}", "-".repeat(54));
    for size in SIZES {
        let (encode, verify, decode) = components(size, total);
        let label = if size >= 1 << 20 {
            format!("{} MiB", size >> 20)
        } else {
            format!("{} KiB", size >> 10)
        };
        println!("{label:>8} | {encode:>12.2} | {verify:>12.2} | {decode:>12.2}");
    }
}
