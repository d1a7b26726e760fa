//! Compiles proto/rci/v1 with protox (a Rust protobuf compiler: no protoc needed) and
//! generates the tonic clients and servers; the encoded descriptor set is kept for reflection.

use std::path::PathBuf;

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../proto");
    let files = [
        "trajectory",
        "coordinator",
        "actor",
        "redistributor",
        "learner",
        "policy",
        "environment",
    ]
    .map(|f| root.join(format!("rci/v1/{f}.proto")));
    for f in &files {
        println!("cargo:rerun-if-changed={}", f.display());
    }
    let fds = protox::compile(&files, [&root])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("rci_v1_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .emit_rerun_if_changed(false)
        .compile_fds(fds)?;
    Ok(())
}
