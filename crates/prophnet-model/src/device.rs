//! Device selection: CUDA when built with the `cuda` feature and a GPU is present,
//! else CPU. CPU builds never need CUDA.

use candle_core::{Device, Result};

/// Whether this build has CUDA support.
pub fn cuda_built() -> bool {
    cfg!(feature = "cuda")
}

/// CUDA device 0 when available in this build, else CPU.
pub fn best_device() -> Device {
    #[cfg(feature = "cuda")]
    {
        if let Ok(device) = Device::new_cuda(0) {
            return device;
        }
    }
    Device::Cpu
}

/// The device named by a flag: `cpu`, `cuda` (error when unavailable) or `auto`.
pub fn device_from_name(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "auto" => Ok(best_device()),
        "cuda" => {
            if !cuda_built() {
                candle_core::bail!("this binary was built without the `cuda` feature; rebuild with `--features cuda`")
            }
            Device::new_cuda(0)
        }
        other => candle_core::bail!("unknown device `{other}` (expected cpu, cuda or auto)"),
    }
}

/// A short name for reports.
pub fn device_name(device: &Device) -> &'static str {
    if device.is_cuda() {
        "cuda"
    } else if device.is_metal() {
        "metal"
    } else {
        "cpu"
    }
}
