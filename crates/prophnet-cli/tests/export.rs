//! `prophnet-cli export` as a user runs it: the shipped AV2 model by default, an AV1
//! member by its folder, and requests that must fail clearly without leaving a file
//! (an ensemble folder, a folder without weights, weights that do not match the
//! config, an output folder that does not exist).

use std::path::Path;
mod common;

use common::{fails, ok_with_stderr};

use prophnet_data::test_support::workspace_root as repo_root;

fn path_str(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
fn export_writes_the_default_model_and_an_av1_member() {
    let dir = tempfile::tempdir().unwrap();
    let av2 = dir.path().join("av2.onnx");
    let (_out, stderr) = ok_with_stderr(&["export", "--out", path_str(&av2)]);
    assert!(stderr.contains("opset 17"), "{stderr}");
    let bytes = std::fs::read(&av2).unwrap();
    assert!(bytes.len() > 100_000, "{} bytes", bytes.len());
    let member = repo_root().join("fixtures/model-av1/members/a-smooth-ft");
    let av1 = dir.path().join("av1.onnx");
    ok_with_stderr(&[
        "export",
        "--checkpoint",
        path_str(&member),
        "--out",
        path_str(&av1),
    ]);
    // The map-free model has no polyline inputs.
    let text = String::from_utf8_lossy(&std::fs::read(&av1).unwrap()).into_owned();
    assert!(text.contains("neighbor_types") && !text.contains("polyline_kinds"));
    assert!(String::from_utf8_lossy(&bytes).contains("polyline_kinds"));
}

#[test]
fn export_refuses_what_it_cannot_export_and_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("model.onnx");
    let ensemble = repo_root().join("fixtures/model-av1");
    let stderr = fails(&[
        "export",
        "--checkpoint",
        path_str(&ensemble),
        "--out",
        path_str(&out),
    ]);
    assert!(
        stderr.contains("ensemble") && stderr.contains("export each member"),
        "{stderr}"
    );
    // A folder with a config but no weights.
    let no_weights = dir.path().join("no-weights");
    std::fs::create_dir(&no_weights).unwrap();
    std::fs::copy(
        repo_root().join("fixtures/model/config.json"),
        no_weights.join("config.json"),
    )
    .unwrap();
    let export_no_weights = || {
        fails(&[
            "export",
            "--checkpoint",
            path_str(&no_weights),
            "--out",
            path_str(&out),
        ])
    };
    let stderr = export_no_weights();
    assert!(stderr.contains("model.safetensors"), "{stderr}");
    // Weights of another model under this config.
    std::fs::copy(
        repo_root().join("fixtures/model-av1/members/a-smooth-ft/model.safetensors"),
        no_weights.join("model.safetensors"),
    )
    .unwrap();
    let stderr = export_no_weights();
    assert!(stderr.contains("no-weights"), "{stderr}");
    let missing = dir.path().join("missing/model.onnx");
    let stderr = fails(&["export", "--out", path_str(&missing)]);
    assert!(stderr.contains("does not exist"), "{stderr}");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| {
            e.path()
                .extension()
                .is_some_and(|x| x == "onnx" || x == "tmp")
        })
        .collect();
    assert!(leftovers.is_empty(), "left behind: {leftovers:?}");
}
