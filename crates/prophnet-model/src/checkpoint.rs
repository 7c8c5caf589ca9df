//! Saving and loading models: `config.json` + `model.safetensors` (the hydra subsets
//! included as `hydra.subsets`), written atomically (temp file + rename).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::config::ModelConfig;
use crate::model::ProphNet;

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";
const SUBSETS_KEY: &str = "hydra.subsets";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: invalid model config: {message}")]
    Config { path: PathBuf, message: String },
    #[error("{path}: invalid weights: {message}")]
    Weights { path: PathBuf, message: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    prophnet_data::atomic::write_atomic(path, bytes).map_err(io(path))
}

/// Every tensor to save: the variables plus the hydra subsets.
pub fn named_tensors(
    varmap: &VarMap,
    subsets: &[Vec<u32>],
) -> Result<HashMap<String, Tensor>, candle_core::Error> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("var map lock poisoned".into()))?;
    let mut tensors: HashMap<String, Tensor> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    let flat: Vec<u32> = subsets.iter().flatten().copied().collect();
    let m = subsets.first().map_or(0, Vec::len);
    tensors.insert(
        SUBSETS_KEY.to_string(),
        Tensor::from_vec(flat, (subsets.len(), m), &Device::Cpu)?,
    );
    Ok(tensors)
}

/// The safetensors file of `tensors`, as bytes (what candle's `safetensors::save`
/// writes).
pub fn safetensors_bytes(tensors: &HashMap<String, Tensor>) -> candle_core::Result<Vec<u8>> {
    safetensors::tensor::serialize(tensors, None)
        .map_err(|e| candle_core::Error::Msg(format!("safetensors: {e}")))
}

/// Writes `tensors` as a safetensors file at `path`, atomically (temp file, sync,
/// rename: a full disk or a crash leaves the previous file).
pub fn write_safetensors(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
) -> Result<(), CheckpointError> {
    let bytes = safetensors_bytes(tensors).map_err(|e| CheckpointError::Weights {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    write_atomic(path, &bytes)
}

/// Saves `config.json` and `model.safetensors` into `dir` (created if needed).
pub fn save_model(
    dir: &Path,
    config: &ModelConfig,
    varmap: &VarMap,
    subsets: &[Vec<u32>],
) -> Result<(), CheckpointError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let weights = dir.join(WEIGHTS_FILE);
    let tensors = named_tensors(varmap, subsets).map_err(|e| CheckpointError::Weights {
        path: weights.clone(),
        message: e.to_string(),
    })?;
    write_safetensors(&weights, &tensors)?;
    let json = serde_json::to_string_pretty(config).expect("config serializes");
    write_atomic(&dir.join(CONFIG_FILE), json.as_bytes())
}

/// Reads `config.json` from a model folder.
pub fn load_config(dir: &Path) -> Result<ModelConfig, CheckpointError> {
    let path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    config_from_json(&text, &path)
}

/// Parses and validates a model config.
pub fn config_from_json(text: &str, path: &Path) -> Result<ModelConfig, CheckpointError> {
    let config: ModelConfig = serde_json::from_str(text).map_err(|e| CheckpointError::Config {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    config
        .validate()
        .map_err(|message| CheckpointError::Config {
            path: path.to_path_buf(),
            message,
        })?;
    Ok(config)
}

fn subsets_from(
    tensors: &HashMap<String, Tensor>,
    config: &ModelConfig,
    path: &Path,
) -> Result<Vec<Vec<u32>>, CheckpointError> {
    let bad = |message: String| CheckpointError::Weights {
        path: path.to_path_buf(),
        message,
    };
    let tensor = tensors
        .get(SUBSETS_KEY)
        .ok_or_else(|| bad(format!("missing `{SUBSETS_KEY}`")))?;
    let subsets = tensor
        .to_dtype(DType::U32)
        .and_then(|t| t.to_vec2::<u32>())
        .map_err(|e| bad(e.to_string()))?;
    if subsets.len() != config.num_hydra_heads
        || subsets.iter().any(|s| {
            s.len() != config.num_modes || s.iter().any(|&i| i as usize >= config.num_proposals)
        })
    {
        return Err(bad("hydra subsets do not match the config".into()));
    }
    Ok(subsets)
}

/// Builds a model from in-memory safetensors bytes and a config (used for the
/// embedded default model and for loading folders).
pub fn model_from_bytes(
    config: &ModelConfig,
    weights: &[u8],
    device: &Device,
    path: &Path,
) -> Result<ProphNet, CheckpointError> {
    let bad = |message: String| CheckpointError::Weights {
        path: path.to_path_buf(),
        message,
    };
    let tensors =
        candle_core::safetensors::load_buffer(weights, device).map_err(|e| bad(e.to_string()))?;
    let subsets = subsets_from(&tensors, config, path)?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    ProphNet::new(config, Some(subsets), vb).map_err(|e| bad(e.to_string()))
}

/// The same network with its parameters copied to `device` in `dtype`: a CUDA twin
/// of a CPU model (the device check compares their outputs), a half-precision copy
/// for inference (`bench --dtype bf16`), or on the same device in the same dtype a
/// copy with fixed weights, as a loaded model has (`bench` times that). `varmap`
/// holds `model`'s parameters; the copy never shares their storage, so training them
/// on leaves it unchanged.
pub fn convert_model(
    model: &ProphNet,
    varmap: &VarMap,
    dtype: DType,
    device: &Device,
) -> candle_core::Result<ProphNet> {
    let mut tensors = named_tensors(varmap, model.hydra_subsets())?;
    tensors.remove(SUBSETS_KEY);
    let converted = tensors
        .into_iter()
        .map(|(name, tensor)| {
            let converted = tensor.detach().to_device(device)?.to_dtype(dtype)?;
            let unchanged = tensor.device().same_device(device) && tensor.dtype() == dtype;
            Ok((
                name,
                if unchanged {
                    converted.copy()?
                } else {
                    converted
                },
            ))
        })
        .collect::<candle_core::Result<HashMap<_, _>>>()?;
    let vb = VarBuilder::from_tensors(converted, dtype, device);
    ProphNet::new(&model.config, Some(model.hydra_subsets().to_vec()), vb)
}

/// Loads a model folder (`config.json` + `model.safetensors`) for inference.
pub fn load_model(dir: &Path, device: &Device) -> Result<ProphNet, CheckpointError> {
    let config = load_config(dir)?;
    let path = dir.join(WEIGHTS_FILE);
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    model_from_bytes(&config, &bytes, device, &path)
}

/// Loads saved weights into a training var map (for resuming); returns the subsets.
pub fn load_into_varmap(
    dir: &Path,
    config: &ModelConfig,
    varmap: &VarMap,
    device: &Device,
) -> Result<Vec<Vec<u32>>, CheckpointError> {
    let path = dir.join(WEIGHTS_FILE);
    let bad = |message: String| CheckpointError::Weights {
        path: path.clone(),
        message,
    };
    let tensors = candle_core::safetensors::load(&path, device).map_err(|e| bad(e.to_string()))?;
    let subsets = subsets_from(&tensors, config, &path)?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| bad("var map lock poisoned".into()))?;
    for (name, var) in data.iter() {
        let value = tensors
            .get(name)
            .ok_or_else(|| bad(format!("missing tensor `{name}`")))?;
        var.set(value).map_err(|e| bad(format!("{name}: {e}")))?;
    }
    Ok(subsets)
}
