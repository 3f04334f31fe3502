//! Fused attention for the step loop's incremental passes: `softmax(q·kᵀ·scale)·v` per head over
//! the whole KV cache (no mask: a frame or action pass may attend to every cached key), f32.
//!
//! Why: a 30-row frame pass over a ~1.7 k-token cache is 32 heads x 24 layers of two small
//! products (30x64·64x1700 and 30x1700·1700x64). Through candle each is a packed gemm call plus
//! a scalar-`exp` softmax over a materialised score tensor; profiled, that was ~18 % (gemm) +
//! ~7 % (`expf`) of a bf16 step. Here one task per head keeps its scores in a reused buffer
//! (key-major, 16 queries per vector), exponentiates 16 lanes at once and accumulates `p·v`
//! with 6 queries x (head_dim / 16) accumulators, reading K and V in place from the cache's
//! strided view.

use candle_core::{backend::BackendStorage, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Process-wide switch, for benchmarking against candle's path in one run.
static ENABLED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

pub fn set_enabled(on: bool) {
    ENABLED.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// `softmax(q·kᵀ·scale)·v` for q (B, H, T, D) and k, v (B, H, L, D) in f32, or `None` where
/// the kernel does not apply (switched off, no AVX-512F, gradients tracked, not CPU/f32,
/// head_dim not one of 16/32/48/64, or k/v rows not contiguous).
pub fn cached_attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f32) -> Result<Option<Tensor>> {
    let applies = ENABLED.load(std::sync::atomic::Ordering::Relaxed)
        && avx512()
        && [q, k, v].iter().all(|t| t.dtype() == DType::F32 && t.device().is_cpu() && !t.track_op() && t.rank() == 4)
        && matches!(q.dim(3)?, 16 | 32 | 48 | 64)
        && k.dims() == v.dims()
        && k.dim(3)? == q.dim(3)?
        && k.dims()[..2] == q.dims()[..2]
        && k.dim(2)? > 0
        && k.layout().stride()[3] == 1
        && v.layout().stride()[3] == 1;
    if !applies {
        return Ok(None);
    }
    let q = q.contiguous()?;
    q.apply_op3_no_bwd(k, v, &FusedAttention { scale }).map(Some)
}

fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| is_x86_feature_detected!("avx512f"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

struct FusedAttention {
    scale: f32,
}

/// Where head (b, h) of a (B, H, L, D) layout starts, and its row stride.
fn head_view(l: &Layout, b: usize, h: usize) -> (usize, usize) {
    let s = l.stride();
    (l.start_offset() + b * s[0] + h * s[1], s[2])
}

impl CustomOp3 for FusedAttention {
    fn name(&self) -> &'static str {
        "fused-cached-attention"
    }

    fn cpu_fwd(&self, qs: &CpuStorage, ql: &Layout, ks: &CpuStorage, kl: &Layout, vs: &CpuStorage, vl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(q), CpuStorage::F32(k), CpuStorage::F32(v)) = (qs, ks, vs) else {
            candle_core::bail!("fused attention: f32 q, k, v expected, got {:?}, {:?}, {:?}", qs.dtype(), ks.dtype(), vs.dtype());
        };
        let (b, h, t, d) = ql.shape().dims4()?;
        let len = kl.shape().dims()[2];
        let q = &q[ql.start_offset()..];
        let mut out = vec![0f32; b * h * t * d];
        out.par_chunks_mut(t * d).enumerate().for_each_init(Vec::new, |scores, (bh, o)| {
            let (bi, hi) = (bh / h, bh % h);
            let (k0, ks) = head_view(kl, bi, hi);
            let (v0, vs) = head_view(vl, bi, hi);
            let head = Head { q: &q[bh * t * d..(bh + 1) * t * d], k: &k[k0..], k_stride: ks, v: &v[v0..], v_stride: vs, t, len, d, scale: self.scale };
            // SAFETY: `cached_attention` checked AVX-512F and d in {16, 32, 48, 64}; every index
            // is within the (t, d) query block and the (len, d) strided key/value views.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                x86::head(&head, scores, o)
            };
        });
        Ok((CpuStorage::F32(out), Shape::from((b, h, t, d))))
    }
}

/// One head's operands: q (t, d) contiguous; k and v rows `j` at `j * stride`.
#[derive(Clone, Copy)]
struct Head<'a> {
    q: &'a [f32],
    k: &'a [f32],
    k_stride: usize,
    v: &'a [f32],
    v_stride: usize,
    t: usize,
    len: usize,
    d: usize,
    scale: f32,
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Head;
    use crate::simd::x86::exp_nonpositive;
    use std::arch::x86_64::*;

    /// Keys per score block (4 keys x `QV` query vectors of accumulators) and queries per
    /// output block (6 x d/16 accumulators).
    const KB: usize = 4;
    const QO: usize = 6;

    /// Scores are kept transposed, sᵀ[j][i] (key-major, queries padded to `lanes`): a key's
    /// score against 16 queries is one FMA per channel with the key's channel broadcast against
    /// the pre-scaled, transposed queries, so no key is ever transposed, and the softmax runs
    /// down the key axis with each lane a query (no horizontal reductions).
    #[target_feature(enable = "avx512f")]
    pub unsafe fn head(hd: &Head, scores: &mut Vec<f32>, out: &mut [f32]) {
        match hd.t.div_ceil(16) {
            1 => head_for::<1>(hd, scores, out),
            _ => {
                // Query groups of 32: scores and outputs per group.
                for i0 in (0..hd.t).step_by(32) {
                    let t = (hd.t - i0).min(32);
                    let sub = Head { q: &hd.q[i0 * hd.d..(i0 + t) * hd.d], t, ..*hd };
                    head_for::<2>(&sub, scores, &mut out[i0 * hd.d..(i0 + t) * hd.d]);
                }
            }
        }
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn head_for<const QV: usize>(hd: &Head, scores: &mut Vec<f32>, out: &mut [f32]) {
        let (t, len, d) = (hd.t, hd.len, hd.d);
        let lanes = QV * 16;
        // qt[c][i] = q[i][c] · scale, zero for padding queries.
        let mut qt = [0f32; 64 * 32];
        for i in 0..t {
            for c in 0..d {
                qt[c * lanes + i] = hd.q[i * d + c] * hd.scale;
            }
        }
        scores.clear();
        scores.resize(len * lanes, 0.0);
        let s = scores.as_mut_ptr();
        let mut j = 0;
        while j < len {
            let n = (len - j).min(KB);
            let mut acc = [[_mm512_setzero_ps(); QV]; KB];
            for c in 0..d {
                let qv: [__m512; QV] = std::array::from_fn(|v| _mm512_loadu_ps(qt.as_ptr().add(c * lanes + v * 16)));
                for (u, a) in acc.iter_mut().enumerate().take(n) {
                    let kc = _mm512_set1_ps(*hd.k.get_unchecked((j + u) * hd.k_stride + c));
                    for v in 0..QV {
                        a[v] = _mm512_fmadd_ps(qv[v], kc, a[v]);
                    }
                }
            }
            for (u, a) in acc.iter().enumerate().take(n) {
                for (v, av) in a.iter().enumerate() {
                    _mm512_storeu_ps(s.add((j + u) * lanes + v * 16), *av);
                }
            }
            j += n;
        }
        // Softmax numerators down the key axis, each lane one query.
        let mut mx = [_mm512_set1_ps(f32::NEG_INFINITY); QV];
        for j in 0..len {
            for (v, m) in mx.iter_mut().enumerate() {
                *m = _mm512_max_ps(*m, _mm512_loadu_ps(s.add(j * lanes + v * 16)));
            }
        }
        let mut sum = [_mm512_setzero_ps(); QV];
        for j in 0..len {
            for v in 0..QV {
                let p = exp_nonpositive(_mm512_sub_ps(_mm512_loadu_ps(s.add(j * lanes + v * 16)), mx[v]));
                _mm512_storeu_ps(s.add(j * lanes + v * 16), p);
                sum[v] = _mm512_add_ps(sum[v], p);
            }
        }
        let mut inv_sum = [0f32; 32];
        for (v, sv) in sum.iter().enumerate() {
            _mm512_storeu_ps(inv_sum.as_mut_ptr().add(v * 16), _mm512_div_ps(_mm512_set1_ps(1.0), *sv));
        }
        match d / 16 {
            1 => weighted_values::<1>(hd, scores, lanes, &inv_sum, out),
            2 => weighted_values::<2>(hd, scores, lanes, &inv_sum, out),
            3 => weighted_values::<3>(hd, scores, lanes, &inv_sum, out),
            _ => weighted_values::<4>(hd, scores, lanes, &inv_sum, out),
        }
    }

    /// out[i] = Σ_j p[j][i] · v[j] / Σ_j p[j][i], 6 queries at a time over every key.
    #[target_feature(enable = "avx512f")]
    unsafe fn weighted_values<const NV: usize>(hd: &Head, p: &[f32], lanes: usize, inv_sum: &[f32], out: &mut [f32]) {
        let d = NV * 16;
        for i0 in (0..hd.t).step_by(QO) {
            let m = (hd.t - i0).min(QO);
            let mut acc = [[_mm512_setzero_ps(); NV]; QO];
            for j in 0..hd.len {
                let vr = hd.v.as_ptr().add(j * hd.v_stride);
                let vv: [__m512; NV] = std::array::from_fn(|n| _mm512_loadu_ps(vr.add(n * 16)));
                for (i, a) in acc.iter_mut().enumerate().take(m) {
                    let w = _mm512_set1_ps(*p.get_unchecked(j * lanes + i0 + i));
                    for n in 0..NV {
                        a[n] = _mm512_fmadd_ps(w, vv[n], a[n]);
                    }
                }
            }
            for (i, a) in acc.iter().enumerate().take(m) {
                let s = _mm512_set1_ps(inv_sum[i0 + i]);
                for (n, an) in a.iter().enumerate() {
                    _mm512_storeu_ps(out.as_mut_ptr().add((i0 + i) * d + n * 16), _mm512_mul_ps(*an, s));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, D};

    /// candle's path: softmax(q·kᵀ·scale)·v.
    fn reference(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64) -> Tensor {
        let s = (q.matmul(&k.t().unwrap()).unwrap() * scale).unwrap();
        candle_nn::ops::softmax_last_dim(&s).unwrap().matmul(v).unwrap()
    }

    #[test]
    fn matches_candle_on_strided_cache_views_and_edge_shapes() {
        if !avx512() {
            return;
        }
        let dev = Device::Cpu;
        for &(b, h, t, len, d) in &[(1, 2, 1, 1, 16), (2, 3, 3, 15, 32), (1, 4, 7, 16, 48), (1, 2, 30, 17, 64), (2, 2, 9, 100, 64), (1, 32, 30, 1755, 64), (1, 3, 6, 257, 32), (1, 2, 40, 33, 64), (1, 1, 64, 50, 16)] {
            let q = Tensor::randn(0f32, 1.0, (b, h, t, d), &dev).unwrap();
            // K and V as the KV cache returns them: the first `len` rows of a longer buffer.
            let k = Tensor::randn(0f32, 1.0, (b, h, len + 5, d), &dev).unwrap().narrow(2, 0, len).unwrap();
            let v = Tensor::randn(0f32, 1.0, (b, h, len + 5, d), &dev).unwrap().narrow(2, 0, len).unwrap();
            let scale = 3.0 / (d as f64).sqrt(); // peaky rows too
            let got = cached_attention(&q, &k, &v, scale as f32).unwrap().expect("the kernel applies");
            let want = reference(&q, &k, &v, scale);
            let err = (got - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(D::Minus1).unwrap().to_scalar::<f32>().unwrap();
            assert!(err < 2e-5, "(b {b}, h {h}, t {t}, len {len}, d {d}): max |diff| {err}");
        }
    }

    #[test]
    fn huge_scores_stay_finite_and_other_shapes_fall_back() {
        if !avx512() {
            return;
        }
        let dev = Device::Cpu;
        let q = (Tensor::randn(0f32, 1.0, (1, 1, 4, 16), &dev).unwrap() * 1e3).unwrap();
        let k = Tensor::randn(0f32, 1.0, (1, 1, 40, 16), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (1, 1, 40, 16), &dev).unwrap();
        let got = cached_attention(&q, &k, &v, 1.0).unwrap().unwrap();
        let want = reference(&q, &k, &v, 1.0);
        let err = (got - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(D::Minus1).unwrap().to_scalar::<f32>().unwrap();
        assert!(err < 1e-4, "one-hot rows: {err}");
        let odd = Tensor::zeros((1, 1, 2, 24), DType::F32, &dev).unwrap();
        assert!(cached_attention(&odd, &odd, &odd, 1.0).unwrap().is_none(), "head_dim 24 is left to candle");
        let half = q.to_dtype(DType::BF16).unwrap();
        assert!(cached_attention(&half, &half, &half, 1.0).unwrap().is_none(), "bf16 is left to candle");
    }
}
