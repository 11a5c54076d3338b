//! Compiles the protobuf schema with protox (pure Rust), so no system `protoc` is needed.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=schema");
    let fds = protox::compile(["cpml/v1/cpml.proto"], ["schema"])?;
    // the descriptor set travels with recordings exported to MCAP (its protobuf profile)
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("cpml.fds"), prost::Message::encode_to_vec(&fds))?;
    prost_build::Config::new().bytes(["."]).compile_fds(fds)?;
    Ok(())
}
