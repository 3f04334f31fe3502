//! Ops that pick candle's fused CPU kernels for inference and a differentiable composition of
//! basic ops when a gradient will flow (the fused custom ops have no backward pass).

pub mod conv;
pub mod group_norm;
pub mod linear;

pub use crate::kernels::ops::{convert, gelu};
pub use conv::{conv2d, Conv2d};
pub use group_norm::{group_norm, GroupNorm};
pub use linear::{linear, Linear};

use candle_core::{DType, Result, Tensor, D};

/// LayerNorm over the last dimension (same keys as candle's: `weight`, `bias`).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    inner: candle_nn::LayerNorm,
    eps: f64,
}

pub fn layer_norm(size: usize, eps: f64, vb: candle_nn::VarBuilder) -> Result<LayerNorm> {
    Ok(LayerNorm { inner: candle_nn::layer_norm(size, eps, vb)?, eps })
}

impl candle_core::Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let w = self.inner.weight();
        if !(x.track_op() || w.track_op()) {
            return self.inner.forward(x);
        }
        let dtype = x.dtype();
        let x = x.to_dtype(DType::F32)?;
        let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centred.broadcast_div(&(var + self.eps)?.sqrt()?)?.to_dtype(dtype)?.broadcast_mul(w)?;
        match self.inner.bias() {
            Some(b) => normed.broadcast_add(b),
            None => Ok(normed),
        }
    }
}

/// Softmax over the last dimension.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

/// Rotate-half RoPE on (B, heads, T, dim).
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        candle_nn::rotary_emb::rope_slow(x, cos, sin)
    } else {
        candle_nn::rotary_emb::rope(x, cos, sin)
    }
}
