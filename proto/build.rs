//! Compiles the .proto files with protox (pure Rust, no system protoc) and
//! generates the tonic client and server, plus a descriptor set for gRPC
//! reflection.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = ["proto/mergesweep/v1/coordinator.proto"];
    let fds = protox::compile(files, ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("descriptor.bin"), prost::Message::encode_to_vec(&fds))?;
    // Checkpoint data as `Bytes`: decoded as a slice of the receive buffer,
    // not copied into a fresh allocation per 1 MiB chunk.
    tonic_prost_build::configure().bytes(".mergesweep.v1.CheckpointChunk.data").compile_fds(fds)?;
    for f in files {
        println!("cargo:rerun-if-changed={f}");
    }
    Ok(())
}
