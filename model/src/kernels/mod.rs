//! The CPU kernels behind the model's hot paths, on candle's storage with half and rayon only:
//! `small_m` (the step loop's few-row matmuls, AVX-512 / AVX2), `large_m` (the prefill's, on
//! the register tiles of `tiles`, which the convolutions share), `amx` (bf16 on the tile unit),
//! `attention` (fused softmax attention), `ops` (threaded gelu and dtype conversion), `conv`
//! (the tokenizer's convolutions as im2col bands over gemm, with their backward), `norm` (its
//! GroupNorm + SiLU in one pass, with its backward), `simd`
//! (the vector ISAs they are written over), `epilogue` (bias + gelu on each output) and
//! `switch` (which of them run).
//!
//! Every `unsafe fn` here has one precondition, that the CPU has the instruction set its
//! `#[target_feature]` names (`simd::vector_isas` decides that once), so none repeats it in a
//! `# Safety` section; register-block loops index their accumulators by position on purpose.
#![allow(clippy::missing_safety_doc, clippy::needless_range_loop)]

/// `CustomOp2` and `CustomOp3` for an op whose third operand is optional (a bias, a residual):
/// both forward to its `run(xs, xl, ws, wl, Option<(&CpuStorage, &Layout)>)`.
macro_rules! optional_third_operand {
    ($op:ty, $name2:literal, $name3:literal) => {
        impl candle_core::CustomOp2 for $op {
            fn name(&self) -> &'static str {
                $name2
            }

            fn cpu_fwd(
                &self,
                xs: &candle_core::CpuStorage,
                xl: &candle_core::Layout,
                ws: &candle_core::CpuStorage,
                wl: &candle_core::Layout,
            ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
                self.run(xs, xl, ws, wl, None)
            }
        }

        impl candle_core::CustomOp3 for $op {
            fn name(&self) -> &'static str {
                $name3
            }

            fn cpu_fwd(
                &self,
                xs: &candle_core::CpuStorage,
                xl: &candle_core::Layout,
                ws: &candle_core::CpuStorage,
                wl: &candle_core::Layout,
                ts: &candle_core::CpuStorage,
                tl: &candle_core::Layout,
            ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
                self.run(xs, xl, ws, wl, Some((ts, tl)))
            }
        }
    };
}

/// Whether `w` (N, K) is a weight a linear kernel here reads as it lies: a contiguous matrix on
/// the CPU, no gradient tracked, of at least `small_m::MIN_WEIGHT_ELEMS` values (smaller ones
/// stay on candle's gemm: see there).
fn linear_weight_fits(w: &candle_core::Tensor) -> bool {
    w.elem_count() >= small_m::MIN_WEIGHT_ELEMS && w.device().is_cpu() && !w.track_op() && w.is_contiguous() && w.rank() == 2
}

/// Whether `x` (…, K) and `w` (N, K) are operands a linear kernel here reads as they lie: `w`
/// as `linear_weight_fits` says and of K columns, `x` contiguous on the CPU with no gradient
/// tracked.
fn linear_operands_fit(x: &candle_core::Tensor, w: &candle_core::Tensor, k: usize) -> candle_core::Result<bool> {
    Ok(linear_weight_fits(w) && x.device().is_cpu() && !x.track_op() && x.is_contiguous() && w.dim(1)? == k)
}

/// A linear custom op (`x` rows · Wᵀ, with or without a bias as its third operand) over `x`
/// (…, K) flattened to rows, reshaped back to (…, N).
fn rows_through<Op: candle_core::CustomOp2 + candle_core::CustomOp3>(
    x: &candle_core::Tensor,
    w: &candle_core::Tensor,
    bias: Option<&candle_core::Tensor>,
    op: &Op,
) -> candle_core::Result<candle_core::Tensor> {
    let k = x.dim(candle_core::D::Minus1)?;
    let mut out_dims = x.dims().to_vec();
    *out_dims.last_mut().expect("rank >= 1") = w.dim(0)?;
    let x2 = x.reshape((x.elem_count() / k.max(1), k))?;
    match bias {
        Some(b) => x2.apply_op3_no_bwd(w, &b.contiguous()?, op)?,
        None => x2.apply_op2_no_bwd(w, op)?,
    }
    .reshape(out_dims)
}

/// The f32 contents of a contiguous operand of `kernel`'s custom op (`what` names the operand
/// in the error).
fn contiguous_f32<'a>(s: &'a candle_core::CpuStorage, l: &candle_core::Layout, kernel: &str, what: &str) -> candle_core::Result<&'a [f32]> {
    use candle_core::backend::BackendStorage;
    match s {
        candle_core::CpuStorage::F32(v) if l.is_contiguous() => Ok(&v[l.start_offset()..l.start_offset() + l.shape().elem_count()]),
        candle_core::CpuStorage::F32(_) => candle_core::bail!("{kernel} kernel: contiguous {what} expected"),
        _ => candle_core::bail!("{kernel} kernel: f32 {what} expected, got {:?}", s.dtype()),
    }
}

pub mod amx;
pub mod attention;
pub mod conv;
pub mod epilogue;
pub mod large_m;
pub mod norm;
pub mod ops;
pub mod simd;
pub mod small_m;
pub mod switch;
mod tiles;

pub use switch::Kernels;
