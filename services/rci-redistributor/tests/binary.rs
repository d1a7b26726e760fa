//! The real `rci-redistributor` binary: environment configures its bulk path (logged), it
//! stores a shard sent over gRPC, exports its spans to an OTLP collector named by the standard
//! `OTEL_*` variables, and SIGTERM stops it after flushing them.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rci_proto::v1;
use rci_proto::v1::redistributor_client::RedistributorClient;

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// (request line, body) of every request the collector received.
type Received = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

/// A stand-in OTLP/HTTP collector: answers every request 200 and keeps the bodies.
fn fake_collector() -> (u16, Received) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let got = Arc::new(Mutex::new(Vec::new()));
    let out = got.clone();
    std::thread::spawn(move || {
        for conn in listener.incoming() {
            let Ok(conn) = conn else { return };
            let got = got.clone();
            std::thread::spawn(move || {
                let mut reader = BufReader::new(conn.try_clone().unwrap());
                let mut conn = conn;
                loop {
                    let mut request_line = String::new();
                    if reader.read_line(&mut request_line).unwrap_or(0) == 0 {
                        return;
                    }
                    let mut length = 0usize;
                    loop {
                        let mut h = String::new();
                        if reader.read_line(&mut h).unwrap_or(0) == 0 {
                            return;
                        }
                        if h == "\r\n" {
                            break;
                        }
                        if let Some((k, v)) = h.split_once(':')
                            && k.eq_ignore_ascii_case("content-length")
                        {
                            length = v.trim().parse().unwrap_or(0);
                        }
                    }
                    let mut body = vec![0u8; length];
                    if reader.read_exact(&mut body).is_err() {
                        return;
                    }
                    got.lock()
                        .unwrap()
                        .push((request_line.trim().to_string(), body));
                    let reply = "HTTP/1.1 200 OK\r\ncontent-type: application/x-protobuf\r\ncontent-length: 0\r\n\r\n";
                    if conn.write_all(reply.as_bytes()).is_err() {
                        return;
                    }
                }
            });
        }
    });
    (port, out)
}

fn contains(haystack: &[u8], needle: &[u8]) -> bool {
    haystack.windows(needle.len()).any(|w| w == needle)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_binary_stores_a_shard_and_exports_its_spans_over_otlp() {
    let dir = tempfile::tempdir().unwrap();
    let (collector, bodies) = fake_collector();
    let port = free_port();
    let shm = rci_shm::shm_available().is_ok();
    let mut child = Command::new(env!("CARGO_BIN_EXE_rci-redistributor"))
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .env("RCI_SPOOL_DIR", dir.path().join("spool"))
        .env("RCI_BULK_PATH", if shm { "shm" } else { "grpc" })
        .env("RCI_SHM_PREFIX", format!("rci-bin-{}", std::process::id()))
        .env("RCI_LOG", "info")
        .env(
            "OTEL_EXPORTER_OTLP_ENDPOINT",
            format!("http://127.0.0.1:{collector}"),
        )
        .env("OTEL_EXPORTER_OTLP_PROTOCOL", "http/protobuf")
        .env("OTEL_SERVICE_NAME", "redistributor-under-test")
        .env("OTEL_BSP_SCHEDULE_DELAY", "100")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start rci-redistributor");
    let uri = format!("http://127.0.0.1:{port}");
    let start = Instant::now();
    let channel = loop {
        assert!(start.elapsed() < Duration::from_secs(30), "never listened");
        if let Ok(ch) = tonic::transport::Channel::from_shared(uri.clone())
            .unwrap()
            .connect()
            .await
        {
            break ch;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let batch = rci_wire::testing::synthetic_batch(3, 2, 4, 6, 1);
    let msgs = rci_proto::stream_end::put_shard_messages(
        v1::ShardKey {
            job_id: "otlp-job".into(),
            shard_id: 0,
            shm_sequence: None,
            episode_start: batch.episodes[0].episode_id,
            episode_end: batch.episodes[0].episode_id + batch.num_episodes() as u64,
        },
        rci_proto::batch_to_chunks(&batch),
    );
    let stored = RedistributorClient::new(channel)
        .put_shard(tokio_stream::iter(msgs))
        .await
        .expect("put_shard")
        .into_inner();
    assert_eq!(stored.episodes, 4);
    assert!(dir.path().join("spool/otlp-job/shard-000000.pb").exists());

    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    assert!(child.wait().unwrap().success());

    // The JSON lines name the bulk path.
    let lines: Vec<serde_json::Value> = BufReader::new(child.stdout.take().unwrap())
        .lines()
        .map(|l| serde_json::from_str(&l.unwrap()).expect("every stdout line is JSON"))
        .collect();
    let serving = lines
        .iter()
        .find(|l| l["fields"]["message"] == "redistributor serving")
        .expect("a serving line");
    assert_eq!(
        serving["fields"]["bulk_path"],
        if shm { "shm" } else { "grpc" }
    );
    assert!(
        lines
            .iter()
            .any(|l| l["fields"]["message"] == "shard stored" && l["fields"]["bulk_path"] == "grpc"),
        "{lines:?}"
    );

    // The collector received the put_shard span with its job id, from this service.
    let bodies = bodies.lock().unwrap();
    assert!(
        bodies
            .iter()
            .any(|(line, _)| line.starts_with("POST /v1/traces")),
        "no OTLP export arrived: {:?}",
        bodies.iter().map(|(l, _)| l).collect::<Vec<_>>()
    );
    let all: Vec<u8> = bodies.iter().flat_map(|(_, b)| b.clone()).collect();
    for needle in [&b"put_shard"[..], b"otlp-job", b"redistributor-under-test"] {
        assert!(
            contains(&all, needle),
            "{} missing from the exported spans",
            String::from_utf8_lossy(needle)
        );
    }
}
