//! Embeds the default model (`fixtures/model/`) when it exists; without it the
//! binary still builds and `predict` asks for `--checkpoint`.

use std::path::Path;

fn main() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/model");
    println!("cargo::rustc-check-cfg=cfg(default_model)");
    println!("cargo::rerun-if-changed={}", dir.display());
    println!(
        "cargo::rerun-if-changed={}",
        dir.join("model.safetensors").display()
    );
    if dir.join("model.safetensors").is_file() && dir.join("config.json").is_file() {
        println!("cargo::rustc-cfg=default_model");
    }
}
