//! `rci-shm-bench`: print the iceoryx2-vs-gRPC table (see the library docs).

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let quick = std::env::args().any(|a| a == "--quick");
    let rows = rci_shm_bench::measure(quick).await?;
    println!(
        "{:>8} | {:>11} | {:>10} | {:>8} | {:>11} | {:>10} | {:>9} | {:>6}",
        "batch",
        "memcpy GB/s",
        "shm decode",
        "shm view",
        "grpc decode",
        "dec/grpc",
        "view/grpc",
        "dec/mc"
    );
    println!("{}", "-".repeat(94));
    for r in rows {
        println!(
            "{:>8} | {:>11.2} | {:>10.2} | {:>8.2} | {:>11.2} | {:>10.1} | {:>9.1} | {:>6.2}",
            rci_shm_bench::size_label(r.bytes),
            r.memcpy,
            r.shm_decode,
            r.shm_view,
            r.grpc_decode,
            r.shm_decode / r.grpc_decode,
            r.shm_view / r.grpc_decode,
            r.shm_decode / r.memcpy
        );
    }
    Ok(())
}
