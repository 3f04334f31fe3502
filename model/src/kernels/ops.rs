//! Threaded element-wise kernels for inference: candle's tanh gelu as a vector kernel, and
//! f32/bf16 conversion split over threads (candle runs both on one thread).

use candle_core::{DType, Result, Tensor};

/// gelu (tanh approximation, candle's formula) for inference: on CPU f32/bf16 a vector kernel
/// split over threads, where candle's is a scalar `tanhf` on one thread (bf16: in bf16
/// arithmetic); candle's op where a gradient will flow or elsewhere. bf16 is widened, computed
/// in f32 and rounded once. On the real-size prefill it bought x1.04 (f32) and x1.14 (bf16) on
/// an AVX2 box (`uniworld bench --kernel-ab`).
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if !crate::kernels::simd::vector_gelu_enabled()
        || x.track_op()
        || !x.device().is_cpu()
        || !matches!(x.dtype(), DType::F32 | DType::BF16)
    {
        return x.gelu();
    }
    x.apply_op1_no_bwd(&VectorGelu)
}

/// Where a custom op's contiguous input lies in its storage, or an error naming the op.
fn contiguous_offsets(layout: &candle_core::Layout, op: &str) -> Result<(usize, usize)> {
    layout.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg(format!("{op} needs a contiguous input")))
}

struct VectorGelu;

/// Elements per thread task: large enough that dispatch is noise, small enough to split a
/// frame pass's activations.
const GELU_CHUNK: usize = 1 << 14;

impl candle_core::CustomOp1 for VectorGelu {
    fn name(&self) -> &'static str {
        "vector-gelu"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use candle_core::CpuStorage;
        use rayon::prelude::*;
        let (start, end) = contiguous_offsets(layout, "vector-gelu")?;
        let out = match storage {
            CpuStorage::F32(v) => {
                let mut out = v[start..end].to_vec();
                out.par_chunks_mut(GELU_CHUNK).for_each(crate::kernels::simd::gelu_in_place);
                CpuStorage::F32(out)
            }
            CpuStorage::BF16(v) => {
                let mut out = vec![half::bf16::ZERO; end - start];
                out.par_chunks_mut(GELU_CHUNK).zip(v[start..end].par_chunks(GELU_CHUNK)).for_each(|(dst, src)| {
                    let mut wide: Vec<f32> = src.iter().map(|b| b.to_f32()).collect();
                    crate::kernels::simd::gelu_in_place(&mut wide);
                    for (d, w) in dst.iter_mut().zip(wide) {
                        *d = half::bf16::from_f32(w);
                    }
                });
                CpuStorage::BF16(out)
            }
            s => candle_core::bail!("vector-gelu: unsupported dtype {:?}", candle_core::backend::BackendStorage::dtype(s)),
        };
        Ok((out, layout.shape().clone()))
    }
}

/// `x.to_dtype(dtype)` between f32 and bf16, split across rayon's threads (candle converts
/// on one thread: a bf16 prefill on a CPU without AMX widens every weight matrix once per call,
/// `small_m::Linear`). Other dtypes, layouts and devices go to `to_dtype`.
pub fn convert(x: &Tensor, dtype: DType) -> Result<Tensor> {
    let parallel = matches!((x.dtype(), dtype), (DType::F32, DType::BF16) | (DType::BF16, DType::F32))
        && x.device().is_cpu()
        && !x.track_op()
        && x.is_contiguous();
    match parallel {
        true => x.apply_op1_no_bwd(&ParallelConvert { to: dtype }),
        false => x.to_dtype(dtype),
    }
}

struct ParallelConvert {
    to: DType,
}

/// Elements per conversion task.
const CONVERT_CHUNK: usize = 1 << 16;

impl candle_core::CustomOp1 for ParallelConvert {
    fn name(&self) -> &'static str {
        "parallel-convert"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use candle_core::CpuStorage;
        use rayon::prelude::*;
        let (start, end) = contiguous_offsets(layout, "parallel-convert")?;
        let out = match (storage, self.to) {
            // Collected in place: each element written once, no zero-fill first.
            (CpuStorage::BF16(v), DType::F32) => {
                CpuStorage::F32(v[start..end].par_iter().with_min_len(CONVERT_CHUNK).map(|s| s.to_f32()).collect())
            }
            (CpuStorage::F32(v), DType::BF16) => {
                CpuStorage::BF16(v[start..end].par_iter().with_min_len(CONVERT_CHUNK).map(|s| half::bf16::from_f32(*s)).collect())
            }
            (s, to) => {
                candle_core::bail!("parallel-convert: {:?} to {to:?} is not supported", candle_core::backend::BackendStorage::dtype(s))
            }
        };
        Ok((out, layout.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parallel_conversion_equals_candles_bit_for_bit() {
        // Several chunks and a tail; values that round up, down and to even in bf16.
        let n = 2 * CONVERT_CHUNK + 77;
        let xs: Vec<f32> = (0..n)
            .map(|i| f32::from_bits(0x3f80_0000 + (i as u32).wrapping_mul(2654435761) % 0x0100_0000) * if i % 3 == 0 { -1.0 } else { 1.0 })
            .collect();
        let x = Tensor::from_vec(xs, (n,), &candle_core::Device::Cpu).unwrap();
        let bits = |t: &Tensor| t.to_dtype(DType::F32).unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        let narrow = convert(&x, DType::BF16).unwrap();
        assert_eq!(narrow.dtype(), DType::BF16);
        assert_eq!(bits(&narrow), bits(&x.to_dtype(DType::BF16).unwrap()), "f32 -> bf16");
        let wide = convert(&narrow, DType::F32).unwrap();
        assert_eq!(wide.dtype(), DType::F32);
        assert_eq!(bits(&wide), bits(&narrow.to_dtype(DType::F32).unwrap()), "bf16 -> f32");
        // A strided view goes to candle's conversion.
        let m = x.narrow(0, 0, 64).unwrap().reshape((8, 8)).unwrap().t().unwrap();
        assert_eq!(
            bits(&convert(&m, DType::BF16).unwrap().flatten_all().unwrap()),
            bits(&m.to_dtype(DType::BF16).unwrap().flatten_all().unwrap())
        );
    }

    #[test]
    fn vector_gelu_matches_candles_gelu_in_f32_and_bf16() {
        // Odd length: several chunks and a vector tail.
        let n = 3 * GELU_CHUNK + 13;
        let xs: Vec<f32> = (0..n).map(|i| ((i * 7919) % 20001) as f32 / 1000.0 - 10.0).collect();
        let x = Tensor::from_vec(xs, (n,), &candle_core::Device::Cpu).unwrap();
        let diff = (gelu(&x).unwrap() - x.gelu().unwrap()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 5e-6, "f32: {diff}");
        let xb = x.to_dtype(DType::BF16).unwrap();
        let want = xb.to_dtype(DType::F32).unwrap().gelu().unwrap();
        let got = gelu(&xb).unwrap().to_dtype(DType::F32).unwrap();
        // One bf16 rounding of the f32 result: within 2^-8 relative.
        let rel = ((got - &want).unwrap().abs().unwrap() / (want.abs().unwrap() + 1e-3).unwrap())
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(rel <= 1.0 / 256.0, "bf16: {rel}");
    }
}
