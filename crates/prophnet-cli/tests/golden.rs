//! The golden test: what the default (fast) path computes, pinned byte for byte.
//!
//! On synthetic scenes the test generates (AV2 and AV1), it records fingerprints of
//! the generated files, of the submissions `predict` writes (the default AV2 model,
//! the AV1 ensemble with its mirrored view, multi-agent worlds, the baselines), the
//! metrics `evaluate` prints, and the weights, optimizer state and losses of a
//! 20-step training run (tiny preset, dropout 0, 2 threads). It compares them with
//! `fixtures/golden/cli.json`, blessed before a refactor, so a refactor that changes
//! any number fails here.
//!
//! A deliberate numerical change re-blesses it:
//! `PROPHNET_BLESS_GOLDEN=1 cargo test -p prophnet-cli --test golden`, committed
//! with a note saying why the numbers moved. Floating-point results depend on the
//! CPU's vector instructions (the GEMM kernels differ with AVX-512), so on a CPU
//! without a blessing of its own (the file keeps them per CPU feature set, with the
//! known variants of one feature set beside each other) the test says SKIPPED and
//! compares nothing.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{json, Value};

/// fixtures/golden/cli.json of the clone under test.
fn golden_path() -> PathBuf {
    prophnet_data::test_support::workspace_root().join("fixtures/golden/cli.json")
}
const THREADS: &str = "2";

/// FNV-1a, 64 bits, as hex.
fn fingerprint(bytes: &[u8]) -> String {
    format!("{:016x}", prophnet_data::config::fnv1a(bytes))
}

fn file_fingerprint(path: &Path) -> String {
    fingerprint(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
}

/// Every file under `root` (sorted, relative names), hidden folders such as the
/// sample cache left out.
fn tree_fingerprint(root: &Path) -> String {
    fn walk(dir: &Path, root: &Path, out: &mut Vec<(String, Vec<u8>)>) {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        entries.sort();
        for path in entries {
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            if name.starts_with('.') {
                continue;
            }
            if path.is_dir() {
                walk(&path, root, out);
            } else {
                let relative = path.strip_prefix(root).unwrap().display().to_string();
                out.push((relative, std::fs::read(&path).unwrap()));
            }
        }
    }
    let mut files = Vec::new();
    walk(root, root, &mut files);
    let mut all = Vec::new();
    for (name, bytes) in &files {
        all.extend_from_slice(name.as_bytes());
        all.push(0);
        all.extend_from_slice(fingerprint(bytes).as_bytes());
    }
    format!("{} files, {}", files.len(), fingerprint(&all))
}

/// Runs the binary with a fixed thread count; must succeed; returns stdout.
fn cli(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_prophnet-cli"))
        .args(args)
        .env("RAYON_NUM_THREADS", THREADS)
        .output()
        .expect("the binary runs");
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn json_line(text: &str) -> Value {
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .expect("a JSON line");
    serde_json::from_str(line).unwrap()
}

fn s(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// The CPU features the floating-point results depend on.
fn cpu_features() -> Value {
    #[cfg(target_arch = "x86_64")]
    {
        json!({
            "arch": "x86_64",
            "avx512f": std::is_x86_feature_detected!("avx512f"),
            "avx2": std::is_x86_feature_detected!("avx2"),
            "fma": std::is_x86_feature_detected!("fma"),
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        json!({ "arch": std::env::consts::ARCH })
    }
}

/// The train log without its clock readings.
fn losses(log: &Path) -> Vec<Value> {
    std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .map(|line| {
            let mut v: Value = serde_json::from_str(line).unwrap();
            let map = v.as_object_mut().unwrap();
            map.remove("samples_per_s");
            map.remove("elapsed_s");
            v
        })
        .collect()
}

fn compute(dir: &Path) -> BTreeMap<String, Value> {
    let mut golden = BTreeMap::new();
    // AV2: generated scenes, default model (single- and multi-agent), baselines.
    let av2 = dir.join("av2");
    cli(&[
        "synth",
        "--out",
        s(&av2),
        "--scenes",
        "24",
        "--seed",
        "5",
        "--split-val",
        "8",
    ]);
    golden.insert("av2_scenes".into(), json!(tree_fingerprint(&av2)));
    let val = av2.join("val");
    let sub_json = dir.join("av2.json");
    let sub_parquet = dir.join("av2.parquet");
    cli(&["predict", s(&val), "--out", s(&sub_json), "--quiet"]);
    cli(&["predict", s(&val), "--out", s(&sub_parquet), "--quiet"]);
    golden.insert(
        "av2_predict_json".into(),
        json!(file_fingerprint(&sub_json)),
    );
    golden.insert(
        "av2_predict_parquet".into(),
        json!(file_fingerprint(&sub_parquet)),
    );
    let metrics = cli(&[
        "evaluate",
        "--data",
        s(&val),
        "--submission",
        s(&sub_parquet),
        "--json",
    ]);
    golden.insert("av2_evaluate".into(), json_line(&metrics));
    let multi = dir.join("multi.parquet");
    cli(&[
        "predict",
        s(&val),
        "--multi-agent",
        "--out",
        s(&multi),
        "--quiet",
    ]);
    golden.insert("av2_predict_multi".into(), json!(file_fingerprint(&multi)));
    let multi_metrics = cli(&[
        "evaluate",
        "--data",
        s(&val),
        "--submission",
        s(&multi),
        "--multi-agent",
        "--json",
    ]);
    golden.insert("av2_evaluate_multi".into(), json_line(&multi_metrics));
    for baseline in ["constant-velocity", "lane-following"] {
        let out = dir.join(format!("{baseline}.json"));
        cli(&[
            "predict",
            s(&val),
            "--model",
            baseline,
            "--out",
            s(&out),
            "--quiet",
        ]);
        golden.insert(format!("av2_{baseline}"), json!(file_fingerprint(&out)));
    }
    // AV1: the shipped ensemble (six members, each on the input and its mirror image).
    let av1 = dir.join("av1");
    cli(&[
        "synth",
        "--format",
        "av1",
        "--out",
        s(&av1),
        "--scenes",
        "12",
        "--seed",
        "3",
        "--split-val",
        "6",
    ]);
    golden.insert("av1_scenes".into(), json!(tree_fingerprint(&av1)));
    let av1_sub = dir.join("av1.parquet");
    cli(&[
        "predict",
        s(&av1.join("val")),
        "--out",
        s(&av1_sub),
        "--quiet",
    ]);
    golden.insert("av1_predict".into(), json!(file_fingerprint(&av1_sub)));
    let av1_metrics = cli(&[
        "evaluate",
        "--data",
        s(&av1.join("val")),
        "--submission",
        s(&av1_sub),
        "--json",
    ]);
    golden.insert("av1_evaluate".into(), json_line(&av1_metrics));
    // Training: 20 steps of the tiny preset (dropout 0) from a fixed seed.
    let run = dir.join("run");
    cli(&[
        "train",
        "--data",
        s(&av2),
        "--out",
        s(&run),
        "--preset",
        "tiny",
        "--max-steps",
        "20",
        "--batch-size",
        "8",
        "--seed",
        "1",
    ]);
    golden.insert(
        "train_weights".into(),
        json!(file_fingerprint(&run.join("model.safetensors"))),
    );
    // The optimizer state lives in the latest checkpoint folder (`checkpoint.json`
    // points at it; older code kept it at the top of the run folder).
    let pointer: Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoint.json")).unwrap())
            .unwrap();
    let checkpoint = run.join(pointer["folder"].as_str().unwrap());
    golden.insert(
        "train_optimizer".into(),
        json!(file_fingerprint(&checkpoint.join("optimizer.safetensors"))),
    );
    golden.insert(
        "train_log".into(),
        json!(losses(&run.join("train_log.jsonl"))),
    );
    golden.insert(
        "train_val_log".into(),
        json!(losses(&run.join("val_log.jsonl"))),
    );
    golden
}

/// The machine, in words, for a blessing: the CPU model, its cache sizes and the C
/// library (what varies between VMs of one CPU feature set).
fn machine() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|text| {
            text.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let caches: Vec<String> = (0..4)
        .filter_map(|i| {
            let dir = format!("/sys/devices/system/cpu/cpu0/cache/index{i}");
            let read = |name: &str| std::fs::read_to_string(format!("{dir}/{name}")).ok();
            Some(format!(
                "L{} {} {}",
                read("level")?.trim(),
                read("type")?.trim(),
                read("size")?.trim()
            ))
        })
        .collect();
    // The C library's maths functions (expf, logf) are what the binary links at run time.
    let libc = Command::new("getconf")
        .arg("GNU_LIBC_VERSION")
        .output()
        .ok()
        .filter(|out| out.status.success())
        .map(|out| String::from_utf8_lossy(&out.stdout).trim().to_string())
        .unwrap_or_else(|| "C library unknown".into());
    format!(
        "{model}, {} threads available, caches: {}, {libc}",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        caches.join(", ")
    )
}

/// The keys of `computed` that differ from `expected` (or are missing on either side).
fn differences(computed: &BTreeMap<String, Value>, expected: &Value) -> Vec<String> {
    let expected = expected.as_object().unwrap();
    let mut found = Vec::new();
    for (key, value) in computed {
        match expected.get(key) {
            Some(blessed) if blessed == value => {}
            Some(blessed) => found.push(format!("{key}: blessed {blessed}, now {value}")),
            None => found.push(format!("{key}: not in the golden file")),
        }
    }
    for key in expected.keys() {
        if !computed.contains_key(key) {
            found.push(format!("{key}: no longer computed"));
        }
    }
    found
}

/// Blessings are per CPU feature set; a feature set may hold several variants. Two VMs
/// with the same features (AMD EPYC Zen 3, AVX2 + FMA) train the 20 steps to results
/// one ulp apart (grad norm 1e-12 relative from step 1; predictions and metrics
/// equal), and which one a machine gives is stable (docs/design.md, "Determinism":
/// "The golden test"). The test passes when every value equals one variant's.
/// `PROPHNET_BLESS_GOLDEN=1` replaces all variants of this feature set (a deliberate
/// numerical change: the other variants are stale until re-blessed on their
/// machines); `PROPHNET_BLESS_GOLDEN=variant` adds this machine's results beside them
/// (only on a commit that passes on a machine of an existing variant).
#[test]
fn the_default_path_computes_what_it_computed_when_blessed() {
    let dir = tempfile::tempdir().unwrap();
    let computed = compute(dir.path());
    let features = cpu_features();
    let golden = golden_path();
    let path = golden.as_path();
    let mut document: Value = match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text).unwrap(),
        Err(_) => json!({}),
    };
    let blessings = document
        .as_object_mut()
        .unwrap()
        .entry("blessings")
        .or_insert_with(|| json!([]))
        .as_array_mut()
        .unwrap();
    if let Some(mode) = std::env::var_os("PROPHNET_BLESS_GOLDEN") {
        let machine = machine();
        let entry = json!({ "cpu": features, "machine": machine, "values": computed });
        if mode == "variant" {
            blessings.retain(|b| !(b["cpu"] == features && b["machine"] == machine.as_str()));
        } else {
            blessings.retain(|b| b["cpu"] != features);
        }
        blessings.push(entry);
        document["about"] = json!("Fingerprints of the default path (crates/prophnet-cli/tests/golden.rs), blessed per CPU feature set, with the known variants of one feature set beside each other; re-bless with PROPHNET_BLESS_GOLDEN=1 only for a deliberate numerical change, and say why in the commit");
        document["threads"] = json!(THREADS);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(
            path,
            serde_json::to_string_pretty(&document).unwrap() + "\n",
        )
        .unwrap();
        eprintln!(
            "blessed {} for the CPU {features} on {machine}",
            path.display()
        );
        return;
    }
    let variants: Vec<&Value> = blessings.iter().filter(|b| b["cpu"] == features).collect();
    if variants.is_empty() {
        eprintln!(
            "SKIPPED the_default_path_computes_what_it_computed_when_blessed: {} has no blessing for this CPU ({features}); floating-point results differ between CPU feature sets, so nothing is compared. Bless it on a known-good commit with PROPHNET_BLESS_GOLDEN=1",
            path.display()
        );
        return;
    }
    let mut closest: Option<(Vec<String>, &Value)> = None;
    for variant in &variants {
        let found = differences(&computed, &variant["values"]);
        if found.is_empty() {
            if variants.len() > 1 {
                eprintln!(
                    "the default path equals the variant blessed on {} ({} variants for this CPU feature set)",
                    variant["machine"], variants.len()
                );
            }
            return;
        }
        if closest
            .as_ref()
            .is_none_or(|(best, _)| found.len() < best.len())
        {
            closest = Some((found, variant));
        }
    }
    let (found, variant) = closest.expect("at least one variant");
    panic!(
        "the default path computes something else than when {} was blessed (none of its {} variants for this CPU feature set; the closest, blessed on {}):\n{}\nthis machine: {}",
        path.display(),
        variants.len(),
        variant["machine"],
        found.join("\n"),
        machine()
    );
}
