//! Minimal reproducer for the iceoryx2 full-queue case (`backpressure_on_a_full_queue` in
//! `tests/channel.rs`), with nothing of rci in it: plain iceoryx2 0.10 publish-subscribe,
//! `[u8]` payloads, no safe overflow, a subscriber buffer of `DEPTH`, and a publisher with
//! `BackpressureStrategy::RetryUntilDelivered` that sends `COUNT > DEPTH` numbered samples
//! while the subscriber drains slowly (polling `receive`, no events). Every sample must
//! arrive, in order. Prints what arrived per trial and exits 1 if any trial lost a sample.
//!
//!     cargo run --release -p rci-shm --example full_queue [TRIALS] [connect-first]

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

const DEPTH: usize = 2;
const COUNT: u64 = 12;

fn trial(n: usize, connect_first: bool) -> Result<Vec<u64>, Box<dyn std::error::Error>> {
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc_threadsafe::Service>()?;
    let name = ServiceName::new(&format!("full-queue-repro/{}/{n}", std::process::id()))?;
    let service = node
        .service_builder(&name)
        .publish_subscribe::<[u8]>()
        .enable_safe_overflow(false)
        .history_size(0)
        .subscriber_max_buffer_size(DEPTH)
        .subscriber_max_borrowed_samples(DEPTH)
        .open_or_create()?;
    let subscriber = service.subscriber_builder().buffer_size(DEPTH).create()?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(64)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()?;
    if connect_first {
        // the subscriber's side of the connection is made when it next looks at its queue
        assert!(subscriber.receive()?.is_none());
    }
    let sender = std::thread::spawn(move || -> Result<(), String> {
        for i in 0..COUNT {
            let sample = publisher
                .loan_slice_uninit(64)
                .map_err(|e| format!("loan {i}: {e:?}"))?;
            let mut bytes = [0u8; 64];
            bytes[..8].copy_from_slice(&i.to_le_bytes());
            sample
                .write_from_slice(&bytes)
                .send()
                .map_err(|e| format!("send {i}: {e:?}"))?;
        }
        // keep the publisher (and its data segment) alive while the subscriber drains
        std::thread::sleep(Duration::from_secs(3));
        Ok(())
    });
    let mut got = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(2);
    while (got.len() as u64) < COUNT && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
        if let Some(s) = subscriber.receive()? {
            got.push(u64::from_le_bytes(s.payload()[..8].try_into()?));
        }
    }
    sender.join().map_err(|_| "sender panicked")??;
    Ok(got)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let trials: usize = std::env::args().nth(1).map_or(Ok(20), |s| s.parse())?;
    let connect_first = std::env::args().nth(2).as_deref() == Some("connect-first");
    let mut lost = 0;
    for n in 0..trials {
        let got = trial(n, connect_first)?;
        let ok = got == (0..COUNT).collect::<Vec<_>>();
        if !ok {
            lost += 1;
        }
        println!(
            "trial {n}: {} of {COUNT} arrived{}: {got:?}",
            got.len(),
            if ok { "" } else { " LOST" }
        );
    }
    println!("{lost} of {trials} trials lost samples (depth {DEPTH}, {COUNT} sent)");
    std::process::exit(i32::from(lost > 0));
}
