//! A second process for the cross-process tests (and for poking a channel by hand):
//!
//!     rci-shm-peer <prefix> <job> <stage> <count> <seed> [hang]
//!
//! waits up to 10 s for a subscriber, publishes `count` synthetic batches (batch `i` is
//! `rci_wire::testing::synthetic_batch(3, 2, 4, 6, seed + i)`, sequence `i`), prints
//! `ready <pid>` before the first and `sent <i>` after each, then keeps the publisher alive
//! until its standard input closes (a publisher that exits before its subscriber connected
//! to it takes undelivered samples with it), or with `hang` sleeps until killed (to leave a
//! dead node behind).

use std::time::{Duration, Instant};

use rci_shm::{BulkPublisher, ChannelConfig};
use rci_wire::BatchIds;
use rci_wire::testing::synthetic_batch;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [prefix, job, stage, count, seed, rest @ ..] = args.as_slice() else {
        return Err("usage: rci-shm-peer <prefix> <job> <stage> <count> <seed> [hang]".into());
    };
    let (job, count, seed): (u64, u64, u64) = (job.parse()?, count.parse()?, seed.parse()?);
    let config = ChannelConfig::new(job, stage).with_prefix(prefix);
    let publisher = BulkPublisher::create(&config)?;
    let deadline = Instant::now() + Duration::from_secs(10);
    while publisher.subscribers() == 0 {
        if Instant::now() > deadline {
            return Err("no subscriber within 10 s".into());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    println!("ready {}", std::process::id());
    for i in 0..count {
        let batch = synthetic_batch(3, 2, 4, 6, seed + i);
        let ids = BatchIds {
            job_id: job,
            shard: 0,
            sequence: i,
        };
        publisher.send(&batch, ids)?;
        println!("sent {i}");
    }
    if rest.first().map(String::as_str) == Some("hang") {
        loop {
            std::thread::sleep(Duration::from_secs(60));
        }
    }
    std::io::copy(&mut std::io::stdin(), &mut std::io::sink())?;
    drop(publisher);
    Ok(())
}
