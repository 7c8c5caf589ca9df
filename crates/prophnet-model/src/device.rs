//! Device selection: CUDA when built with the `cuda` feature and a GPU is present,
//! else CPU. CPU builds never need CUDA; a CUDA build loads the CUDA libraries
//! (driver, cuBLAS, cuRAND, NVRTC, NCCL) at run time, when a GPU is first asked for.

use candle_core::{Device, Result};

/// Whether this build has CUDA support.
pub fn cuda_built() -> bool {
    cfg!(feature = "cuda")
}

/// CUDA device 0 when available in this build, else CPU.
pub fn best_device() -> Device {
    if cuda_built() {
        if let Ok(device) = cuda_device(0) {
            return device;
        }
    }
    Device::Cpu
}

/// CUDA device `ordinal`. A missing CUDA library is an error that names it (the
/// run-time loader panics; the panic is caught here and its message kept).
pub fn cuda_device(ordinal: usize) -> Result<Device> {
    if !cuda_built() {
        candle_core::bail!(
            "this binary was built without the `cuda` feature; rebuild with `--features cuda` (docs/gpu.md)"
        )
    }
    catch_library_panic(|| Device::new_cuda(ordinal))
        .map_err(|e| candle_core::Error::Msg(format!("CUDA device {ordinal}: {e}")))
}

/// Runs `f`, turning a panic (cudarc's run-time loader panics when a CUDA library
/// is missing) into an error with the panic's message and a hint. The panic hook is
/// silenced meanwhile (for the whole process: call it where no other thread works,
/// as device set-up does).
pub fn catch_library_panic<T>(f: impl FnOnce() -> Result<T>) -> Result<T> {
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    std::panic::set_hook(hook);
    match outcome {
        Ok(result) => result,
        Err(payload) => {
            let message = payload
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            candle_core::bail!(
                "{message} (are the NVIDIA driver and the CUDA 13 libraries on LD_LIBRARY_PATH? docs/gpu.md)"
            )
        }
    }
}

/// The device named by a flag: `cpu`, `cuda` / `cuda:N` (error when unavailable) or
/// `auto`.
pub fn device_from_name(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "auto" => Ok(best_device()),
        "cuda" => cuda_device(0),
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(ordinal)) => cuda_device(ordinal),
            _ => {
                candle_core::bail!("unknown device `{other}` (expected cpu, cuda, cuda:N or auto)")
            }
        },
    }
}

/// What a device is, for reports: `cpu`, or the GPU's name (`NVIDIA H100 80GB HBM3`).
pub fn device_description(device: &Device) -> String {
    #[cfg(feature = "cuda")]
    if let Ok(cuda) = device.as_cuda_device() {
        if let Ok(name) = cuda.cuda_stream().context().name() {
            return name;
        }
    }
    device_name(device).to_string()
}

/// GPU memory in use on the device (all processes) and its total, bytes; `None` on
/// the CPU.
pub fn gpu_memory(device: &Device) -> Option<(usize, usize)> {
    #[cfg(feature = "cuda")]
    if let Ok(cuda) = device.as_cuda_device() {
        if let Ok((free, total)) = cuda.cuda_stream().context().mem_get_info() {
            return Some((total - free, total));
        }
    }
    let _ = device;
    None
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names_are_checked() {
        assert!(device_from_name("cpu").unwrap().is_cpu());
        let err = device_from_name("gpu").unwrap_err().to_string();
        assert!(err.contains("cuda:N"), "{err}");
        let err = device_from_name("cuda:x").unwrap_err().to_string();
        assert!(err.contains("unknown device `cuda:x`"), "{err}");
        if !cuda_built() {
            let err = device_from_name("cuda:1").unwrap_err().to_string();
            assert!(err.contains("without the `cuda` feature"), "{err}");
        }
    }

    #[test]
    fn a_panicking_loader_becomes_an_error() {
        let err = catch_library_panic::<()>(|| panic!("Unable to dynamically load libnccl"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("libnccl") && err.contains("LD_LIBRARY_PATH"),
            "{err}"
        );
    }
}
