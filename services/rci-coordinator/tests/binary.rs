//! The real `rci-coordinator` binary: flags and environment configure it, it serves health,
//! logs JSON lines on stdout, and SIGTERM stops it cleanly, saying how.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_binary_serves_logs_json_and_stops_on_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut child = Command::new(env!("CARGO_BIN_EXE_rci-coordinator"))
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .env("RCI_DATA_DIR", dir.path().join("data"))
        .env("RCI_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start rci-coordinator");
    let uri = format!("http://127.0.0.1:{port}");
    let start = Instant::now();
    let status = loop {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "never became healthy"
        );
        if let Ok(ch) = tonic::transport::Channel::from_shared(uri.clone())
            .unwrap()
            .connect()
            .await
        {
            let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
            if let Ok(r) = h
                .check(tonic_health::pb::HealthCheckRequest {
                    service: "rci.v1.Coordinator".into(),
                })
                .await
            {
                break r.into_inner().status();
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );
    assert!(
        dir.path().join("data/jobs.sqlite").exists(),
        "RCI_DATA_DIR was not used"
    );
    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let out = child.wait().expect("wait");
    assert!(out.success(), "exit status {out:?}");
    let lines: Vec<serde_json::Value> = BufReader::new(child.stdout.take().unwrap())
        .lines()
        .map(|l| serde_json::from_str(&l.unwrap()).expect("every stdout line is JSON"))
        .collect();
    let said = |msg: &str| lines.iter().any(|l| l["fields"]["message"] == msg);
    assert!(said("coordinator serving"), "{lines:?}");
    assert!(
        lines.iter().any(|l| l["fields"]["signal"] == "SIGTERM"),
        "{lines:?}"
    );
    assert!(
        lines.iter().any(|l| l["fields"]["outcome"] == "drained"),
        "{lines:?}"
    );
}
