//! The libtorch side of RCI. Every model picks its device here: CUDA when a GPU is present,
//! the CPU otherwise, from the same build (the pinned torch 2.11.0 wheel carries both).

use serde::Serialize;
use tch::{Device, Kind, Tensor};

/// The device models run on: the first CUDA device if libtorch sees one, else the CPU.
pub fn default_device() -> Device {
    load_cuda_backend();
    Device::cuda_if_available()
}

/// Load libtorch_cuda once so libtorch registers its CUDA backend.
///
/// The linker's default `--as-needed` drops libtorch_cuda from our binaries (no symbol of it
/// is referenced directly) and a stable `-as-needed` link modifier does not exist yet, so
/// without this a GPU machine would silently run on the CPU. On a CPU-only machine the
/// library still loads (the CUDA driver is opened lazily) and libtorch reports no device.
pub fn load_cuda_backend() -> bool {
    static LOADED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *LOADED.get_or_init(|| {
        #[allow(unsafe_code)]
        // SAFETY: libtorch_cuda's initializers only register the CUDA backend with the
        // already-loaded libtorch of the same wheel; the handle is leaked so it never unloads.
        let lib = unsafe { libloading::Library::new("libtorch_cuda.so") };
        match lib {
            Ok(lib) => {
                std::mem::forget(lib);
                true
            }
            Err(_) => false,
        }
    })
}

/// What libtorch reports about this machine.
#[derive(Debug, Clone, Serialize)]
pub struct TorchInfo {
    pub device: String,
    pub cuda_devices: i64,
    pub cudnn: bool,
    pub threads: i32,
}

pub fn torch_info() -> TorchInfo {
    let device = default_device();
    TorchInfo {
        device: format!("{device:?}"),
        cuda_devices: tch::Cuda::device_count(),
        cudnn: tch::Cuda::cudnn_is_available(),
        threads: tch::get_num_threads(),
    }
}

/// Achieved float32 GFLOP/s of an `n x n x n` matmul on `device` after a warm-up: the
/// machine's ceiling against which learner throughput is judged.
pub fn matmul_gflops(n: i64, reps: usize, device: Device) -> f64 {
    tch::no_grad(|| {
        let a = Tensor::randn([n, n], (Kind::Float, device));
        let b = Tensor::randn([n, n], (Kind::Float, device));
        let _ = a.matmul(&b).sum(Kind::Float).double_value(&[]);
        let start = std::time::Instant::now();
        let mut acc = Tensor::zeros([n, n], (Kind::Float, device));
        for _ in 0..reps {
            acc += a.matmul(&b);
        }
        let _ = acc.sum(Kind::Float).double_value(&[]);
        let secs = start.elapsed().as_secs_f64();
        2.0 * (n as f64).powi(3) * reps as f64 / secs / 1e9
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn libtorch_loads_and_computes() {
        let t = Tensor::from_slice(&[1.0f32, 2.0, 3.0]).to_device(default_device());
        let s = (&t * &t).sum(Kind::Float).double_value(&[]);
        assert_eq!(s, 14.0);
        let info = torch_info();
        assert!(info.threads >= 1);
        // The wheel carries libtorch_cuda; it must load (found through the binary's rpath)
        // even where no GPU exists, or a GPU machine would silently fall back to the CPU.
        assert!(load_cuda_backend(), "libtorch_cuda.so could not be loaded");
    }
}
