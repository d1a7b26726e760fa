//! The iceoryx2 bulk channel against a plain tonic gRPC loopback stream of the same bytes.
//!
//! ```text
//! cargo run --release -p rci-shm-bench [-- --quick]
//! ```
//!
//! prints this table alone; `rci bench` prints it too.
//!
//! Both paths go `TrajectoryBatch` in, validated `TrajectoryBatch` out, in one process with
//! sender and receiver running concurrently: shared memory encodes into the loan and decodes
//! from the sample (at most `queue_depth - 1` in flight); gRPC encodes into a vector, streams it
//! as 1 MiB chunks (`bytes::Bytes` slices, no copy on the client) over HTTP/2 on 127.0.0.1,
//! reassembles with `rci_wire::Reassembler` and decodes. memcpy of the same size is measured in
//! the same run; `shm view` verifies the sample in place (layout + checksum) instead of
//! decoding, and `shm raw` is the transport alone (pre-encoded bytes, layout check, one byte
//! touched per page). [`codec_costs`] adds the single-threaded cost of encode, verify and
//! decode, which shows what bounds the channel. The machine is shared: compare ratios.

use std::pin::Pin;
use std::time::{Duration, Instant};

use rci_shm::{BulkPublisher, BulkSubscriber, ChannelConfig, shm_available};
use rci_wire::testing::batch_of_size;
use rci_wire::{BatchHeader, BatchIds, Reassembler};
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

pub mod pb {
    tonic::include_proto!("rci.bench.v1");
}

use pb::bulk_bench_client::BulkBenchClient;
use pb::bulk_bench_server::{BulkBench, BulkBenchServer};

/// Batch payload sizes measured, 64 KiB to 64 MiB.
pub const SIZES: [usize; 6] = [64 << 10, 256 << 10, 1 << 20, 4 << 20, 16 << 20, 64 << 20];
const MAX_CHUNK: usize = 1 << 20;

fn gbps(bytes: usize, elapsed: Duration) -> f64 {
    bytes as f64 / elapsed.as_secs_f64() / 1e9
}

fn iterations(size: usize, total: usize, min: usize) -> usize {
    (total / size).max(min)
}

#[derive(Debug, Default)]
struct Server;

type Chunks = Pin<Box<dyn Stream<Item = Result<pb::Chunk, Status>> + Send>>;

#[tonic::async_trait]
impl BulkBench for Server {
    async fn upload(
        &self,
        request: Request<Streaming<pb::Chunk>>,
    ) -> Result<Response<pb::Summary>, Status> {
        let mut stream = request.into_inner();
        let mut current: Option<Reassembler> = None;
        let (mut batches, mut bytes) = (0u64, 0u64);
        let invalid = |e: rci_wire::WireError| Status::invalid_argument(e.to_string());
        while let Some(chunk) = stream.next().await {
            let chunk = chunk?;
            if !chunk.header.is_empty() {
                let header = BatchHeader::from_bytes(&chunk.header).map_err(invalid)?;
                current = Some(Reassembler::new(header, MAX_CHUNK, 1 << 30).map_err(invalid)?);
                continue;
            }
            let r = current
                .as_mut()
                .ok_or_else(|| Status::invalid_argument("data chunk before a header"))?;
            r.push(chunk.index, &chunk.data).map_err(invalid)?;
            if r.is_complete() {
                let r = current.take().expect("present");
                bytes += r.received() as u64;
                let batch = r.finish().map_err(invalid)?;
                std::hint::black_box(&batch);
                batches += 1;
            }
        }
        Ok(Response::new(pb::Summary { batches, bytes }))
    }
}

async fn grpc(
    client: &mut BulkBenchClient<tonic::transport::Channel>,
    size: usize,
    total: usize,
) -> f64 {
    let batch = batch_of_size(size, 1);
    let payload = rci_wire::encoded_len(&batch).expect("encodable");
    let n = iterations(payload, total, 4);
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::Chunk>(16);
    let start = Instant::now();
    let producer = tokio::spawn(async move {
        for i in 0..n as u64 {
            let ids = BatchIds {
                job_id: 1,
                shard: 0,
                sequence: i,
            };
            let (header, bytes) = rci_wire::encode_to_vec(&batch, ids).expect("encode");
            let bytes = prost::bytes::Bytes::from(bytes);
            let head = pb::Chunk {
                header: prost::bytes::Bytes::copy_from_slice(header.as_bytes()),
                index: 0,
                data: Default::default(),
            };
            if tx.send(head).await.is_err() {
                return;
            }
            for (j, at) in (0..bytes.len()).step_by(MAX_CHUNK).enumerate() {
                let end = (at + MAX_CHUNK).min(bytes.len());
                let chunk = pb::Chunk {
                    header: Default::default(),
                    index: j as u64,
                    data: bytes.slice(at..end),
                };
                if tx.send(chunk).await.is_err() {
                    return;
                }
            }
        }
    });
    let stream: Chunks = Box::pin(ReceiverStream::new(rx).map(Ok));
    let summary = client
        .upload(Request::new(stream.map(|c| c.expect("ok"))))
        .await
        .expect("upload")
        .into_inner();
    let elapsed = start.elapsed();
    producer.await.expect("producer");
    assert_eq!(summary.batches, n as u64);
    gbps(payload * n, elapsed)
}

/// What the shared-memory receiver does with each sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Receive {
    /// Decode into a fully validated `TrajectoryBatch` (checksums, copy out, invariants).
    Decode,
    /// Verify the borrowed view in place (layout + checksum over every byte), no copy.
    View,
    /// The transport alone: the sender copies pre-encoded bytes into the loan, the receiver
    /// checks header and layout and touches one byte per 4 KiB page (no checksum, no decode).
    Raw,
}

async fn shm(size: usize, total: usize, mode: Receive) -> f64 {
    let batch = batch_of_size(size, 1);
    let payload = rci_wire::encoded_len(&batch).expect("encodable");
    let encoded = rci_wire::encode_to_vec(&batch, BatchIds::default()).expect("encode");
    let mut config = ChannelConfig::new(1, &format!("vs-grpc-{size}-{mode:?}"))
        .with_prefix(&format!("rci-bench-{}", std::process::id()));
    config.initial_payload_bytes = payload;
    let n = iterations(payload, total, 16);
    // warm-up: cycle through every chunk of the publisher's pool once, so page faults of the
    // fresh segment are not timed
    let warm = config.queue_depth + 4;
    let subscriber = BulkSubscriber::create(&config).expect("subscriber");
    // at most queue_depth - 1 in flight: see the full-queue issue in rci-shm's README
    let window = config.queue_depth - 1;
    let (credit_tx, credit_rx) = std::sync::mpsc::channel::<()>();
    let cfg = config.clone();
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
                std::hint::black_box(received.decode().expect("valid batch"));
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
}

/// Single-threaded costs of the wire format at one size, GB/s of payload.
#[derive(Debug, Clone, Copy)]
pub struct CodecRow {
    pub bytes: usize,
    /// Encode into a pre-faulted buffer (copy + hash).
    pub encode: f64,
    /// Verify layout and checksum (hash).
    pub verify: f64,
    /// Decode (hash + copy into fresh vectors + validate).
    pub decode: f64,
}

/// [`CodecRow`] for every size in [`SIZES`]: which step of the format bounds the channel.
pub fn codec_costs(quick: bool) -> Vec<CodecRow> {
    let total = if quick { 256 << 20 } else { 1 << 30 };
    SIZES
        .iter()
        .map(|&size| {
            let batch = batch_of_size(size, 1);
            let len = rci_wire::encoded_len(&batch).expect("encodable");
            let n = iterations(len, total, 8);
            let mut buf = vec![0u8; len];
            let ids = BatchIds::default();
            let mut header = rci_wire::encode_into(&batch, ids, &mut buf).expect("encode");
            let start = Instant::now();
            for _ in 0..n {
                header = rci_wire::encode_into(&batch, ids, std::hint::black_box(&mut buf))
                    .expect("encode");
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
            CodecRow {
                bytes: size,
                encode,
                verify,
                decode,
            }
        })
        .collect()
}

fn memcpy(size: usize, total: usize) -> f64 {
    let src: Vec<u8> = (0..size).map(|i| i as u8).collect();
    let mut dst = vec![1u8; size];
    let n = iterations(size, total, 8);
    let start = Instant::now();
    for _ in 0..n {
        dst.copy_from_slice(std::hint::black_box(&src));
        std::hint::black_box(&mut dst);
    }
    gbps(size * n, start.elapsed())
}

/// One batch size: GB/s of payload delivered as validated batches, each path in the same run.
#[derive(Debug, Clone, Copy)]
pub struct BulkRow {
    pub bytes: usize,
    /// `copy_from_slice` of the same size: this machine's copy bandwidth now.
    pub memcpy: f64,
    /// iceoryx2: encode into the loan, decode (checksums, copy out, validate) on the far side.
    pub shm_decode: f64,
    /// iceoryx2: encode into the loan, verify layout + checksum in place (no copy out).
    pub shm_view: f64,
    /// iceoryx2 transport alone: pre-encoded bytes copied into the loan, layout checked,
    /// one byte per page touched.
    pub shm_raw: f64,
    /// tonic on 127.0.0.1: encode, 1 MiB chunks, reassemble, decode.
    pub grpc_decode: f64,
}

/// Measure every size in [`SIZES`]. Needs a tokio runtime with at least two workers (sender
/// and receiver run concurrently) and a usable /dev/shm.
pub async fn measure(quick: bool) -> Result<Vec<BulkRow>, Box<dyn std::error::Error>> {
    if let Err(why) = shm_available() {
        return Err(format!("shared memory unusable: {why}").into());
    }
    let (shm_total, grpc_total) = if quick {
        (256 << 20, 128 << 20)
    } else {
        (1 << 30, 512 << 20)
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let server = tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(BulkBenchServer::new(Server).max_decoding_message_size(2 * MAX_CHUNK))
            .serve_with_incoming(TcpListenerStream::new(listener)),
    );
    let mut client = BulkBenchClient::connect(format!("http://{addr}")).await?;
    let mut rows = Vec::new();
    for bytes in SIZES {
        rows.push(BulkRow {
            bytes,
            memcpy: memcpy(bytes, shm_total),
            shm_decode: shm(bytes, shm_total, Receive::Decode).await,
            shm_view: shm(bytes, shm_total, Receive::View).await,
            shm_raw: shm(bytes, shm_total, Receive::Raw).await,
            grpc_decode: grpc(&mut client, bytes, grpc_total).await,
        });
    }
    server.abort();
    Ok(rows)
}

/// `64 KiB`, `1 MiB`, ...
pub fn size_label(bytes: usize) -> String {
    if bytes >= 1 << 20 {
        format!("{} MiB", bytes >> 20)
    } else {
        format!("{} KiB", bytes >> 10)
    }
}
