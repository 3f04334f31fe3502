//! Fused attention, `softmax(q·kᵀ·scale)·v` per head in f32: for the step loop's incremental
//! passes over the whole KV cache (no mask: a frame or action pass may attend to every cached
//! key) and for the prefill, whose omni-attention mask lets each query see a prefix of the keys
//! (`key_limits`).
//!
//! Why: a 30-row frame pass over a ~1.7 k-token cache is 32 heads x 24 layers of two small
//! products (30x64·64x1700 and 30x1700·1700x64). Through candle each is a packed gemm call plus
//! a scalar-`exp` softmax over a materialised score tensor; profiled, that was ~18 % (gemm) +
//! ~7 % (`expf`) of a bf16 step. Here one task per head keeps its scores in a reused buffer
//! (key-major, a vector of queries per lane group), exponentiates a vector at once and
//! accumulates `p·v` in registers (AVX-512: 6 queries x head_dim/16 zmm; AVX2: 6 queries x
//! 16 channels), over blocks of 64 keys whose values stay in L1, reading K and V in place from
//! the cache's strided view.

use crate::kernels::simd::{vector_isas, VectorIsa};
use candle_core::{backend::BackendStorage, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// `softmax(q·kᵀ·scale + mask)·v` for q (B, H, T, D) and k, v (B, H, L, D) in f32, where query
/// i sees keys `0..limits[i]` (`None`: every key), or `None` where the kernel does not apply
/// (switched off, no AVX-512F or AVX2, gradients tracked, not CPU/f32, head_dim not one of
/// 16/32/48/64, k/v rows not contiguous, limits not one per query in 1..=L).
pub fn fused_attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f32, limits: Option<&[u32]>) -> Result<Option<Tensor>> {
    match vector_isas().first() {
        Some(&isa) => fused_attention_on(isa, q, k, v, scale, limits),
        None => Ok(None),
    }
}

/// `fused_attention` on a given ISA, which must be one of `vector_isas()` (the tests run each).
fn fused_attention_on(isa: VectorIsa, q: &Tensor, k: &Tensor, v: &Tensor, scale: f32, limits: Option<&[u32]>) -> Result<Option<Tensor>> {
    let applies = crate::kernels::switch::current().attention
        && vector_isas().contains(&isa)
        && [q, k, v].iter().all(|t| t.dtype() == DType::F32 && t.device().is_cpu() && !t.track_op() && t.rank() == 4)
        && matches!(q.dim(3)?, 16 | 32 | 48 | 64)
        && k.dims() == v.dims()
        && k.dim(3)? == q.dim(3)?
        && k.dims()[..2] == q.dims()[..2]
        && k.dim(2)? > 0
        && k.layout().stride()[3] == 1
        && v.layout().stride()[3] == 1
        && limits.is_none_or(|l| l.len() == q.dim(2).unwrap_or(0) && l.iter().all(|&n| n >= 1 && n as usize <= k.dim(2).unwrap_or(0)));
    if !applies {
        return Ok(None);
    }
    let q = q.contiguous()?;
    q.apply_op3_no_bwd(k, v, &FusedAttention { isa, scale, limits: limits.map(|l| l.to_vec()) }).map(Some)
}

/// The additive mask (…, T, L) as per-query key limits, when every row allows exactly a prefix
/// of the keys (0 on `0..limit`, blocked after): what the omni-attention mask is (causal
/// across segments, a segment sees up to its end, spec §4.1). `None` for any other mask.
pub fn key_limits(mask: &Tensor) -> Result<Option<Vec<u32>>> {
    if mask.rank() < 2 || mask.dims()[..mask.rank() - 2].iter().any(|&d| d != 1) {
        return Ok(None);
    }
    let (t, l) = (mask.dim(mask.rank() - 2)?, mask.dim(mask.rank() - 1)?);
    let rows = mask.reshape((t, l))?.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    let mut limits = Vec::with_capacity(rows.len());
    for row in &rows {
        let allowed = row.iter().take_while(|&&v| v == 0.0).count();
        // Blocked: at most -1e18, so e^(s - max) is exactly 0 in f32 either way.
        if allowed == 0 || row[allowed..].iter().any(|&v| v > -1e18) {
            return Ok(None);
        }
        limits.push(allowed as u32);
    }
    Ok(Some(limits))
}

/// Whether this CPU has an ISA the kernel is written for (AVX-512F, or AVX2 with FMA).
pub fn available() -> bool {
    !vector_isas().is_empty()
}

struct FusedAttention {
    isa: VectorIsa,
    scale: f32,
    limits: Option<Vec<u32>>,
}

thread_local! {
    /// Each thread's score buffer, kept across heads, layers and passes (at most 32 queries x
    /// the cache's length: ~225 KiB at the released model's 1755 tokens).
    static SCORES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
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

    fn cpu_fwd(
        &self,
        qs: &CpuStorage,
        ql: &Layout,
        ks: &CpuStorage,
        kl: &Layout,
        vs: &CpuStorage,
        vl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(q), CpuStorage::F32(k), CpuStorage::F32(v)) = (qs, ks, vs) else {
            candle_core::bail!("fused attention: f32 q, k, v expected, got {:?}, {:?}, {:?}", qs.dtype(), ks.dtype(), vs.dtype());
        };
        let (b, h, t, d) = ql.shape().dims4()?;
        let len = kl.shape().dims()[2];
        let q = &q[ql.start_offset()..];
        let mut out = vec![0f32; b * h * t * d];
        out.par_chunks_mut(t * d).enumerate().for_each(|(bh, o)| {
            let (bi, hi) = (bh / h, bh % h);
            let (k0, ks) = head_view(kl, bi, hi);
            let (v0, vs) = head_view(vl, bi, hi);
            let head = Head {
                q: &q[bh * t * d..(bh + 1) * t * d],
                k: &k[k0..],
                k_stride: ks,
                v: &v[v0..],
                v_stride: vs,
                t,
                len,
                d,
                scale: self.scale,
                limits: self.limits.as_deref(),
            };
            // SAFETY: `fused_attention_on` checked the ISA is this CPU's and d in
            // {16, 32, 48, 64}; every index is within the (t, d) query block and the (len, d)
            // strided key/value views.
            #[cfg(target_arch = "x86_64")]
            SCORES.with_borrow_mut(|scores| unsafe { vector::head(self.isa, &head, scores, o) });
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
    /// Per query, how many keys it sees (`None`: all `len`).
    limits: Option<&'a [u32]>,
}

/// The kernel, written once over a vector ISA (`crate::kernels::simd::isa`) and compiled for each behind
/// its `#[target_feature]` entry point.
#[cfg(target_arch = "x86_64")]
mod vector {
    use super::Head;
    use crate::kernels::simd::isa::{exp_nonpositive, Avx2, Avx512, Isa};
    use crate::kernels::simd::VectorIsa;

    /// Queries per group: scores of up to 32 queries live side by side in the buffer.
    const GROUP: usize = 32;

    /// The kernel's blocking per ISA, sized to its register file.
    pub trait Blocking: Isa {
        /// Score accumulators, keys x query vectors: a block takes `ACC / QV` keys (at most 8),
        /// so that a group of few queries (the action pass's 3) still runs `ACC` independent
        /// FMA chains rather than waiting on the latency of a few.
        const ACC: usize;
        /// Queries per output block (at most 6), times up to `PV` vectors of channels: the
        /// block's accumulators. Each pass over the keys reads their values' channels once for
        /// `QO` queries, so `QO` sets how often V (a few hundred KiB per head, from L2) is read.
        const QO: usize;
        const PV: usize;
    }
    /// 8 accumulators (4 keys x 2 query vectors); 6 queries x 4 vectors of a 64-wide head.
    impl Blocking for Avx512 {
        const ACC: usize = 8;
        const QO: usize = 6;
        const PV: usize = 4;
    }
    /// 8 accumulators (2 keys x 4 query vectors: 8 + 4 + 1 of 16 ymm); 6 queries x 2 vectors
    /// (16 channels) of a head, with the 2 value vectors and one broadcast (15 ymm).
    impl Blocking for Avx2 {
        const ACC: usize = 8;
        const QO: usize = 6;
        const PV: usize = 2;
    }

    /// One head on `isa`.
    ///
    /// # Safety
    /// The CPU has `isa`; `hd.d` a multiple of 16 up to 64; indices as `Head` describes.
    pub unsafe fn head(isa: VectorIsa, hd: &Head, scores: &mut Vec<f32>, out: &mut [f32]) {
        match isa {
            VectorIsa::Avx512 => head_avx512(hd, scores, out),
            VectorIsa::Avx2 => head_avx2(hd, scores, out),
        }
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn head_avx512(hd: &Head, scores: &mut Vec<f32>, out: &mut [f32]) {
        head_groups::<Avx512>(hd, scores, out)
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn head_avx2(hd: &Head, scores: &mut Vec<f32>, out: &mut [f32]) {
        head_groups::<Avx2>(hd, scores, out)
    }

    /// Scores are kept transposed, sᵀ[j][i] (key-major, queries padded to whole vectors): a
    /// key's score against a vector of queries is one FMA per channel with the key's channel
    /// broadcast against the pre-scaled, transposed queries, so no key is ever transposed, and
    /// the softmax runs down the key axis with each lane a query (no horizontal reductions).
    #[inline(always)]
    unsafe fn head_groups<I: Blocking>(hd: &Head, scores: &mut Vec<f32>, out: &mut [f32]) {
        for i0 in (0..hd.t).step_by(GROUP) {
            let t = (hd.t - i0).min(GROUP);
            let sub = Head { q: &hd.q[i0 * hd.d..(i0 + t) * hd.d], t, limits: hd.limits.map(|l| &l[i0..i0 + t]), ..*hd };
            let o = &mut out[i0 * hd.d..(i0 + t) * hd.d];
            match t.div_ceil(I::LANES) {
                1 => head_for::<I, 1>(&sub, scores, o),
                2 => head_for::<I, 2>(&sub, scores, o),
                3 => head_for::<I, 3>(&sub, scores, o),
                _ => head_for::<I, 4>(&sub, scores, o),
            }
        }
    }

    #[inline(always)]
    unsafe fn head_for<I: Blocking, const QV: usize>(hd: &Head, scores: &mut Vec<f32>, out: &mut [f32]) {
        let (t, len, d) = (hd.t, hd.len, hd.d);
        let lanes = QV * I::LANES;
        let kb = (I::ACC / QV).clamp(1, 8);
        assert!(t <= lanes && lanes <= GROUP && d <= 64 && I::QO <= 6);
        // qt[c][i] = q[i][c] · scale, zero for padding queries.
        let mut qt = [0f32; 64 * GROUP];
        for i in 0..t {
            for c in 0..d {
                qt[c * lanes + i] = hd.q[i * d + c] * hd.scale;
            }
        }
        // Keys any query of this group sees; past a query's own limit its scores are -inf.
        let seen = hd.limits.map_or(len, |l| l.iter().max().map_or(len, |&m| m as usize));
        let lane_limits: Option<[I::I; QV]> = hd.limits.map(|l| {
            let mut padded = [len as i32; GROUP];
            for (p, &n) in padded.iter_mut().zip(l) {
                *p = n as i32;
            }
            std::array::from_fn(|v| I::load_i32(padded.as_ptr().add(v * I::LANES)))
        });
        let neg_inf = I::splat(f32::NEG_INFINITY);
        let masked = |j: usize, v: usize, x: I::V| match &lane_limits {
            Some(lim) => I::keep_before(j as i32, lim[v], x, neg_inf),
            None => x,
        };
        // Grown, never cleared: the score pass writes every (key, lane) before it is read, and
        // zeroing 225 KiB per head of a frame pass cost ~1 % of the step (`memset`, profiled).
        if scores.len() < seen * lanes {
            scores.resize(seen * lanes, 0.0);
        }
        let s = scores.as_mut_ptr();
        // Whole blocks of `kb` keys, then the last few one at a time.
        let whole = seen - seen % kb;
        let block = ScoreBlock { qt: &qt, lanes, scores: s };
        for j in (0..whole).step_by(kb) {
            match kb {
                8 => score_block::<I, QV, 8>(hd, &block, j),
                4 => score_block::<I, QV, 4>(hd, &block, j),
                2 => score_block::<I, QV, 2>(hd, &block, j),
                _ => score_block::<I, QV, 1>(hd, &block, j),
            }
        }
        for j in whole..seen {
            score_block::<I, QV, 1>(hd, &block, j);
        }
        // Softmax numerators down the key axis, each lane one query.
        let mut mx = [neg_inf; QV];
        for j in 0..seen {
            for (v, m) in mx.iter_mut().enumerate() {
                *m = I::max(*m, masked(j, v, I::load(s.add(j * lanes + v * I::LANES))));
            }
        }
        let mut sum = [I::zero(); QV];
        for j in 0..seen {
            for v in 0..QV {
                let p = exp_nonpositive::<I>(I::sub(masked(j, v, I::load(s.add(j * lanes + v * I::LANES))), mx[v]));
                I::store(s.add(j * lanes + v * I::LANES), p);
                sum[v] = I::add(sum[v], p);
            }
        }
        let mut inv_sum = [0f32; GROUP];
        for (v, sv) in sum.iter().enumerate() {
            I::store(inv_sum.as_mut_ptr().add(v * I::LANES), I::div(I::splat(1.0), *sv));
        }
        // Channel chunks of `PV` vectors, or the whole head where it is narrower.
        match (d / I::LANES).min(I::PV) {
            1 => weighted_values::<I, 1>(hd, scores, seen, lanes, &inv_sum, out),
            2 => weighted_values::<I, 2>(hd, scores, seen, lanes, &inv_sum, out),
            3 => weighted_values::<I, 3>(hd, scores, seen, lanes, &inv_sum, out),
            _ => weighted_values::<I, 4>(hd, scores, seen, lanes, &inv_sum, out),
        }
    }

    /// The transposed, scaled queries (`lanes` per channel) and where the scores go.
    struct ScoreBlock<'a> {
        qt: &'a [f32],
        lanes: usize,
        scores: *mut f32,
    }

    /// Scores of keys `j..j + N` against the group's `QV` query vectors: `N * QV` accumulators,
    /// each a chain of `d` FMAs.
    #[inline(always)]
    unsafe fn score_block<I: Blocking, const QV: usize, const N: usize>(hd: &Head, b: &ScoreBlock, j: usize) {
        let (qt, lanes) = (b.qt.as_ptr(), b.lanes);
        // Row starts computed once per block, not `(j + u) * stride` at every load.
        let rows: [*const f32; N] = std::array::from_fn(|u| hd.k.as_ptr().add((j + u) * hd.k_stride));
        let mut acc = [[I::zero(); QV]; N];
        for c in 0..hd.d {
            let qv: [I::V; QV] = std::array::from_fn(|v| I::load(qt.add(c * lanes + v * I::LANES)));
            for (u, a) in acc.iter_mut().enumerate() {
                let kc = I::splat(*rows[u].add(c));
                for v in 0..QV {
                    a[v] = I::fmadd(qv[v], kc, a[v]);
                }
            }
        }
        for (u, a) in acc.iter().enumerate() {
            for (v, av) in a.iter().enumerate() {
                I::store(b.scores.add((j + u) * lanes + v * I::LANES), *av);
            }
        }
    }

    /// Keys per block of the p·v pass: the block's values (64 keys x 64 channels, 16 KiB) and
    /// probabilities (64 keys x 32 lanes, 8 KiB) stay in L1 while every query block passes
    /// over them, so V is read from L2 once per head, not once per query block and channel
    /// chunk (then at a stride the prefetcher follows poorly).
    const PV_KEYS: usize = 64;

    /// out[i] = Σ_j p[j][i] · v[j] / Σ_j p[j][i], over keys 0..seen in blocks of `PV_KEYS`,
    /// `QO` queries by `NV` vectors of channels at a time; between key blocks the sums are
    /// parked in `out` (each output's sum still runs over the keys in order).
    #[inline(always)]
    unsafe fn weighted_values<I: Blocking, const NV: usize>(
        hd: &Head,
        p: &[f32],
        seen: usize,
        lanes: usize,
        inv_sum: &[f32],
        out: &mut [f32],
    ) {
        let d = hd.d;
        assert!(d.is_multiple_of(NV * I::LANES) && out.len() == hd.t * d && p.len() >= seen * lanes && I::QO <= 6);
        let o = out.as_mut_ptr();
        for j0 in (0..seen).step_by(PV_KEYS) {
            let keys = j0..(j0 + PV_KEYS).min(seen);
            for i0 in (0..hd.t).step_by(I::QO) {
                let block = ValueBlock { i0, keys: keys.clone(), lanes };
                match (hd.t - i0).min(I::QO) {
                    1 => value_block::<I, NV, 1>(hd, p, block, o),
                    2 => value_block::<I, NV, 2>(hd, p, block, o),
                    3 => value_block::<I, NV, 3>(hd, p, block, o),
                    4 => value_block::<I, NV, 4>(hd, p, block, o),
                    5 => value_block::<I, NV, 5>(hd, p, block, o),
                    _ => value_block::<I, NV, 6>(hd, p, block, o),
                }
            }
        }
        for (i, row) in out.chunks_exact_mut(d).enumerate() {
            let s = I::splat(inv_sum[i]);
            for c in (0..d).step_by(I::LANES) {
                I::store(row.as_mut_ptr().add(c), I::mul(I::load(row.as_ptr().add(c)), s));
            }
        }
    }

    /// Queries `i0..` of a value block, over `keys`, against probabilities whose key rows are
    /// `lanes` long.
    #[derive(Clone)]
    struct ValueBlock {
        i0: usize,
        keys: std::ops::Range<usize>,
        lanes: usize,
    }

    /// `Q` queries' sums over the block's keys, `NV` vectors of channels at a time, added to
    /// what `out` (through `o`, checked by `weighted_values`) holds from earlier blocks.
    #[inline(always)]
    unsafe fn value_block<I: Blocking, const NV: usize, const Q: usize>(hd: &Head, p: &[f32], b: ValueBlock, o: *mut f32) {
        let (d, chunk) = (hd.d, NV * I::LANES);
        let ValueBlock { i0, keys, lanes } = b;
        for c0 in (0..d).step_by(chunk) {
            let mut acc = [[I::zero(); NV]; Q];
            if keys.start > 0 {
                for (i, a) in acc.iter_mut().enumerate() {
                    for (n, an) in a.iter_mut().enumerate() {
                        *an = I::load(o.add((i0 + i) * d + c0 + n * I::LANES));
                    }
                }
            }
            for j in keys.clone() {
                if i0 == 0 && c0 == 0 {
                    // The first pass over a key block fetches its value rows whole: the other
                    // chunks' passes then read them from L1, where from memory (a cold cache,
                    // as in the action pass) a 64-byte stride per row streams poorly.
                    for c in (16..d).step_by(16) {
                        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                            hd.v.as_ptr().add(j * hd.v_stride + c) as *const i8
                        );
                    }
                }
                let vr = hd.v.as_ptr().add(j * hd.v_stride + c0);
                let vv: [I::V; NV] = std::array::from_fn(|n| I::load(vr.add(n * I::LANES)));
                for (i, a) in acc.iter_mut().enumerate() {
                    let w = I::splat(*p.get_unchecked(j * lanes + i0 + i));
                    for n in 0..NV {
                        a[n] = I::fmadd(w, vv[n], a[n]);
                    }
                }
            }
            for (i, a) in acc.iter().enumerate() {
                for (n, an) in a.iter().enumerate() {
                    I::store(o.add((i0 + i) * d + c0 + n * I::LANES), *an);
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

    /// Fixed pseudo-random values in [-2, 2) (the same tensors every run).
    fn values(dims: (usize, usize, usize, usize), seed: u32) -> Tensor {
        let n = dims.0 * dims.1 * dims.2 * dims.3;
        let v: Vec<f32> = (0..n as u32)
            .map(|i| (i.wrapping_mul(2654435761).wrapping_add(seed.wrapping_mul(40503)) >> 8) as f32 / (1 << 24) as f32 * 4.0 - 2.0)
            .collect();
        Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
    }

    #[test]
    fn matches_candle_on_strided_cache_views_and_edge_shapes() {
        // Every ISA this CPU has (an AVX-512 machine checks the AVX2 variant too).
        for &isa in vector_isas() {
            matches_candle_on(isa);
        }
    }

    fn matches_candle_on(isa: VectorIsa) {
        for &(b, h, t, len, d) in &[
            (1, 2, 1, 1, 16),
            (2, 3, 3, 15, 32),
            (1, 4, 7, 16, 48),
            (1, 2, 30, 17, 64),
            (2, 2, 9, 100, 64),
            (1, 32, 30, 1755, 64),
            (1, 3, 6, 257, 32),
            (1, 2, 40, 33, 64),
            (1, 1, 64, 50, 16),
            (1, 2, 20, 45, 32),
        ] {
            let q = values((b, h, t, d), 1);
            // K and V as the KV cache returns them: the first `len` rows of a longer buffer.
            let k = values((b, h, len + 5, d), 2).narrow(2, 0, len).unwrap();
            let v = values((b, h, len + 5, d), 3).narrow(2, 0, len).unwrap();
            let scale = 3.0 / (d as f64).sqrt(); // peaky rows too
            let got = fused_attention_on(isa, &q, &k, &v, scale as f32, None).unwrap().expect("the kernel applies");
            let want = reference(&q, &k, &v, scale);
            let err = (got - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(D::Minus1).unwrap().to_scalar::<f32>().unwrap();
            // Sums over up to 1755 keys in another order: a few e-6 here; a wrong result is O(0.1).
            assert!(err < 5e-5, "{isa:?} (b {b}, h {h}, t {t}, len {len}, d {d}): max |diff| {err}");
        }
    }

    #[test]
    fn huge_scores_stay_finite_and_other_shapes_fall_back() {
        if !available() {
            return;
        }
        let dev = Device::Cpu;
        let q = (values((1, 1, 4, 16), 4) * 1e3).unwrap();
        let k = values((1, 1, 40, 16), 5);
        let v = values((1, 1, 40, 16), 6);
        let want = reference(&q, &k, &v, 1.0);
        for &isa in vector_isas() {
            let got = fused_attention_on(isa, &q, &k, &v, 1.0, None).unwrap().unwrap();
            let err = (got - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(D::Minus1).unwrap().to_scalar::<f32>().unwrap();
            assert!(err < 1e-4, "{isa:?} one-hot rows: {err}");
        }
        let odd = Tensor::zeros((1, 1, 2, 24), DType::F32, &dev).unwrap();
        assert!(fused_attention(&odd, &odd, &odd, 1.0, None).unwrap().is_none(), "head_dim 24 is left to candle");
        let half = q.to_dtype(DType::BF16).unwrap();
        assert!(fused_attention(&half, &half, &half, 1.0, None).unwrap().is_none(), "bf16 is left to candle");
    }

    #[test]
    fn prefix_masks_become_key_limits_and_match_candle_with_the_mask() {
        let dev = Device::Cpu;
        let blocked = crate::vla::mask::BLOCKED;
        let mask_of = |limits: &[usize], len: usize| {
            let v: Vec<f32> = limits.iter().flat_map(|&n| (0..len).map(move |j| if j < n { 0.0 } else { blocked })).collect();
            Tensor::from_vec(v, (1, 1, limits.len(), len), &dev).unwrap()
        };
        // Causal rows, one "segment" (rows 3..6 see up to key 6) and the last rows seeing all.
        let len = 70;
        let limits: Vec<usize> = (0..40)
            .map(|i| {
                if (3..6).contains(&i) {
                    6
                } else if i >= 37 {
                    len
                } else {
                    i + 1
                }
            })
            .collect();
        let mask = mask_of(&limits, len);
        let got = key_limits(&mask).unwrap().expect("a prefix mask");
        assert_eq!(got, limits.iter().map(|&n| n as u32).collect::<Vec<_>>());
        // A hole, a fully blocked row, or a partial value is not a prefix mask.
        let mut holed = mask.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        holed[5 * len + 1] = blocked;
        assert!(key_limits(&Tensor::from_vec(holed, (1, 1, 40, len), &dev).unwrap()).unwrap().is_none());
        assert!(key_limits(&mask_of(&[3, 0], len)).unwrap().is_none());
        assert!(key_limits(&(mask.clone() * 0.5).unwrap().affine(1.0, -1.0).unwrap()).unwrap().is_none());
        if !available() {
            return;
        }
        for d in [16, 64] {
            let q = values((2, 3, 40, d), 7);
            let k = values((2, 3, len, d), 8);
            let v = values((2, 3, len, d), 9);
            let scale = 2.0 / (d as f64).sqrt();
            let s = (q.matmul(&k.t().unwrap()).unwrap() * scale).unwrap().broadcast_add(&mask).unwrap();
            let want = candle_nn::ops::softmax_last_dim(&s).unwrap().matmul(&v).unwrap();
            for &isa in vector_isas() {
                let fused = fused_attention_on(isa, &q, &k, &v, scale as f32, Some(&got)).unwrap().expect("the kernel applies");
                let err =
                    (fused - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(D::Minus1).unwrap().to_scalar::<f32>().unwrap();
                assert!(err < 5e-5, "{isa:?} d {d}: max |diff| {err}");
            }
        }
        assert!(
            fused_attention(
                &Tensor::zeros((1, 1, 2, 16), DType::F32, &dev).unwrap(),
                &Tensor::zeros((1, 1, 4, 16), DType::F32, &dev).unwrap(),
                &Tensor::zeros((1, 1, 4, 16), DType::F32, &dev).unwrap(),
                1.0,
                Some(&[1, 5])
            )
            .unwrap()
            .is_none(),
            "a limit past the keys is refused"
        );
    }
}
