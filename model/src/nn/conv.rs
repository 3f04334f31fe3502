//! 2-D convolution under candle-nn's key names (`weight`, `bias`): inference takes the
//! project's im2col-band kernel (`kernels::conv`), training (a gradient to flow) and the
//! shapes it does not take stay on candle's conv2d.

use candle_core::{Module, Result, Tensor};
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

    fn on_kernel(&self, x: &Tensor, residual: Option<&Tensor>) -> Result<Option<Tensor>> {
        let cfg = self.inner.config();
        if cfg.dilation != 1 || cfg.groups != 1 || self.inner.weight().track_op() {
            return Ok(None);
        }
        crate::kernels::conv::conv2d(x, self.inner.weight(), self.inner.bias(), residual, cfg.stride, cfg.padding)
    }

    /// conv(x) + `residual` (a skip connection), the sum formed as the output accumulates.
    pub fn forward_plus(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        match self.on_kernel(x, Some(residual))? {
            Some(y) => Ok(y),
            None => self.inner.forward(x)? + residual,
        }
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self.on_kernel(x, None)? {
            Some(y) => Ok(y),
            None => self.inner.forward(x),
        }
    }
}
