//! Matmul operand precision: f32, or bf16 operands on the CPU's matrix units.
//!
//! The master weights, the gradients that reach them and the optimizer state stay f32; only
//! a matmul's operands are rounded to bf16 (8 bits of mantissa). oneDNN accumulates the
//! products in f32 and rounds the result to bf16 once, as it comes out; it is widened back to
//! f32 at once, and biases, activations and losses are f32. This is what
//! `torch.autocast("cpu", torch.bfloat16)` does for `linear`/`bmm`. Autograd runs through the
//! casts, so the backward matmuls get bf16 operands too and hand f32 gradients to the weights.
//!
//! Why: on a CPU with AMX-BF16 a bf16 GEMM is 3-5x an f32 one at the paper's layer sizes
//! (256-750 wide), and nothing at 64 wide, where the update is bound by memory traffic
//! (measured with PyTorch 2.11 on this project's 2-core machine; `rci bench` has the figures).

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// What a config asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MatmulPrecision {
    /// bf16 where the CPU has bf16 matrix units ([`bf16_units`]) and the model runs on the
    /// CPU, f32 elsewhere (CUDA included, where cuBLAS' f32 path is exact and fast enough).
    Auto,
    /// f32 operands everywhere: bit-exact with OSRL's PyTorch update. The default.
    #[default]
    F32,
    /// bf16 operands even without matrix units (slow without them; for tests).
    Bf16,
}

/// What a model runs with, once resolved for a device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Matmul {
    #[default]
    F32,
    Bf16,
}

impl MatmulPrecision {
    pub fn resolve(self, device: Device) -> Matmul {
        match self {
            Self::F32 => Matmul::F32,
            Self::Bf16 => Matmul::Bf16,
            Self::Auto if device == Device::Cpu && bf16_units().is_some() => Matmul::Bf16,
            Self::Auto => Matmul::F32,
        }
    }
}

/// The CPU's bf16 matrix units, if any: `"amx-bf16"` or `"avx512-bf16"` (Linux reads
/// `/proc/cpuinfo`; elsewhere none is assumed).
pub fn bf16_units() -> Option<&'static str> {
    static UNITS: std::sync::OnceLock<Option<&'static str>> = std::sync::OnceLock::new();
    *UNITS.get_or_init(|| {
        let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
        let flags = info
            .lines()
            .find(|l| l.starts_with("flags"))?
            .split_whitespace()
            .collect::<Vec<_>>();
        if flags.contains(&"amx_bf16") {
            Some("amx-bf16")
        } else if flags.contains(&"avx512_bf16") {
            Some("avx512-bf16")
        } else {
            None
        }
    })
}

fn bf16(t: &Tensor) -> Tensor {
    t.to_kind(Kind::BFloat16)
}

impl Matmul {
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
        }
    }

    /// `x @ w^T + b` for a PyTorch-layout weight `w: [out, in]`.
    pub fn linear(self, x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
        match self {
            Self::F32 => x.linear(w, Some(b)),
            Self::Bf16 => {
                bf16(x)
                    .linear::<Tensor>(&bf16(w), None)
                    .to_kind(Kind::Float)
                    + b
            }
        }
    }

    /// `b + x @ w` batched: `x: [E, M, in]`, `w: [E, in, out]`, `b: [E, 1, out]`.
    pub fn baddbmm(self, b: &Tensor, x: &Tensor, w: &Tensor) -> Tensor {
        match self {
            Self::F32 => b.baddbmm(x, w, 1.0, 1.0),
            Self::Bf16 => bf16(x).bmm(&bf16(w)).to_kind(Kind::Float) + b,
        }
    }

    /// `b + x @ w`: `x: [M, in]`, `w: [in, out]`, `b: [1, out]` or `[out]`.
    pub fn addmm(self, b: &Tensor, x: &Tensor, w: &Tensor) -> Tensor {
        match self {
            Self::F32 => b.addmm(x, w),
            Self::Bf16 => bf16(x).mm(&bf16(w)).to_kind(Kind::Float) + b,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_is_f32_to_bf16_rounding_and_keeps_f32_gradients() {
        let x = Tensor::randn([64, 96], (Kind::Float, Device::Cpu));
        let w = Tensor::randn([32, 96], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let b = Tensor::randn([32], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let exact = Matmul::F32.linear(&x, &w, &b);
        let low = Matmul::Bf16.linear(&x, &w, &b);
        assert_eq!(low.kind(), Kind::Float);
        // bf16 keeps 8 mantissa bits: a 96-term dot product of N(0,1) terms is off by about
        // 2^-8 * sqrt(96) * its terms' size, far below 1 and far above f32's error.
        let err = (&low - &exact).abs().max().double_value(&[]);
        assert!(err > 1e-4 && err < 0.5, "bf16 error {err}");
        low.sum(Kind::Float).backward();
        assert_eq!(w.grad().kind(), Kind::Float);
        assert_eq!(b.grad().kind(), Kind::Float);
        // The batched forms agree with the plain one.
        let wt = w.detach().transpose(0, 1);
        let mm = Matmul::Bf16.addmm(&b.detach(), &x, &wt);
        let bmm = Matmul::Bf16.baddbmm(
            &b.detach().view([1, 1, 32]),
            &x.unsqueeze(0),
            &wt.unsqueeze(0),
        );
        assert!((&mm - low.detach()).abs().max().double_value(&[]) < 1e-6);
        assert!((bmm.squeeze_dim(0) - mm).abs().max().double_value(&[]) < 1e-6);
        assert_eq!(MatmulPrecision::F32.resolve(Device::Cpu), Matmul::F32);
        assert_eq!(MatmulPrecision::Bf16.resolve(Device::Cpu), Matmul::Bf16);
        assert_eq!(MatmulPrecision::Auto.resolve(Device::Cuda(0)), Matmul::F32);
    }
}
