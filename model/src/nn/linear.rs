//! `Linear`: candle's linear layer whose forward takes the project's few-row kernel
//! (`kernels::small_m`, or AMX) where it applies, the register tiles for many rows
//! (`kernels::large_m`, the prefill's), candle's f32 gemm over widened copies for large bf16
//! products where the tiles are switched off, and candle's own gemm elsewhere. The backbone's
//! layers (`packed_linear`) hold their W packed at load for the tiles where those run, and
//! then take the tiles at every row count: at a frame pass's 30 rows that ran x1.6–1.9 faster
//! than the small-M kernel, at an action pass's 3 x1.2–1.3, at the prefill's 1521 x1.1–1.4
//! faster than packing W per call or candle's gemm (`cargo bench --bench linear`, AMD EPYC
//! Zen 5, AVX-512, 2 threads).

use crate::kernels::large_m;
use crate::kernels::large_m::PackedLinear;
use crate::kernels::ops::{convert, gelu};
use crate::kernels::small_m::{apply, kernel_applies, widens_for_gemm, MIN_WEIGHT_ELEMS};
use candle_core::{DType, Module, Result, Tensor};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// `candle_nn::Linear` whose forward takes the project's kernels where they apply; a layer
/// built by `packed_linear` may hold its W packed for the register tiles instead (`packed`),
/// with or without the plain form beside it (`plain`).
#[derive(Debug, Clone)]
pub struct Linear {
    plain: Option<candle_nn::Linear>,
    packed: Option<Arc<PackedLinear>>,
}

/// Like `candle_nn::linear`: weight `(out, in)` and bias `(out)` under `vb`.
pub fn linear(in_dim: usize, out_dim: usize, vb: candle_nn::VarBuilder) -> Result<Linear> {
    Ok(candle_nn::linear(in_dim, out_dim, vb)?.into())
}

/// `linear`, with W packed at load into the register tiles' strips where the tiles take its
/// products here (`large_m::packs`: f32, AVX-512, a real-size weight, not trained): then every
/// product of the layer, a step's few rows included, takes the tiles, and the plain W is
/// dropped (so memory does not double) unless `keep_plain_weights` asked for it. The
/// backbone's linears are built so; a layer read by column ranges (the lm_head) is not.
pub fn packed_linear(in_dim: usize, out_dim: usize, vb: candle_nn::VarBuilder) -> Result<Linear> {
    let plain = candle_nn::linear(in_dim, out_dim, vb)?;
    Ok(match PackedLinear::pack(plain.weight(), plain.bias())? {
        Some(p) => Linear { plain: KEEP_PLAIN.load(Ordering::Relaxed).then_some(plain), packed: Some(Arc::new(p)) },
        None => plain.into(),
    })
}

static KEEP_PLAIN: AtomicBool = AtomicBool::new(false);

/// Whether layers built from here on by `packed_linear` keep their plain W beside the packed
/// one (`uniworld bench --kernel-ab`, whose variants with the tiles off read the plain W; twice
/// the weights' memory). Without it such a variant unpacks W at every call.
pub fn keep_plain_weights(on: bool) {
    KEEP_PLAIN.store(on, Ordering::Relaxed);
}

impl From<candle_nn::Linear> for Linear {
    fn from(plain: candle_nn::Linear) -> Self {
        Linear { plain: Some(plain), packed: None }
    }
}

impl Linear {
    /// Whether this layer holds its W packed for the tiles.
    pub fn is_packed(&self) -> bool {
        self.packed.is_some()
    }

    /// The packed W, where the product of `x` takes it: the tiles and packed weights switched
    /// on, f32 `x` on the CPU with no gradient tracked.
    fn tiles_for(&self, x: &Tensor) -> Option<&PackedLinear> {
        let on = crate::kernels::switch::current();
        self.packed.as_deref().filter(|_| on.large_m && on.packed && x.dtype() == DType::F32 && x.device().is_cpu() && !x.track_op())
    }

    /// The plain layer: the one held, else W unpacked for this call.
    fn plain(&self) -> Result<std::borrow::Cow<'_, candle_nn::Linear>> {
        match (&self.plain, &self.packed) {
            (Some(l), _) => Ok(std::borrow::Cow::Borrowed(l)),
            (None, Some(p)) => {
                let (w, b) = p.unpacked()?;
                Ok(std::borrow::Cow::Owned(candle_nn::Linear::new(w, b)))
            }
            (None, None) => candle_core::bail!("linear layer holds no weights"),
        }
    }

    /// `(gelu)(x · Wᵀ + b)` on the path that applies (see `Route`).
    fn product(&self, x: &Tensor, with_gelu: bool) -> Result<Tensor> {
        if let Some(p) = self.tiles_for(x) {
            return p.forward(x, with_gelu);
        }
        let plain = self.plain()?;
        let (w, b) = (plain.weight(), plain.bias());
        match (route(x, w)?, with_gelu) {
            (Route::Kernel, _) => apply(x, w, b, with_gelu),
            (Route::Tiles, _) => large_m::linear(x, w, b, with_gelu),
            (Route::Widened, _) => widened_linear(x, w, b, with_gelu),
            (Route::Candle, false) => plain.forward(x),
            // The prefill's many rows: candle's gemm, then the threaded vector gelu (the small
            // presets keep candle's scalar gelu, so their shipped results keep their bits).
            (Route::Candle, true) if w.elem_count() >= MIN_WEIGHT_ELEMS => gelu(&plain.forward(x)?),
            (Route::Candle, true) => plain.forward(x)?.gelu(),
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.product(x, false)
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
        if self.tiles_for(x).is_some() {
            return self.forward(x)?.narrow(candle_core::D::Minus1, cols.start, cols.len());
        }
        let plain = self.plain()?;
        let w = plain.weight().narrow(0, cols.start, cols.len())?;
        match kernel_applies(x, &w)? {
            true => apply(x, &w, plain.bias().map(|b| b.narrow(0, cols.start, cols.len())).transpose()?.as_ref(), false),
            false => self.forward(x)?.narrow(candle_core::D::Minus1, cols.start, cols.len()),
        }
    }

    /// `gelu(x · Wᵀ + b)` (tanh approximation, candle's formula): fused into the kernel's
    /// output where it applies, so a bf16 activation is rounded once rather than per op.
    pub fn forward_gelu(&self, x: &Tensor) -> Result<Tensor> {
        self.product(x, true)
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
        let lin = Linear::from(candle_nn::Linear::new(w, Some(b)));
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
    fn a_packed_layer_gives_the_plain_layers_products_at_every_row_count() {
        let dev = candle_core::Device::Cpu;
        let (n, k) = (1100, 256);
        let w = Tensor::from_vec(values(n * k, 3), (n, k), &dev).unwrap();
        let b = Tensor::from_vec(values(n, 5), n, &dev).unwrap();
        let tensors = std::collections::HashMap::from([("weight".to_string(), w.clone()), ("bias".to_string(), b.clone())]);
        let vb = candle_nn::VarBuilder::from_tensors(tensors, DType::F32, &dev);
        let packed = packed_linear(k, n, vb.clone()).unwrap();
        assert_eq!(packed.is_packed(), large_m::packs(&w), "packed exactly where the tiles run here");
        assert!(!linear(k, n, vb).unwrap().is_packed(), "`linear` never packs");
        let plain = Linear::from(candle_nn::Linear::new(w.clone(), Some(b.clone())));
        // Without kept plain weights the layer unpacks W for a path off the tiles.
        assert_eq!(packed.plain().unwrap().weight().flatten_all().unwrap().to_vec1::<f32>().unwrap(), values(n * k, 3));
        for rows in [1usize, 3, 30, 200] {
            let x = Tensor::from_vec(values(rows * k, 9), (1, rows, k), &dev).unwrap();
            let max_diff = |a: Tensor, b: Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(max_diff(packed.forward(&x).unwrap(), plain.forward(&x).unwrap()) < 1e-3, "rows {rows}");
            assert!(max_diff(packed.forward_gelu(&x).unwrap(), plain.forward_gelu(&x).unwrap()) < 1e-3, "gelu rows {rows}");
            let cols = 100..700;
            let want = packed.forward(&x).unwrap().narrow(2, cols.start, cols.len()).unwrap();
            assert_eq!(max_diff(packed.forward_columns(&x, cols).unwrap(), want), 0.0, "columns, rows {rows}");
        }
    }

    #[test]
    fn the_linear_layer_agrees_with_candle_and_falls_back_beyond_small_m() {
        let dev = candle_core::Device::Cpu;
        let (n, k) = (1024, 256); // n·k = MIN_WEIGHT_ELEMS
        let w = Tensor::from_vec(values(n * k, 3), (n, k), &dev).unwrap();
        let b = Tensor::from_vec(values(n, 5), n, &dev).unwrap();
        let lin = Linear::from(candle_nn::Linear::new(w.clone(), Some(b.clone())));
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
        let lin = Linear::from(candle_nn::Linear::new(wb.clone(), Some(bb.clone())));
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
        let lin = Linear::from(candle_nn::Linear::new(w.clone(), Some(b.clone())));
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
