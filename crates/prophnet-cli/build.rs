//! Embeds the default models (`fixtures/model/` for AV2, `fixtures/model-av1/` for
//! AV1) when they exist, with their `training_coverage.json` when there is one; without
//! a model the binary still builds and `predict` asks for `--checkpoint` on that dataset.

use std::path::Path;

fn main() {
    for (folder, cfg, coverage_cfg) in [
        ("model", "default_model", "default_model_coverage"),
        (
            "model-av1",
            "default_model_av1",
            "default_model_av1_coverage",
        ),
    ] {
        // Read when the script runs, not baked in when it is compiled: a target folder
        // shared by two clones (`.ci/run` caches one) reuses the compiled script.
        let manifest_dir =
            std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR");
        let dir = Path::new(&manifest_dir).join("../../fixtures").join(folder);
        println!("cargo::rustc-check-cfg=cfg({cfg})");
        println!("cargo::rerun-if-changed={}", dir.display());
        println!(
            "cargo::rerun-if-changed={}",
            dir.join("model.safetensors").display()
        );
        println!("cargo::rustc-check-cfg=cfg({coverage_cfg})");
        println!(
            "cargo::rerun-if-changed={}",
            dir.join("training_coverage.json").display()
        );
        if dir.join("model.safetensors").is_file() && dir.join("config.json").is_file() {
            println!("cargo::rustc-cfg={cfg}");
            if dir.join("training_coverage.json").is_file() {
                println!("cargo::rustc-cfg={coverage_cfg}");
            }
        }
    }
}
