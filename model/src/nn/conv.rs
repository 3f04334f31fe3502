//! 2-D convolution under candle-nn's key names (`weight`, `bias`): inference and training both
//! take the project's im2col-band kernels (`kernels::conv`; in training the residual is a
//! candle add so its gradient flows); the shapes they do not take stay on candle's conv2d.

use crate::kernels::conv::ConvSpec;
use crate::nn::GroupNorm;
use crate::profile::{self, Part};
use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Conv2dConfig, VarBuilder};

#[derive(Debug, Clone)]
pub struct Conv2d {
    inner: candle_nn::Conv2d,
}

/// A (cout, cin, k, k) convolution with a bias, loaded from `vb` (`weight`, `bias`).
pub fn conv2d(cin: usize, cout: usize, k: usize, cfg: Conv2dConfig, vb: VarBuilder) -> Result<Conv2d> {
    Ok(Conv2d { inner: candle_nn::conv2d(cin, cout, k, cfg, vb)? })
}

impl Conv2d {
    pub fn weight(&self) -> &Tensor {
        self.inner.weight()
    }

    /// The convolution of `x` upsampled `upsample` times (nearest) and zero-padded `pad_after`
    /// at the bottom and right beyond the layer's own padding, plus `residual`: on the kernel
    /// without forming the upsampled or padded input, else on candle's ops.
    fn run(&self, x: &Tensor, pad_after: usize, upsample: usize, residual: Option<&Tensor>) -> Result<Tensor> {
        let (part, flops_per_value) = self.profiled_as(upsample)?;
        let flops = |y: &Result<Tensor>| Some(y.as_ref().map_or(0, |y| flops_per_value * y.elem_count() as u64));
        profile::timed(part, flops, || self.convolve(x, pad_after, upsample, residual))
    }

    /// The profile's kind for this conv over an input upsampled `upsample` times, and its FLOPs
    /// per output value (c_in·kh·kw multiply-adds, two FLOPs each).
    fn profiled_as(&self, upsample: usize) -> Result<(Part, u64)> {
        let (_, c_in, kh, kw) = self.inner.weight().dims4()?;
        Ok((Part::of_conv((kh, kw), self.inner.config().stride, upsample), (2 * c_in * kh * kw) as u64))
    }

    fn convolve(&self, x: &Tensor, pad_after: usize, upsample: usize, residual: Option<&Tensor>) -> Result<Tensor> {
        let cfg = self.inner.config();
        let (w, bias) = (self.inner.weight(), self.inner.bias());
        if cfg.dilation == 1 && cfg.groups == 1 {
            let spec = ConvSpec { stride: cfg.stride, padding: cfg.padding, pad_after, upsample };
            if let Some(y) = crate::kernels::conv::conv2d(x, w, bias, residual, spec)? {
                return Ok(y);
            }
            if let Some(y) = crate::kernels::conv::conv2d_with_grad(x, w, bias, spec)? {
                return match residual {
                    Some(r) => y + r,
                    None => Ok(y),
                };
            }
        }
        let x = if upsample > 1 {
            let (_, _, h, w) = x.dims4()?;
            x.upsample_nearest2d(upsample * h, upsample * w)?
        } else {
            x.clone()
        };
        let x = if pad_after > 0 { x.pad_with_zeros(D::Minus1, 0, pad_after)?.pad_with_zeros(D::Minus2, 0, pad_after)? } else { x };
        let y = self.inner.forward(&x)?;
        match residual {
            Some(r) => y + r,
            None => Ok(y),
        }
    }

    /// conv(silu(norm(x))) (+ `residual`): the ResnetBlock's `GN -> swish -> conv`, on the
    /// kernels without forming the normalised tensor (the same values bit for bit), else as the
    /// two layers one after the other.
    pub fn forward_after_norm(&self, x: &Tensor, norm: &GroupNorm, residual: Option<&Tensor>) -> Result<Tensor> {
        let cfg = self.inner.config();
        if cfg.dilation == 1 && cfg.groups == 1 {
            let (part, flops_per_value) = self.profiled_as(1)?;
            // Not counted where the fused kernel did not apply (the fallback below counts its layers).
            let flops = |y: &Result<Option<Tensor>>| match y {
                Ok(None) => None,
                Ok(Some(y)) => Some(flops_per_value * y.elem_count() as u64),
                Err(_) => Some(0),
            };
            let spec = ConvSpec::new(cfg.stride, cfg.padding);
            let fused = profile::timed(part, flops, || {
                crate::kernels::conv::conv2d_after_group_norm(x, &norm.params(true), self.inner.weight(), self.inner.bias(), residual, spec)
            })?;
            if let Some(y) = fused {
                return Ok(y);
            }
        }
        self.run(&norm.forward_silu(x)?, 0, 1, residual)
    }

    /// conv(x) + `residual` (a skip connection), the sum formed as the output accumulates.
    pub fn forward_plus(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        self.run(x, 0, 1, Some(residual))
    }

    /// conv of `x` zero-padded by `n` at the bottom and right (MagVIT's Downsample).
    pub fn forward_padded_after(&self, x: &Tensor, n: usize) -> Result<Tensor> {
        self.run(x, n, 1, None)
    }

    /// conv of `x` upsampled `factor` times by nearest neighbour (MagVIT's Upsample).
    pub fn forward_upsampled(&self, x: &Tensor, factor: usize) -> Result<Tensor> {
        self.run(x, 0, factor, None)
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.run(x, 0, 1, None)
    }
}
