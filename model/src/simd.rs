//! AVX-512 elementwise functions the kernels share: e^x for x <= 0 (the softmax's numerators)
//! and candle's tanh-approximation gelu; and the FMA peak probe the benchmark reports.

#[cfg(target_arch = "x86_64")]
pub mod x86 {
    use std::arch::x86_64::*;

    /// e^x for x <= 0 (16 lanes): x = n·ln2 + r, |r| <= ln2/2, e^r by Cephes' expf polynomial,
    /// scaled by 2^n; below -87.3 it flushes to 0 (libm goes subnormal), else within 2 ulp.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::excessive_precision)]
    pub fn exp_nonpositive(x: __m512) -> __m512 {
        let underflow = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, _mm512_set1_ps(-87.336_54));
        let x = _mm512_max_ps(x, _mm512_set1_ps(-87.336_54));
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)));
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_359_375), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.121_944_4e-4), r);
        let mut y = _mm512_set1_ps(1.987_569_150_0e-4);
        for c in [1.398_199_950_7e-3, 8.333_451_907_3e-3, 4.166_579_589_4e-2, 1.666_666_545_9e-1, 5.000_000_120_1e-1] {
            y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(c));
        }
        let y = _mm512_fmadd_ps(_mm512_mul_ps(y, r), r, _mm512_add_ps(r, _mm512_set1_ps(1.0)));
        _mm512_maskz_mov_ps(!underflow, _mm512_scalef_ps(y, n))
    }

    /// tanh through e^(-2|u|): (1 - e)/(1 + e) with u's sign; absolute error ~1e-7, which is
    /// what `1 + tanh` in gelu sees.
    #[target_feature(enable = "avx512f")]
    pub fn tanh(u: __m512) -> __m512 {
        let bits = _mm512_castps_si512(u);
        let sign = _mm512_and_si512(bits, _mm512_set1_epi32(i32::MIN));
        let a = _mm512_castsi512_ps(_mm512_andnot_si512(_mm512_set1_epi32(i32::MIN), bits));
        let e = exp_nonpositive(_mm512_mul_ps(a, _mm512_set1_ps(-2.0)));
        let t = _mm512_div_ps(_mm512_sub_ps(_mm512_set1_ps(1.0), e), _mm512_add_ps(_mm512_set1_ps(1.0), e));
        _mm512_castsi512_ps(_mm512_or_si512(_mm512_castps_si512(t), sign))
    }

    /// candle's `gelu`: 0.5·v·(1 + tanh(√(2/π)·v·(1 + 0.044715·v²))).
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::excessive_precision)]
    pub fn gelu(v: __m512) -> __m512 {
        let inner = _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(0.79788456080286535587989211986876373), v), _mm512_fmadd_ps(_mm512_mul_ps(v, v), _mm512_set1_ps(0.044715), _mm512_set1_ps(1.0)));
        _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(0.5), v), _mm512_add_ps(_mm512_set1_ps(1.0), tanh(inner)))
    }

    /// Sustained f32 FMA throughput of the calling thread over `iters` rounds of 12 independent
    /// zmm accumulators (enough to cover the FMA latency on two ports), in GFLOP/s.
    #[target_feature(enable = "avx512f")]
    pub fn fma_gflops(iters: usize) -> f64 {
        let mut acc = [_mm512_set1_ps(0.0); 12];
        let (a, b) = (_mm512_set1_ps(1.000001), _mm512_set1_ps(0.999999));
        let start = std::time::Instant::now();
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm512_fmadd_ps(*v, a, b);
            }
        }
        let secs = start.elapsed().as_secs_f64();
        // Keep the sums alive.
        let sink: f32 = acc.iter().map(|v| _mm512_reduce_add_ps(*v)).sum();
        std::hint::black_box(sink);
        iters as f64 * 12.0 * 32.0 / secs / 1e9
    }

    #[cfg(test)]
    mod tests {
        use std::arch::x86_64::*;

        /// f(16 lanes) over `xs`, lane by lane.
        fn lanes(xs: &[f32], f: impl Fn(__m512) -> __m512) -> Vec<f32> {
            xs.chunks(16)
                .flat_map(|chunk| {
                    let mut buf = [0f32; 16];
                    buf[..chunk.len()].copy_from_slice(chunk);
                    let mut got = [0f32; 16];
                    // SAFETY: 16-element buffers; callers checked AVX-512F.
                    unsafe { _mm512_storeu_ps(got.as_mut_ptr(), f(_mm512_loadu_ps(buf.as_ptr()))) };
                    got[..chunk.len()].to_vec()
                })
                .collect()
        }

        #[test]
        fn vector_exp_is_within_two_ulp_of_libm() {
            if !std::is_x86_feature_detected!("avx512f") {
                return;
            }
            let xs: Vec<f32> = (0..=20000).map(|i| -90.0 * i as f32 / 20000.0).chain([0.0, -1e-30, -0.5, -87.3, -88.0, f32::NEG_INFINITY]).collect();
            // SAFETY (closure): AVX-512F checked above.
            for (x, g) in xs.iter().zip(lanes(&xs, |v| unsafe { super::exp_nonpositive(v) })) {
                let want = x.exp();
                let ulp = (want.to_bits() as i64 - g.to_bits() as i64).abs();
                assert!(ulp <= 2 || (want < 1e-37 && g < 1e-37), "exp({x}) = {g}, libm {want} ({ulp} ulp)");
            }
        }

        #[test]
        fn vector_gelu_matches_the_scalar_formula() {
            if !std::is_x86_feature_detected!("avx512f") {
                return;
            }
            let xs: Vec<f32> = (-4000..=4000).map(|i| i as f32 / 400.0).chain([0.0, -0.0, 1e-6, -1e-6, 30.0, -30.0, 1e4, -1e4]).collect();
            let scalar = |v: f32| 0.5 * v * (1.0 + (0.797_884_6 * v * (1.0 + 0.044715 * v * v)).tanh());
            // SAFETY (closure): AVX-512F checked above.
            for (x, g) in xs.iter().zip(lanes(&xs, |v| unsafe { super::gelu(v) })) {
                let want = scalar(*x);
                assert!((g - want).abs() <= 2e-7 * (1.0 + want.abs()), "gelu({x}) = {g}, scalar {want}");
            }
        }
    }
}

/// The f32 FMA peak of `threads` threads running at once (AVX-512; `None` without it), GFLOP/s:
/// the compute ceiling a CPU kernel cannot pass. Two vCPUs may share one core's FMA units.
pub fn fma_peak_gflops(threads: usize) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        if !crate::small_m::kernel_is_fast() {
            return None; // no AVX-512F
        }
        // SAFETY (in each thread): AVX-512F checked above.
        let per_thread: Vec<f64> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads.max(1)).map(|_| s.spawn(|| unsafe { x86::fma_gflops(25_000_000) })).collect();
            handles.into_iter().map(|h| h.join().expect("the FMA probe does not panic")).collect()
        });
        Some(per_thread.iter().sum())
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = threads;
        None
    }
}
