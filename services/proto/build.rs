//! Compiles `proto/flotilla/v1/*.proto` with protox (no system `protoc`) into a
//! `FileDescriptorSet` holding every import, writes it to `OUT_DIR` for the crate to embed,
//! and generates the Rust types from that same set with prost-build.

use std::error::Error;
use std::fs;
use std::path::{Path, PathBuf};

use prost_types::FileDescriptorSet;

fn main() -> Result<(), Box<dyn Error>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../proto");
    let package_dir = root.join("flotilla/v1");
    println!("cargo:rerun-if-changed={}", root.display());

    // Every .proto of the package, sorted, so adding a file needs no edit here and the
    // output does not depend on directory order.
    let mut files: Vec<PathBuf> =
        fs::read_dir(&package_dir)?.map(|entry| entry.map(|e| e.path())).collect::<Result<_, _>>()?;
    files.retain(|p| p.extension().is_some_and(|e| e == "proto"));
    files.sort();
    for file in &files {
        println!("cargo:rerun-if-changed={}", file.display());
    }

    let mut compiler = protox::Compiler::new([&root])?;
    compiler.include_imports(true).include_source_info(true);
    compiler.open_files(&files)?;
    let with_source = compiler.file_descriptor_set();

    // The embedded set drops source info (comments and spans): schema readers do not need
    // it and it would be repeated in every MCAP schema record.
    let mut embedded = with_source.clone();
    for file in &mut embedded.file {
        file.source_code_info = None;
    }
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    fs::write(out_dir.join("flotilla_descriptor_set.bin"), prost::Message::encode_to_vec(&embedded))?;

    generate(with_source, &out_dir)
}

fn generate(set: FileDescriptorSet, out_dir: &Path) -> Result<(), Box<dyn Error>> {
    prost_build::Config::new()
        .out_dir(out_dir)
        // google.protobuf.* map to prost-types: prost-build's default extern path, which
        // it refuses to have set twice.
        .enable_type_names()
        .compile_fds(set)?;
    Ok(())
}
