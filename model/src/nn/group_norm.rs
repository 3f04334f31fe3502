//! GroupNorm under candle-nn's keys (`weight`, `bias`): inference and training on the project's
//! one-pass kernels (`kernels::norm`, forward and backward), with the SiLU that follows it
//! fused in where asked; what the kernels do not take on candle's GroupNorm.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Debug, Clone)]
pub struct GroupNorm {
    inner: candle_nn::GroupNorm,
    weight: Tensor,
    bias: Tensor,
    groups: usize,
    eps: f64,
}

/// GroupNorm of `channels` over `groups`, loaded from `vb` (`weight`, `bias`).
pub fn group_norm(groups: usize, channels: usize, eps: f64, vb: VarBuilder) -> Result<GroupNorm> {
    let weight = vb.get_with_hints(channels, "weight", candle_nn::Init::Const(1.))?;
    let bias = vb.get_with_hints(channels, "bias", candle_nn::Init::Const(0.))?;
    let inner = candle_nn::GroupNorm::new(weight.clone(), bias.clone(), channels, groups, eps)?;
    Ok(GroupNorm { inner, weight, bias, groups, eps })
}

impl GroupNorm {
    fn apply(&self, x: &Tensor, silu: bool) -> Result<Tensor> {
        crate::profile::timed(crate::profile::Part::GroupNorm, |_| Some(0), || self.normalize(x, silu))
    }

    fn normalize(&self, x: &Tensor, silu: bool) -> Result<Tensor> {
        use crate::kernels::norm::{group_norm, group_norm_with_grad};
        if let Some(y) = group_norm(x, self.groups, &self.weight, &self.bias, self.eps, silu)? {
            return Ok(y);
        }
        if let Some(y) = group_norm_with_grad(x, self.groups, &self.weight, &self.bias, self.eps, silu)? {
            return Ok(y);
        }
        let y = self.inner.forward(x)?;
        if silu {
            y.silu()
        } else {
            Ok(y)
        }
    }

    /// Its parameters, for a conv that normalises its own input (`Conv2d::forward_after_norm`).
    pub(crate) fn params(&self, silu: bool) -> crate::kernels::conv::GroupNormParams<'_> {
        crate::kernels::conv::GroupNormParams { groups: self.groups, gamma: &self.weight, beta: &self.bias, eps: self.eps, silu }
    }

    /// silu(GroupNorm(x)): the ResnetBlock's and the heads' `GN -> swish`.
    pub fn forward_silu(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, true)
    }
}

impl Module for GroupNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, false)
    }
}
