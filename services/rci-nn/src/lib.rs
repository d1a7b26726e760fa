//! The libtorch side of RCI. Every model picks its device here: CUDA when a GPU is present,
//! the CPU otherwise, from the same build (the pinned torch 2.11.0 wheel carries both).

pub mod adam;
mod precision;
pub mod provenance;
pub mod rng_state;

use serde::Serialize;
use tch::{Device, Kind, Tensor};

pub use precision::{Matmul, MatmulPrecision, bf16_units};
pub use provenance::{Build, Provenance};

/// The device models run on: the first CUDA device if libtorch sees one, else the CPU.
pub fn default_device() -> Device {
    load_cuda_backend();
    keep_freed_tensor_memory();
    Device::cuda_if_available()
}

/// Keep freed CPU tensor memory in the process instead of handing it back to the kernel.
///
/// libtorch's CPU allocator is plain `malloc`, and glibc serves blocks above its mmap
/// threshold (at most 32 MiB) with `mmap` and unmaps them on free, so every update that
/// allocates a large activation (a stacked model's target pass: `[K*E, N*B, hidden]`, 390 MB
/// at K = 75) faults in and zeroes fresh pages again: `perf` showed page faults and
/// `clear_page` at 20% of a stacked update. With mmap off and the trim threshold at its maximum the
/// heap keeps those pages (2 GiB: the largest value mallopt takes); measured with `rci bench --stacked-only` on 2 cores: one default
/// run alone 23 -> 34 updates/s, a stack of 75 runs 23 -> 58 run·updates/s. The cost is a
/// resident set that stays at its peak, which is what a training process wants. Glibc only;
/// once per process.
pub fn keep_freed_tensor_memory() {
    static DONE: std::sync::Once = std::sync::Once::new();
    DONE.call_once(|| {
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        #[allow(unsafe_code)]
        // SAFETY: mallopt only changes glibc's allocation policy; it is thread-safe and
        // takes plain integers.
        unsafe {
            libc::mallopt(libc::M_MMAP_MAX, 0);
            libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX);
        }
    });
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
    /// The CPU's bf16 matrix units (`amx-bf16`, `avx512-bf16`), if any.
    pub bf16_units: Option<&'static str>,
    /// What [`MatmulPrecision::Auto`] picks on the default device.
    pub auto_matmul: Matmul,
}

pub fn torch_info() -> TorchInfo {
    let device = default_device();
    TorchInfo {
        device: format!("{device:?}"),
        cuda_devices: tch::Cuda::device_count(),
        cudnn: tch::Cuda::cudnn_is_available(),
        threads: tch::get_num_threads(),
        bf16_units: bf16_units(),
        auto_matmul: MatmulPrecision::Auto.resolve(device),
    }
}

/// Achieved GFLOP/s of an `n x n x n` matmul with `mm` operands on `device` after a warm-up:
/// the machine's ceiling against which learner throughput is judged.
pub fn matmul_gflops(n: i64, reps: usize, device: Device, mm: Matmul) -> f64 {
    let kind = match mm {
        Matmul::F32 => Kind::Float,
        Matmul::Bf16 => Kind::BFloat16,
    };
    tch::no_grad(|| {
        let a = Tensor::randn([n, n], (kind, device));
        let b = Tensor::randn([n, n], (kind, device));
        let _ = a.matmul(&b).sum(Kind::Float).double_value(&[]);
        let start = std::time::Instant::now();
        let mut acc = Tensor::zeros([n, n], (kind, device));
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
