//! The deploy scripts' own logic, without Docker: `deploy/cluster.sh up` waits on the
//! readiness rule checked here (`cluster.sh ready` reads `name status health` lines).

use std::io::Write;
use std::process::{Command, Stdio};

fn ready(lines: &str) -> bool {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/cluster.sh");
    let mut child = Command::new("bash")
        .args([script, "ready"])
        .stdin(Stdio::piped())
        .spawn()
        .expect("bash runs");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(lines.as_bytes())
        .unwrap();
    child.wait().unwrap().success()
}

#[test]
fn the_cluster_is_ready_when_every_container_runs_and_the_checked_ones_are_healthy() {
    // the namespaces holder has no health check: it must not hold `up` back
    assert!(ready(
        "/rci-namespaces-1 running none\n/rci-coordinator-1 running healthy\n\
         /rci-learner-1 running healthy\n"
    ));
    assert!(!ready(
        "/rci-namespaces-1 running none\n/rci-coordinator-1 running starting\n"
    ));
    assert!(!ready(
        "/rci-namespaces-1 exited none\n/rci-coordinator-1 running healthy\n"
    ));
    assert!(!ready(
        "/rci-learner-1 running unhealthy\n/rci-coordinator-1 running healthy\n"
    ));
    assert!(!ready(""));
}
