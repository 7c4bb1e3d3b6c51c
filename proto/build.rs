//! Compiles `parl/v1/*.proto` with protox (pure Rust, so a fresh machine needs no
//! system `protoc`) and generates prost messages + tonic services, plus the file
//! descriptor set that server reflection serves.

use std::path::PathBuf;

const PROTOS: &[&str] = &[
    "parl/v1/artifact.proto",
    "parl/v1/round.proto",
    "parl/v1/parl.proto",
    "parl/v1/admin.proto",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    for proto in PROTOS {
        println!("cargo:rerun-if-changed={proto}");
    }
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let descriptors = protox::compile(PROTOS, ["."])?;
    let descriptor_path = out_dir.join("parl_descriptor.bin");
    std::fs::write(
        &descriptor_path,
        prost::Message::encode_to_vec(&descriptors),
    )?;
    tonic_prost_build::configure()
        // Upload chunks as `bytes::Bytes`: decoding then takes the chunk as a
        // slice of tonic's receive buffer instead of copying it into a new
        // `Vec`, and a client wraps the buffer it read the file into.
        .bytes(".parl.v1.UploadRequest.chunk")
        .build_client(true)
        .build_server(true)
        .compile_fds(descriptors)?;
    Ok(())
}
