//! What the vector kernels share: the x86 ISAs they are written over (`isa`), AVX-512
//! elementwise functions (e^x for x <= 0, the softmax's numerators, and candle's
//! tanh-approximation gelu), and the FMA peak probe the benchmark reports.

/// The vector ISAs the kernels are compiled for (`isa`'s implementations).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VectorIsa {
    Avx512,
    Avx2,
}

impl VectorIsa {
    pub fn name(self) -> &'static str {
        match self {
            VectorIsa::Avx512 => "avx512",
            VectorIsa::Avx2 => "avx2",
        }
    }
}

/// Those of the ISAs this CPU has, widest first (empty: the vector kernels never run); detected
/// once, since the kernels ask on every call.
pub fn vector_isas() -> &'static [VectorIsa] {
    static FOUND: std::sync::OnceLock<Vec<VectorIsa>> = std::sync::OnceLock::new();
    FOUND.get_or_init(|| {
        let mut out = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            if isa::Avx512::available() {
                out.push(VectorIsa::Avx512);
            }
            if isa::Avx2::available() {
                out.push(VectorIsa::Avx2);
            }
        }
        out
    })
}

/// The x86 vector ISAs the kernels are written over, behind one trait so that a kernel is
/// written once and compiled per ISA: its body and these methods are `#[inline(always)]` and
/// inline into a `#[target_feature]` entry point, where the intrinsics compile for its features.
#[cfg(target_arch = "x86_64")]
pub mod isa {
    use std::arch::x86_64::*;

    /// One register of f32 lanes (and one of i32 lanes) and the operations on it.
    pub trait Isa {
        type V: Copy;
        type I: Copy;
        const LANES: usize;
        unsafe fn zero() -> Self::V;
        unsafe fn splat(v: f32) -> Self::V;
        unsafe fn load(p: *const f32) -> Self::V;
        unsafe fn store(p: *mut f32, v: Self::V);
        /// Lanes `from..to` of the vector at `p`, the others 0; only those lanes' floats are
        /// read, so `p` itself may lie outside the allocation (form it with wrapping arithmetic).
        unsafe fn load_lanes(p: *const f32, from: usize, to: usize) -> Self::V;
        /// Stores lanes `from..to` of `v` at `p` + lane, and nothing else (`p` as in `load_lanes`).
        unsafe fn store_lanes(p: *mut f32, v: Self::V, from: usize, to: usize);
        unsafe fn load_i32(p: *const i32) -> Self::I;
        /// a·b + c
        unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        /// c - a·b
        unsafe fn fnmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn div(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn round(a: Self::V) -> Self::V;
        /// 2^n for integral n in -126..=127 (a normal float).
        unsafe fn pow2(n: Self::V) -> Self::V;
        /// `x` where `a >= bound`, 0 where `a < bound`.
        unsafe fn zero_below(a: Self::V, bound: Self::V, x: Self::V) -> Self::V;
        /// `x` in the lanes where `j < limits`, `fill` in the others.
        unsafe fn keep_before(j: i32, limits: Self::I, x: Self::V, fill: Self::V) -> Self::V;
        /// The sum of the lanes.
        unsafe fn sum(v: Self::V) -> f32;
        /// |a|
        unsafe fn abs(a: Self::V) -> Self::V;
        /// |mag| with the sign bit of `sign`.
        unsafe fn copy_sign(mag: Self::V, sign: Self::V) -> Self::V;
    }

    /// e^x for x <= 0: x = n·ln2 + r, |r| <= ln2/2, e^r by Cephes' expf polynomial, scaled by
    /// 2^n; below -87.3 it flushes to 0 (libm goes subnormal), else within 2 ulp.
    #[inline(always)]
    #[allow(clippy::excessive_precision)]
    pub unsafe fn exp_nonpositive<I: Isa>(x: I::V) -> I::V {
        let low = I::splat(-87.336_54);
        let xc = I::max(x, low);
        let n = I::round(I::mul(xc, I::splat(std::f32::consts::LOG2_E)));
        let r = I::fnmadd(n, I::splat(0.693_359_375), xc);
        let r = I::fnmadd(n, I::splat(-2.121_944_4e-4), r);
        let mut y = I::splat(1.987_569_150_0e-4);
        for c in [1.398_199_950_7e-3, 8.333_451_907_3e-3, 4.166_579_589_4e-2, 1.666_666_545_9e-1, 5.000_000_120_1e-1] {
            y = I::fmadd(y, r, I::splat(c));
        }
        let y = I::fmadd(I::mul(y, r), r, I::add(r, I::splat(1.0)));
        I::zero_below(x, low, I::mul(y, I::pow2(n)))
    }

    /// tanh through e^(-2|u|): (1 - e)/(1 + e) with u's sign; absolute error ~1e-7, which is
    /// what `1 + tanh` in gelu sees.
    #[inline(always)]
    pub unsafe fn tanh<I: Isa>(u: I::V) -> I::V {
        let e = exp_nonpositive::<I>(I::mul(I::abs(u), I::splat(-2.0)));
        let one = I::splat(1.0);
        I::copy_sign(I::div(I::sub(one, e), I::add(one, e)), u)
    }

    /// candle's `gelu`: 0.5·v·(1 + tanh(√(2/π)·v·(1 + 0.044715·v²))).
    #[inline(always)]
    #[allow(clippy::excessive_precision)]
    pub unsafe fn gelu<I: Isa>(v: I::V) -> I::V {
        let inner =
            I::mul(I::mul(I::splat(0.79788456080286535587989211986876373), v), I::fmadd(I::mul(v, v), I::splat(0.044715), I::splat(1.0)));
        I::mul(I::mul(I::splat(0.5), v), I::add(I::splat(1.0), tanh::<I>(inner)))
    }

    /// SiLU v·σ(v) with e = e^(−|v|) (so e^x only sees x <= 0): σ(v) = 1/(1 + e) for v >= 0,
    /// e/(1 + e) below, written as ((v >= 0 ? 1 − e : 0) + e)/(1 + e) so the small tail keeps
    /// its digits; within a few ulp of v / (1 + e^(−v)).
    #[inline(always)]
    pub unsafe fn silu<I: Isa>(v: I::V) -> I::V {
        I::mul(v, sigmoid::<I>(v))
    }

    /// σ(v) = 1/(1 + e^(−v)), as `silu` writes it.
    #[inline(always)]
    unsafe fn sigmoid<I: Isa>(v: I::V) -> I::V {
        let one = I::splat(1.0);
        let e = exp_nonpositive::<I>(I::mul(I::abs(v), I::splat(-1.0)));
        let numerator = I::add(I::zero_below(v, I::splat(0.0), I::sub(one, e)), e);
        I::div(numerator, I::add(one, e))
    }

    /// SiLU's derivative d(v·σ(v))/dv = σ(v)·(1 + v·(1 − σ(v))).
    #[inline(always)]
    pub unsafe fn silu_derivative<I: Isa>(v: I::V) -> I::V {
        let s = sigmoid::<I>(v);
        I::mul(s, I::fmadd(v, I::sub(I::splat(1.0), s), I::splat(1.0)))
    }

    /// An activation applied a vector at a time. A trait rather than a closure: a closure does
    /// not inherit its caller's `#[target_feature]`, and its intrinsics then stay calls.
    pub trait Activation {
        unsafe fn apply<I: Isa>(v: I::V) -> I::V;
    }

    pub struct Gelu;
    impl Activation for Gelu {
        #[inline(always)]
        unsafe fn apply<I: Isa>(v: I::V) -> I::V {
            gelu::<I>(v)
        }
    }

    pub struct Silu;
    impl Activation for Silu {
        #[inline(always)]
        unsafe fn apply<I: Isa>(v: I::V) -> I::V {
            silu::<I>(v)
        }
    }

    pub struct SiluDerivative;
    impl Activation for SiluDerivative {
        #[inline(always)]
        unsafe fn apply<I: Isa>(v: I::V) -> I::V {
            silu_derivative::<I>(v)
        }
    }

    /// `A` over a slice in place, a vector at a time (the tail through a padded vector).
    #[inline(always)]
    pub unsafe fn map_slice<I: Isa, A: Activation>(xs: &mut [f32]) {
        let mut chunks = xs.chunks_exact_mut(I::LANES);
        for c in &mut chunks {
            I::store(c.as_mut_ptr(), A::apply::<I>(I::load(c.as_ptr())));
        }
        let tail = chunks.into_remainder();
        if !tail.is_empty() {
            let mut buf = [0f32; 16];
            buf[..tail.len()].copy_from_slice(tail);
            I::store(buf.as_mut_ptr(), A::apply::<I>(I::load(buf.as_ptr())));
            let n = tail.len();
            tail.copy_from_slice(&buf[..n]);
        }
    }

    /// The mask of lanes `from..to` of 16.
    #[inline(always)]
    fn lane_mask16(from: usize, to: usize) -> __mmask16 {
        debug_assert!(from <= to && to <= 16);
        (((1u32 << to) - 1) & !((1u32 << from) - 1)) as __mmask16
    }

    /// The mask of lanes `from..to` of 8: all bits set in those lanes.
    #[inline(always)]
    unsafe fn lane_mask8(from: usize, to: usize) -> __m256i {
        debug_assert!(from <= to && to <= 8);
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let at_or_after = _mm256_cmpgt_epi32(lane, _mm256_set1_epi32(from as i32 - 1));
        _mm256_and_si256(at_or_after, _mm256_cmpgt_epi32(_mm256_set1_epi32(to as i32), lane))
    }

    /// AVX-512F: 16 lanes, 32 zmm registers.
    pub struct Avx512;
    impl Avx512 {
        pub fn available() -> bool {
            is_x86_feature_detected!("avx512f")
        }
    }
    impl Isa for Avx512 {
        type V = __m512;
        type I = __m512i;
        const LANES: usize = 16;
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m512) {
            _mm512_storeu_ps(p, v)
        }
        #[inline(always)]
        unsafe fn load_lanes(p: *const f32, from: usize, to: usize) -> __m512 {
            _mm512_maskz_loadu_ps(lane_mask16(from, to), p)
        }
        #[inline(always)]
        unsafe fn store_lanes(p: *mut f32, v: __m512, from: usize, to: usize) {
            _mm512_mask_storeu_ps(p, lane_mask16(from, to), v)
        }
        #[inline(always)]
        unsafe fn load_i32(p: *const i32) -> __m512i {
            _mm512_loadu_si512(p as *const _)
        }
        #[inline(always)]
        unsafe fn fnmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
            _mm512_fnmadd_ps(a, b, c)
        }
        #[inline(always)]
        unsafe fn add(a: __m512, b: __m512) -> __m512 {
            _mm512_add_ps(a, b)
        }
        #[inline(always)]
        unsafe fn sub(a: __m512, b: __m512) -> __m512 {
            _mm512_sub_ps(a, b)
        }
        #[inline(always)]
        unsafe fn mul(a: __m512, b: __m512) -> __m512 {
            _mm512_mul_ps(a, b)
        }
        #[inline(always)]
        unsafe fn div(a: __m512, b: __m512) -> __m512 {
            _mm512_div_ps(a, b)
        }
        #[inline(always)]
        unsafe fn max(a: __m512, b: __m512) -> __m512 {
            _mm512_max_ps(a, b)
        }
        #[inline(always)]
        unsafe fn round(a: __m512) -> __m512 {
            _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(a)
        }
        #[inline(always)]
        unsafe fn pow2(n: __m512) -> __m512 {
            _mm512_scalef_ps(_mm512_set1_ps(1.0), n)
        }
        #[inline(always)]
        unsafe fn zero_below(a: __m512, bound: __m512, x: __m512) -> __m512 {
            _mm512_maskz_mov_ps(!_mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, bound), x)
        }
        #[inline(always)]
        unsafe fn keep_before(j: i32, limits: __m512i, x: __m512, fill: __m512) -> __m512 {
            _mm512_mask_mov_ps(fill, _mm512_cmplt_epi32_mask(_mm512_set1_epi32(j), limits), x)
        }
        #[inline(always)]
        unsafe fn zero() -> __m512 {
            _mm512_setzero_ps()
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> __m512 {
            _mm512_set1_ps(v)
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m512 {
            _mm512_loadu_ps(p)
        }
        #[inline(always)]
        unsafe fn fmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
            _mm512_fmadd_ps(a, b, c)
        }
        #[inline(always)]
        unsafe fn sum(v: __m512) -> f32 {
            _mm512_reduce_add_ps(v)
        }
        #[inline(always)]
        unsafe fn abs(a: __m512) -> __m512 {
            _mm512_castsi512_ps(_mm512_andnot_si512(_mm512_set1_epi32(i32::MIN), _mm512_castps_si512(a)))
        }
        #[inline(always)]
        unsafe fn copy_sign(mag: __m512, sign: __m512) -> __m512 {
            let s = _mm512_and_si512(_mm512_castps_si512(sign), _mm512_set1_epi32(i32::MIN));
            _mm512_castsi512_ps(_mm512_or_si512(_mm512_castps_si512(Self::abs(mag)), s))
        }
    }

    /// AVX2 with FMA: 8 lanes, 16 ymm registers.
    pub struct Avx2;
    impl Avx2 {
        pub fn available() -> bool {
            is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
        }
    }
    impl Isa for Avx2 {
        type V = __m256;
        type I = __m256i;
        const LANES: usize = 8;
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m256) {
            _mm256_storeu_ps(p, v)
        }
        #[inline(always)]
        unsafe fn load_lanes(p: *const f32, from: usize, to: usize) -> __m256 {
            _mm256_maskload_ps(p, lane_mask8(from, to))
        }
        #[inline(always)]
        unsafe fn store_lanes(p: *mut f32, v: __m256, from: usize, to: usize) {
            _mm256_maskstore_ps(p, lane_mask8(from, to), v)
        }
        #[inline(always)]
        unsafe fn load_i32(p: *const i32) -> __m256i {
            _mm256_loadu_si256(p as *const __m256i)
        }
        #[inline(always)]
        unsafe fn fnmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
            _mm256_fnmadd_ps(a, b, c)
        }
        #[inline(always)]
        unsafe fn add(a: __m256, b: __m256) -> __m256 {
            _mm256_add_ps(a, b)
        }
        #[inline(always)]
        unsafe fn sub(a: __m256, b: __m256) -> __m256 {
            _mm256_sub_ps(a, b)
        }
        #[inline(always)]
        unsafe fn mul(a: __m256, b: __m256) -> __m256 {
            _mm256_mul_ps(a, b)
        }
        #[inline(always)]
        unsafe fn div(a: __m256, b: __m256) -> __m256 {
            _mm256_div_ps(a, b)
        }
        #[inline(always)]
        unsafe fn max(a: __m256, b: __m256) -> __m256 {
            _mm256_max_ps(a, b)
        }
        #[inline(always)]
        unsafe fn round(a: __m256) -> __m256 {
            _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(a)
        }
        #[inline(always)]
        unsafe fn pow2(n: __m256) -> __m256 {
            _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127))))
        }
        #[inline(always)]
        unsafe fn zero_below(a: __m256, bound: __m256, x: __m256) -> __m256 {
            _mm256_andnot_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(a, bound), x)
        }
        #[inline(always)]
        unsafe fn keep_before(j: i32, limits: __m256i, x: __m256, fill: __m256) -> __m256 {
            _mm256_blendv_ps(fill, x, _mm256_castsi256_ps(_mm256_cmpgt_epi32(limits, _mm256_set1_epi32(j))))
        }
        #[inline(always)]
        unsafe fn zero() -> __m256 {
            _mm256_setzero_ps()
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> __m256 {
            _mm256_set1_ps(v)
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m256 {
            _mm256_loadu_ps(p)
        }
        #[inline(always)]
        unsafe fn fmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
            _mm256_fmadd_ps(a, b, c)
        }
        #[inline(always)]
        unsafe fn sum(v: __m256) -> f32 {
            let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
            let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
            _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps::<1>(s, s)))
        }
        #[inline(always)]
        unsafe fn abs(a: __m256) -> __m256 {
            _mm256_andnot_ps(_mm256_set1_ps(-0.0), a)
        }
        #[inline(always)]
        unsafe fn copy_sign(mag: __m256, sign: __m256) -> __m256 {
            _mm256_or_ps(Self::abs(mag), _mm256_and_ps(sign, _mm256_set1_ps(-0.0)))
        }
    }

    /// Sustained f32 FMA throughput of the calling thread over `iters` rounds of 12 independent
    /// accumulators (enough to cover the FMA latency on two ports), in GFLOP/s.
    #[inline(always)]
    unsafe fn fma_gflops<I: Isa>(iters: usize) -> f64 {
        let mut acc = [I::zero(); 12];
        let (a, b) = (I::splat(1.000001), I::splat(0.999999));
        let start = std::time::Instant::now();
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = I::fmadd(*v, a, b);
            }
        }
        let secs = start.elapsed().as_secs_f64();
        // Keep the sums alive.
        let sink: f32 = acc.iter().map(|v| I::sum(*v)).sum();
        std::hint::black_box(sink);
        iters as f64 * 12.0 * 2.0 * I::LANES as f64 / secs / 1e9
    }

    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn fma_gflops_avx512(iters: usize) -> f64 {
        fma_gflops::<Avx512>(iters)
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fma_gflops_avx2(iters: usize) -> f64 {
        fma_gflops::<Avx2>(iters)
    }
}

#[cfg(target_arch = "x86_64")]
pub mod x86 {
    use std::arch::x86_64::*;

    /// e^x for x <= 0, 16 lanes (`isa::exp_nonpositive`).
    #[target_feature(enable = "avx512f")]
    pub fn exp_nonpositive(x: __m512) -> __m512 {
        // SAFETY: AVX-512F is enabled for this function.
        unsafe { super::isa::exp_nonpositive::<super::isa::Avx512>(x) }
    }

    /// candle's `gelu`, 16 lanes (`isa::gelu`).
    #[target_feature(enable = "avx512f")]
    pub fn gelu(v: __m512) -> __m512 {
        // SAFETY: AVX-512F is enabled for this function.
        unsafe { super::isa::gelu::<super::isa::Avx512>(v) }
    }

    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn map_slice_avx512<A: super::isa::Activation>(xs: &mut [f32]) {
        super::isa::map_slice::<super::isa::Avx512, A>(xs)
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn map_slice_avx2<A: super::isa::Activation>(xs: &mut [f32]) {
        super::isa::map_slice::<super::isa::Avx2, A>(xs)
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod isa_tests {
    use super::isa::*;

    /// e^x over `xs`, a vector at a time.
    unsafe fn exp_lanes<I: Isa>(xs: &[f32]) -> Vec<f32> {
        xs.chunks(I::LANES)
            .flat_map(|chunk| {
                let mut buf = [0f32; 16];
                buf[..chunk.len()].copy_from_slice(chunk);
                let mut got = [0f32; 16];
                I::store(got.as_mut_ptr(), exp_nonpositive::<I>(I::load(buf.as_ptr())));
                got[..chunk.len()].to_vec()
            })
            .collect()
    }

    /// For every lane range of one vector: what `load_lanes` reads and what `store_lanes`
    /// writes through a vector address `from` floats before the first lane touched, inside a
    /// buffer guarded by sentinels on both sides (a masked-out lane read or written shows).
    unsafe fn lane_ranges<I: Isa>() -> Result<(), String> {
        let n = I::LANES;
        for from in 0..=n {
            for to in from..=n {
                let src: Vec<f32> = (0..to - from).map(|i| 1.0 + i as f32).collect();
                let loaded = I::load_lanes(src.as_ptr().wrapping_sub(from), from, to);
                let mut got = [f32::NAN; 16];
                I::store(got.as_mut_ptr(), loaded);
                let want: Vec<f32> = (0..n).map(|l| if (from..to).contains(&l) { src[l - from] } else { 0.0 }).collect();
                if got[..n] != want[..] {
                    return Err(format!("load_lanes({from}, {to}) read {:?}, want {want:?}", &got[..n]));
                }
                let mut dst = vec![-7.0f32; to - from + 2];
                I::store_lanes(dst.as_mut_ptr().add(1).wrapping_sub(from), I::splat(3.0), from, to);
                let want: Vec<f32> = (0..dst.len()).map(|i| if i == 0 || i == dst.len() - 1 { -7.0 } else { 3.0 }).collect();
                if dst != want {
                    return Err(format!("store_lanes({from}, {to}) wrote {dst:?}"));
                }
            }
        }
        Ok(())
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn lane_ranges_avx512() -> Result<(), String> {
        lane_ranges::<Avx512>()
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn lane_ranges_avx2() -> Result<(), String> {
        lane_ranges::<Avx2>()
    }

    #[test]
    fn masked_lanes_read_and_write_only_their_range_on_every_isa() {
        for &isa in super::vector_isas() {
            // SAFETY: each variant runs only where its ISA is present.
            let r = match isa {
                super::VectorIsa::Avx512 => unsafe { lane_ranges_avx512() },
                super::VectorIsa::Avx2 => unsafe { lane_ranges_avx2() },
            };
            assert_eq!(r, Ok(()), "{isa:?}");
        }
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn exp_avx512(xs: &[f32]) -> Vec<f32> {
        exp_lanes::<Avx512>(xs)
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn exp_avx2(xs: &[f32]) -> Vec<f32> {
        exp_lanes::<Avx2>(xs)
    }

    /// `A` on every ISA here against `want`, within `tol` relative (of 1 + |want|).
    fn activation_matches<A: Activation>(xs: &[f32], want: impl Fn(f32) -> f32, tol: f32, name: &str) {
        for &isa in super::vector_isas() {
            let mut got = xs.to_vec();
            super::map_on::<A>(isa, &mut got);
            for (x, g) in xs.iter().zip(got) {
                let w = want(*x);
                assert!((g - w).abs() <= tol * (1.0 + w.abs()), "{isa:?}: {name}({x}) = {g}, expected {w}");
            }
        }
    }

    #[test]
    fn vector_gelu_matches_the_scalar_formula_on_every_isa() {
        // A length that leaves a tail on both ISAs.
        let xs: Vec<f32> = (-4000..=4000).map(|i| i as f32 / 400.0).chain([0.0, -0.0, 1e-6, -1e-6, 30.0, -30.0, 1e4, -1e4]).collect();
        activation_matches::<Gelu>(&xs, super::scalar_gelu, 2e-7, "gelu");
    }

    #[test]
    fn vector_silu_matches_the_formula_on_every_isa() {
        let xs: Vec<f32> = (-4000..=4000).map(|i| i as f32 / 200.0).chain([0.0, -0.0, 1e-6, -1e-6, 90.0, -90.0, 1e4, -1e4]).collect();
        activation_matches::<Silu>(&xs, |x| (x as f64 / (1.0 + (-x as f64).exp())) as f32, 4e-7, "silu");
    }

    #[test]
    fn vector_silu_derivative_matches_the_formula_on_every_isa() {
        let xs: Vec<f32> = (-4000..=4000).map(|i| i as f32 / 200.0).chain([0.0, -0.0, 1e-6, -1e-6, 90.0, -90.0, 1e4, -1e4]).collect();
        let want = |x: f32| {
            let (x, s) = (x as f64, 1.0 / (1.0 + (-x as f64).exp()));
            (s * (1.0 + x * (1.0 - s))) as f32
        };
        activation_matches::<SiluDerivative>(&xs, want, 1e-6, "silu'");
    }

    #[test]
    fn vector_exp_is_within_two_ulp_of_libm_on_every_isa() {
        let xs: Vec<f32> =
            (0..=20000).map(|i| -90.0 * i as f32 / 20000.0).chain([0.0, -1e-30, -0.5, -87.3, -88.0, f32::NEG_INFINITY]).collect();
        for &isa in super::vector_isas() {
            // SAFETY: each variant runs only where its ISA is present.
            let got = match isa {
                super::VectorIsa::Avx512 => unsafe { exp_avx512(&xs) },
                super::VectorIsa::Avx2 => unsafe { exp_avx2(&xs) },
            };
            for (x, g) in xs.iter().zip(got) {
                let want = x.exp();
                let ulp = (want.to_bits() as i64 - g.to_bits() as i64).abs();
                assert!(ulp <= 2 || (want < 1e-37 && g < 1e-37), "{isa:?}: exp({x}) = {g}, libm {want} ({ulp} ulp)");
            }
        }
    }
}

/// Off (`Kernels::vector_gelu`): `gelu_in_place` is the scalar formula and `ops::gelu`
/// candle's op.
pub fn vector_gelu_enabled() -> bool {
    crate::kernels::switch::current().vector_gelu
}

/// candle's tanh-approximation `gelu` in place, on the widest vector ISA here (scalar
/// elsewhere or when switched off); within 2e-7 relative of the scalar formula.
pub fn gelu_in_place(xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if vector_gelu_enabled() && map_widest::<isa::Gelu>(xs) {
        return;
    }
    xs.iter_mut().for_each(|v| *v = scalar_gelu(*v));
}

/// SiLU v / (1 + e^(−v)) in place, on the widest vector ISA here (scalar elsewhere).
pub fn silu_in_place(xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if map_widest::<isa::Silu>(xs) {
        return;
    }
    xs.iter_mut().for_each(|v| *v /= 1.0 + (-*v).exp());
}

/// SiLU's derivative σ(v)·(1 + v·(1 − σ(v))) in place, on the widest vector ISA here (scalar
/// elsewhere): the GroupNorm + SiLU backward's factor.
pub fn silu_derivative_in_place(xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if map_widest::<isa::SiluDerivative>(xs) {
        return;
    }
    xs.iter_mut().for_each(|v| {
        let s = 1.0 / (1.0 + (-*v).exp());
        *v = s * (1.0 + *v * (1.0 - s));
    });
}

/// `A` over `xs` in place on `isa`, one of `vector_isas()`.
#[cfg(target_arch = "x86_64")]
fn map_on<A: isa::Activation>(isa: VectorIsa, xs: &mut [f32]) {
    assert!(vector_isas().contains(&isa), "{isa:?} is not available here");
    // SAFETY: the ISA was just checked to be this CPU's.
    match isa {
        VectorIsa::Avx512 => unsafe { x86::map_slice_avx512::<A>(xs) },
        VectorIsa::Avx2 => unsafe { x86::map_slice_avx2::<A>(xs) },
    }
}

/// `A` over `xs` on the widest vector ISA here; false (nothing done) where there is none.
#[cfg(target_arch = "x86_64")]
fn map_widest<A: isa::Activation>(xs: &mut [f32]) -> bool {
    let Some(&isa) = vector_isas().first() else { return false };
    map_on::<A>(isa, xs);
    true
}

/// candle's `gelu` formula, one value.
#[allow(clippy::excessive_precision)]
pub fn scalar_gelu(v: f32) -> f32 {
    0.5 * v * (1.0 + f32::tanh(0.79788456080286535587989211986876373_f32 * v * (1.0 + 0.044715 * v * v)))
}

/// The f32 FMA peak of `threads` threads running at once (AVX-512, else AVX2 with FMA; `None`
/// without either), GFLOP/s: the compute ceiling a CPU kernel cannot pass. Two vCPUs may share
/// one core's FMA units.
pub fn fma_peak_gflops(threads: usize) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY (in each thread): the probe runs on an ISA this CPU has.
        let probe: unsafe fn(usize) -> f64 = match vector_isas().first()? {
            VectorIsa::Avx512 => isa::fma_gflops_avx512,
            VectorIsa::Avx2 => isa::fma_gflops_avx2,
        };
        let per_thread: Vec<f64> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads.max(1)).map(|_| s.spawn(move || unsafe { probe(25_000_000) })).collect();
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
