//! `Linear`: candle's linear layer whose forward takes the project's few-row kernel
//! (`kernels::small_m`, or AMX) where it applies, the register tiles for many rows
//! (`kernels::large_m`, the prefill's), candle's f32 gemm over widened copies for large bf16
//! products where the tiles are switched off, and candle's own gemm elsewhere.

use crate::kernels::large_m;
use crate::kernels::ops::{convert, gelu};
use crate::kernels::small_m::{apply, kernel_applies, widens_for_gemm, MIN_WEIGHT_ELEMS};
use candle_core::{DType, Module, Result, Tensor};

/// `candle_nn::Linear` whose forward takes the small-M kernel when it applies.
#[derive(Debug, Clone)]
pub struct Linear {
    inner: candle_nn::Linear,
}

/// Like `candle_nn::linear`: weight `(out, in)` and bias `(out)` under `vb`.
pub fn linear(in_dim: usize, out_dim: usize, vb: candle_nn::VarBuilder) -> Result<Linear> {
    Ok(Linear { inner: candle_nn::linear(in_dim, out_dim, vb)? })
}

impl Linear {
    pub fn weight(&self) -> &Tensor {
        self.inner.weight()
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match route(x, self.inner.weight())? {
            Route::Kernel => apply(x, self.inner.weight(), self.inner.bias(), false),
            Route::Tiles => large_m::linear(x, self.inner.weight(), self.inner.bias(), false),
            Route::Widened => widened_linear(x, self.inner.weight(), self.inner.bias(), false),
            Route::Candle => self.inner.forward(x),
        }
    }
}

/// Where `Linear` computes `x · Wᵀ`.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Route {
    /// The small-M kernel (or AMX): `kernel_applies`.
    Kernel,
    /// The register tiles for many rows: `large_m::applies`.
    Tiles,
    /// Candle's f32 gemm over widened bf16 copies: `widens_for_gemm`.
    Widened,
    Candle,
}

fn route(x: &Tensor, w: &Tensor) -> Result<Route> {
    Ok(match kernel_applies(x, w)? {
        true => Route::Kernel,
        false if large_m::applies(x, w)? => Route::Tiles,
        false if widens_for_gemm(x, w) => Route::Widened,
        false => Route::Candle,
    })
}

/// `(gelu)(x · Wᵀ + b)` in f32 on candle's gemm, over f32 copies of `x`, W and b, rounded to
/// `x`'s dtype once at the end (what `Linear` runs where `widens_for_gemm`).
pub fn widened_linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, with_gelu: bool) -> Result<Tensor> {
    let widen = |t: &Tensor| convert(t, DType::F32);
    let bias = bias.map(widen).transpose()?;
    let y = candle_nn::Linear::new(widen(w)?, bias).forward(&widen(&x.contiguous()?)?)?;
    let y = if with_gelu { gelu(&y)? } else { y };
    convert(&y, x.dtype())
}

/// Whether `Linear` takes `x · Wᵀ` through `widened_linear` here (for reports).
pub fn widens(x: &Tensor, w: &Tensor) -> Result<bool> {
    Ok(route(x, w)? == Route::Widened)
}

/// Whether `Linear` takes `x · Wᵀ` through the kernel (or AMX) here (for reports and tests).
pub fn takes(x: &Tensor, w: &Tensor) -> Result<bool> {
    kernel_applies(x, w)
}

impl Linear {
    /// Output columns `cols` of `forward(x)`. Where the kernel takes the product, only those
    /// rows of W are read and multiplied (a frame pass needs the 8192 image-code logits of the
    /// lm_head's 66 690 rows); elsewhere the whole product is narrowed, so results computed on
    /// candle's gemm (the small presets') keep their bits.
    pub fn forward_columns(&self, x: &Tensor, cols: std::ops::Range<usize>) -> Result<Tensor> {
        let w = self.inner.weight().narrow(0, cols.start, cols.len())?;
        match kernel_applies(x, &w)? {
            true => apply(x, &w, self.inner.bias().map(|b| b.narrow(0, cols.start, cols.len())).transpose()?.as_ref(), false),
            false => self.forward(x)?.narrow(candle_core::D::Minus1, cols.start, cols.len()),
        }
    }

    /// `gelu(x · Wᵀ + b)` (tanh approximation, candle's formula): fused into the kernel's
    /// output where it applies, so a bf16 activation is rounded once rather than per op.
    pub fn forward_gelu(&self, x: &Tensor) -> Result<Tensor> {
        match route(x, self.inner.weight())? {
            Route::Kernel => apply(x, self.inner.weight(), self.inner.bias(), true),
            Route::Tiles => large_m::linear(x, self.inner.weight(), self.inner.bias(), true),
            Route::Widened => widened_linear(x, self.inner.weight(), self.inner.bias(), true),
            // The prefill's many rows: candle's gemm, then the threaded vector gelu (the small
            // presets keep candle's scalar gelu, so their shipped results keep their bits).
            Route::Candle if self.inner.weight().elem_count() >= MIN_WEIGHT_ELEMS => gelu(&self.inner.forward(x)?),
            Route::Candle => self.inner.forward(x)?.gelu(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len).map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 2001) as f32 / 1000.0 - 1.0).collect()
    }

    #[test]
    fn output_columns_are_those_of_the_whole_product() {
        let dev = candle_core::Device::Cpu;
        let (n, k) = (2048, 256);
        let w = Tensor::from_vec(values(n * k, 3), (n, k), &dev).unwrap();
        let b = Tensor::from_vec(values(n, 5), n, &dev).unwrap();
        let lin = Linear { inner: candle_nn::Linear::new(w, Some(b)) };
        // 1024 columns: a weight the kernel takes (both forms by row count); 16: candle's gemm.
        for (cols, rows) in [(512..1536, 30), (512..1536, 3), (100..116, 30)] {
            let x = Tensor::from_vec(values(rows * k, 9), (1, rows, k), &dev).unwrap();
            let got = lin.forward_columns(&x, cols.clone()).unwrap();
            let want = lin.forward(&x).unwrap().narrow(2, cols.start, cols.len()).unwrap();
            assert_eq!(got.dims(), want.dims());
            // Each output is the same sum over K whichever rows of W are around it.
            let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert_eq!(diff, 0.0, "columns {cols:?}, {rows} rows");
        }
    }

    #[test]
    fn the_linear_layer_agrees_with_candle_and_falls_back_beyond_small_m() {
        let dev = candle_core::Device::Cpu;
        let (n, k) = (1024, 256); // n·k = MIN_WEIGHT_ELEMS
        let w = Tensor::from_vec(values(n * k, 3), (n, k), &dev).unwrap();
        let b = Tensor::from_vec(values(n, 5), n, &dev).unwrap();
        let lin = Linear { inner: candle_nn::Linear::new(w.clone(), Some(b.clone())) };
        for rows in [1usize, 3, crate::kernels::small_m::SMALL_M_MAX_F32 + 1] {
            let x = Tensor::from_vec(values(2 * rows * k, 9), (2, rows, k), &dev).unwrap();
            let want = candle_nn::Linear::new(w.clone(), Some(b.clone())).forward(&x).unwrap();
            assert_eq!(
                takes(&x, &w).unwrap(),
                crate::kernels::small_m::kernel_is_fast() && 2 * rows <= crate::kernels::small_m::SMALL_M_MAX_F32,
                "rows {rows}"
            );
            let diff = (lin.forward(&x).unwrap() - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-3, "rows {rows}: {diff}");
            // gelu fused into the output = candle's gelu of the output.
            let diff = (lin.forward_gelu(&x).unwrap() - want.gelu().unwrap())
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(diff < 1e-3, "gelu rows {rows}: {diff}");
        }
        // bf16: the AMX path where the CPU has it (at any row count, a prefill's too), else
        // the vector kernel up to crate::kernels::small_m::SMALL_M_MAX_BF16 rows; either way candle's bf16 result within
        // bf16 rounding.
        let (wb, bb) = (w.to_dtype(DType::BF16).unwrap(), b.to_dtype(DType::BF16).unwrap());
        let lin = Linear { inner: candle_nn::Linear::new(wb.clone(), Some(bb.clone())) };
        for rows in [1usize, 30, 100] {
            let x = Tensor::from_vec(values(rows * k, 11), (1, rows, k), &dev).unwrap().to_dtype(DType::BF16).unwrap();
            let want = candle_nn::Linear::new(wb.clone(), Some(bb.clone())).forward(&x).unwrap().to_dtype(DType::F32).unwrap();
            let uses = takes(&x, &wb).unwrap();
            assert_eq!(
                uses,
                crate::kernels::small_m::kernel_is_fast()
                    && (rows <= crate::kernels::small_m::SMALL_M_MAX_BF16 || crate::kernels::amx::available()),
                "bf16 rows {rows}"
            );
            let got = lin.forward(&x).unwrap().to_dtype(DType::F32).unwrap();
            let scale = want.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff <= 1e-2 * scale, "bf16 rows {rows}: {diff} (scale {scale})");
        }
        let small = w.narrow(0, 0, n / 2).unwrap();
        assert!(!takes(&Tensor::zeros((3, k), DType::F32, &dev).unwrap(), &small).unwrap(), "a small weight stays on candle's gemm");
    }

    #[test]
    fn bf16_beyond_the_kernels_rows_runs_in_f32_on_widened_copies() {
        let dev = candle_core::Device::Cpu;
        let (n, k, rows) = (1024, 256, 40);
        let w = Tensor::from_vec(values(n * k, 3), (n, k), &dev).unwrap().to_dtype(DType::BF16).unwrap();
        let b = Tensor::from_vec(values(n, 5), n, &dev).unwrap().to_dtype(DType::BF16).unwrap();
        let x = Tensor::from_vec(values(2 * rows * k, 9), (2, rows, k), &dev).unwrap().to_dtype(DType::BF16).unwrap();
        let lin = Linear { inner: candle_nn::Linear::new(w.clone(), Some(b.clone())) };
        let widened = widens(&x, &w).unwrap();
        assert_eq!(widened, crate::kernels::switch::current().small_m && !crate::kernels::amx::available());
        assert!(
            !widens(&x.narrow(1, 0, 3).unwrap().contiguous().unwrap(), &w).unwrap() || !crate::kernels::small_m::kernel_is_fast(),
            "the kernel's rows stay on the kernel"
        );
        assert!(!widens(&x, &w.narrow(0, 0, n / 2).unwrap()).unwrap(), "a small weight stays on candle's bf16 gemm");
        assert!(!widens(&x.to_dtype(DType::F32).unwrap(), &w.to_dtype(DType::F32).unwrap()).unwrap(), "f32 is not widened");
        if !widened {
            return;
        }
        // Bit for bit: the f32 linear (and gelu) of the widened values, rounded to bf16 once.
        let f32_of = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
        let wide = candle_nn::Linear::new(f32_of(&w), Some(f32_of(&b))).forward(&f32_of(&x)).unwrap();
        let bits = |t: Tensor| f32_of(&t).flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(lin.forward(&x).unwrap()), bits(wide.to_dtype(DType::BF16).unwrap()));
        assert_eq!(bits(lin.forward_gelu(&x).unwrap()), bits(crate::kernels::ops::gelu(&wide).unwrap().to_dtype(DType::BF16).unwrap()));
    }
}
