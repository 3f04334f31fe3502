//! GroupNorm, optionally fused with the SiLU after it (the MagVIT-v2 ResnetBlock's
//! `GN -> swish`), for NCHW f32 in one threaded pass per group: the statistics (two-pass, f64
//! sums) and then affine + SiLU written once. candle's GroupNorm is a chain of single-threaded
//! ops (mean, subtract, square, mean, sqrt, divide, scale, shift), each a pass over memory with
//! its own output, and SiLU another; at 128 x 256 x 448 that held one core for ~1 s per block.

use candle_core::{backend::BackendStorage, CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// GroupNorm of `x` (B, C, …) over `groups` groups with per-channel `gamma`, `beta` and `eps`,
/// then SiLU when `silu`; `None` where this kernel does not apply (switched off, not CPU/f32,
/// gradients tracked, C not divisible by `groups`).
pub fn group_norm(x: &Tensor, groups: usize, gamma: &Tensor, beta: &Tensor, eps: f64, silu: bool) -> Result<Option<Tensor>> {
    let c = if x.rank() >= 2 { x.dim(1)? } else { 0 };
    let applies = crate::kernels::switch::current().conv
        && [x, gamma, beta].iter().all(|t| t.dtype() == DType::F32 && t.device().is_cpu() && !t.track_op())
        && x.rank() >= 3
        && groups > 0
        && c % groups == 0
        && gamma.dims() == [c]
        && beta.dims() == [c];
    if !applies {
        return Ok(None);
    }
    let op = GroupNorm { groups, gamma: gamma.to_vec1()?, beta: beta.to_vec1()?, eps, silu };
    x.contiguous()?.apply_op1_no_bwd(&op).map(Some)
}

struct GroupNorm {
    groups: usize,
    gamma: Vec<f32>,
    beta: Vec<f32>,
    eps: f64,
    silu: bool,
}

impl CustomOp1 for GroupNorm {
    fn name(&self) -> &'static str {
        "group-norm-silu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(x) = s else { candle_core::bail!("group norm kernel: f32 expected, got {:?}", s.dtype()) };
        let dims = l.shape().dims();
        let (c, plane) = (dims[1], dims[2..].iter().product::<usize>());
        let x = &x[l.start_offset()..l.start_offset() + l.shape().elem_count()];
        let per_group = c / self.groups;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(per_group * plane).zip(x.par_chunks(per_group * plane)).enumerate().for_each(|(bg, (o, xs))| {
            let n = xs.len() as f64;
            let mean = lane_sum(xs, |v| v) / n;
            let m = mean as f32;
            let var = lane_sum(xs, |v| (v - m) * (v - m)) / n;
            let inv = 1.0 / (var + self.eps).sqrt();
            let c0 = (bg % self.groups) * per_group;
            for (ci, (oc, xc)) in o.chunks_mut(plane).zip(xs.chunks(plane)).enumerate() {
                // y = (x − mean)·inv·γ + β = x·a + b
                let a = (inv * self.gamma[c0 + ci] as f64) as f32;
                let b = (self.beta[c0 + ci] as f64 - mean * inv * self.gamma[c0 + ci] as f64) as f32;
                for (y, &v) in oc.iter_mut().zip(xc) {
                    *y = v * a + b;
                }
                if self.silu {
                    crate::kernels::simd::silu_in_place(oc);
                }
            }
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// Σ f(x): in 16 f32 lanes over blocks of 1024 (so the loop vectorises), the blocks' sums in
/// f64 (so a group of ~10^6 values keeps its digits).
fn lane_sum(xs: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    xs.chunks(1024)
        .map(|block| {
            let mut acc = [0f32; 16];
            let mut lanes = block.chunks_exact(16);
            for v in &mut lanes {
                for l in 0..16 {
                    acc[l] += f(v[l]);
                }
            }
            let tail: f32 = lanes.remainder().iter().map(|&v| f(v)).sum();
            acc.iter().map(|&a| a as f64).sum::<f64>() + tail as f64
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Module};

    #[test]
    fn matches_candles_group_norm_and_silu() {
        let dev = Device::Cpu;
        for (b, c, h, w, groups) in [(2, 64, 9, 13, 32), (1, 32, 16, 28, 32), (1, 96, 5, 7, 32), (3, 8, 4, 4, 4)] {
            let x = (Tensor::randn(0f32, 2.0, (b, c, h, w), &dev).unwrap() + 0.7).unwrap();
            let gamma = Tensor::randn(1f32, 0.3, c, &dev).unwrap();
            let beta = Tensor::randn(0f32, 0.3, c, &dev).unwrap();
            let gn = candle_nn::GroupNorm::new(gamma.clone(), beta.clone(), c, groups, 1e-6).unwrap();
            let want = gn.forward(&x).unwrap();
            for silu in [false, true] {
                let want = if silu { want.silu().unwrap() } else { want.clone() };
                let got = group_norm(&x, groups, &gamma, &beta, 1e-6, silu).unwrap().expect("kernel applies");
                let err = (got - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
                assert!(err < 2e-5, "{b}x{c}x{h}x{w} / {groups} silu {silu}: max error {err}");
            }
        }
    }
}
