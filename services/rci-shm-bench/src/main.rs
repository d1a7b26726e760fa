//! `rci-shm-bench`: print the iceoryx2-vs-gRPC table and the wire format's costs (see the
//! library docs). `rci bench` prints the first table's ratios too.

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let quick = std::env::args().any(|a| a == "--quick");
    let rows = rci_shm_bench::measure(quick).await?;
    println!(
        "{:>8} | {:>11} | {:>8} | {:>8} | {:>10} | {:>11} | {:>8} | {:>9} | {:>6} | {:>6}",
        "batch",
        "memcpy GB/s",
        "shm raw",
        "shm view",
        "shm decode",
        "grpc decode",
        "dec/grpc",
        "view/grpc",
        "raw/mc",
        "dec/mc"
    );
    println!("{}", "-".repeat(113));
    for r in rows {
        println!(
            "{:>8} | {:>11.2} | {:>8.2} | {:>8.2} | {:>10.2} | {:>11.2} | {:>8.1} | {:>9.1} | {:>6.2} | {:>6.2}",
            rci_shm_bench::size_label(r.bytes),
            r.memcpy,
            r.shm_raw,
            r.shm_view,
            r.shm_decode,
            r.grpc_decode,
            r.shm_decode / r.grpc_decode,
            r.shm_view / r.grpc_decode,
            r.shm_raw / r.memcpy,
            r.shm_decode / r.memcpy
        );
    }
    println!();
    println!("single-threaded wire-format costs (GB/s of payload):");
    println!(
        "{:>8} | {:>8} | {:>8} | {:>8}",
        "batch", "encode", "verify", "decode"
    );
    println!("{}", "-".repeat(42));
    for c in rci_shm_bench::codec_costs(quick) {
        println!(
            "{:>8} | {:>8.2} | {:>8.2} | {:>8.2}",
            rci_shm_bench::size_label(c.bytes),
            c.encode,
            c.verify,
            c.decode
        );
    }
    Ok(())
}
