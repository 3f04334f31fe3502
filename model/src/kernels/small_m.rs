//! A CPU matmul for the step loop's few-row products, `y = x · Wᵀ (+ b)` with `x` (M, K) and
//! `W` (N, K) as `nn.Linear` stores it, used when M is at most `SMALL_M_MAX_F32` / `SMALL_M_MAX_BF16`.
//! Where the backbone's f32 layers hold W packed at load for the register tiles (AVX-512:
//! `large_m::PackedLinear`), their step products take the tiles instead; this kernel keeps the
//! lm_head's code rows, bf16 weights, the smaller heads and AVX2-only CPUs.
//!
//! Why: a frame pass multiplies 30 rows and an action pass 3 rows by every weight matrix.
//! candle's gemm packs and blocks for large M; at M = 30 it reached ~42 GFLOP/s per core here and
//! its bf16 path ~17 (measured, `uniworld bench --matmul`). This kernel keeps a 4-row block of W
//! in L1 while every row block of `x` passes over it, so W streams from memory once, with
//! 16-lane accumulators the compiler turns into AVX-512 (or AVX2) FMAs; bf16 weights are widened
//! to f32 in registers and accumulated in f32 (half the bytes of f32 weights, the same sums).
//! On AVX2, products of 9 rows and more in f32, 16 in bf16 (a frame pass's 30 either way) take a
//! broadcast form instead: `x` packed transposed, each weight broadcast against 16 of its rows
//! (`vector::broadcast_rows`).
//! Where the CPU has AMX, bf16 products go to the tile unit instead (`crate::kernels::amx`), at any row
//! count; elsewhere bf16 products beyond the kernel's rows (the prefill's) run on the register
//! tiles on AVX-512 (`crate::kernels::large_m`), else on candle's f32 gemm over widened copies
//! (`widened_linear`), which beat its bf16 gemm.

use candle_core::{backend::BackendStorage, CpuStorage, DType, Layout, Result, Shape, Tensor};
use half::bf16;
use rayon::prelude::*;

/// Rows of `x` up to which the kernel beats candle's gemm, per weight dtype (measured with
/// `uniworld bench --matmul`): every step-loop size (a frame pass's 30 rows included, since K is
/// tiled to keep `x` in L1; untiled, f32 at 30 rows only tied candle).
pub const SMALL_M_MAX_BF16: usize = 32;
pub const SMALL_M_MAX_F32: usize = 32;

/// Weights smaller than this (elements) stay on candle's gemm: the kernel's thread dispatch and
/// output transpose cost more than streaming a small matrix saves (the small preset's 128x512
/// linears ran x0.64 slower through it, `uniworld bench --preset small --kernel-ab`).
pub const MIN_WEIGHT_ELEMS: usize = 1 << 18;

/// Rows of `x` from which f32 products take the kernel's broadcast form where the CPU has it
/// (AVX2): on a quiet Zen 3 a frame pass's 30 rows ran x1.25 faster there than in the dot form
/// and 16 rows x1.4-1.6 (`uniworld bench --matmul`; under heavy contention the two tied); at 8
/// rows and below (an action pass's 3) the 8-row vectors would be mostly padding.
pub const BROADCAST_MIN_ROWS_F32: usize = 9;

/// The same for bf16 weights, whose broadcasts cost an integer op more (`Weight::fma8`): on a
/// Zen 3, 16 and 30 rows ran x1.09-1.2 faster than in the dot form, 9 rows x0.8, 24 about tied
/// (alternating builds, best of 16, weights rotated).
pub const BROADCAST_MIN_ROWS_BF16: usize = 16;

/// A thread's share of `W`'s rows is a multiple of this, so that it splits into whole register
/// blocks on every ISA and form (`vector::Blocking::ROWS_W` is 3 or 4, `Panels::ROWS_W` 6).
const TASK_ROWS: usize = 12;

/// Whether a bf16 product the kernel does not take (the prefill's rows, on a CPU without AMX)
/// runs on candle's f32 gemm over f32 copies of `x` and W instead of its bf16 gemm: at the
/// prefill's shapes that ran x1.06-1.10 faster on a Zen 3 (1521 rows, best of 12 interleaved:
/// 122-141 vs 110-133 GFLOP/s), the copy being one threaded pass over W per call. Small weights
/// (the small presets') stay on candle's path, so their results keep their bits.
pub fn widens_for_gemm(x: &Tensor, w: &Tensor) -> bool {
    let on = crate::kernels::switch::current();
    on.widened_gemm
        && on.small_m
        && x.dtype() == DType::BF16
        && w.dtype() == DType::BF16
        && w.elem_count() >= MIN_WEIGHT_ELEMS
        && x.device().is_cpu()
        && !x.track_op()
        && !w.track_op()
        && !crate::kernels::amx::available()
}

/// Whether the kernel takes `x · Wᵀ` (else: switched off, no AVX-512 or AVX2, gradients tracked, not
/// CPU, other dtypes, non-contiguous, more rows than the dtype's `SMALL_M_MAX_*`, a weight
/// under `MIN_WEIGHT_ELEMS`).
pub fn kernel_applies(x: &Tensor, w: &Tensor) -> Result<bool> {
    let k = x.dim(candle_core::D::Minus1)?;
    let rows = x.elem_count() / k.max(1);
    let max_rows = match (x.dtype(), w.dtype()) {
        (DType::F32, DType::F32) => SMALL_M_MAX_F32,
        // The tile unit has compute to spare at any row count (the prefill's included).
        (DType::BF16, DType::BF16) if crate::kernels::amx::available() && crate::kernels::amx::supports(k) => usize::MAX,
        (DType::BF16, DType::BF16) => SMALL_M_MAX_BF16,
        _ => 0,
    };
    Ok(crate::kernels::switch::current().small_m
        && kernel_is_fast()
        && rows > 0
        && rows <= max_rows
        && super::linear_operands_fit(x, w, k)?)
}

/// The kernel whatever the row count (for benchmarking where the thresholds lie); errors where
/// it cannot run at all.
pub fn force_matmul_t(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    if !kernel_is_fast() {
        candle_core::bail!("the small-m kernel needs AVX-512F or AVX2 with FMA");
    }
    apply(&x.contiguous()?, &w.contiguous()?, None, false)
}

/// The kernel over `x` (…, K) flattened to rows, reshaped back to (…, N), with the bias and
/// gelu applied to each output before it is written.
pub fn apply(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, gelu: bool) -> Result<Tensor> {
    super::rows_through(x, w, bias, &SmallM { gelu })
}

pub use crate::kernels::epilogue::Epilogue;

struct SmallM {
    gelu: bool,
}

impl SmallM {
    fn run(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bias: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, k) = xl.shape().dims2()?;
        let (n, _) = wl.shape().dims2()?;
        let (Some((x0, x1)), Some((w0, w1))) = (xl.contiguous_offsets(), wl.contiguous_offsets()) else {
            candle_core::bail!("small-m matmul needs contiguous inputs")
        };
        let bias: Option<Vec<f32>> = match bias {
            None => None,
            Some((bs, bl)) => {
                let Some((b0, b1)) = bl.contiguous_offsets().filter(|(b0, b1)| b1 - b0 == n) else {
                    candle_core::bail!("small-m matmul: the bias must be {n} contiguous values")
                };
                Some(match bs {
                    CpuStorage::F32(b) => b[b0..b1].to_vec(),
                    CpuStorage::BF16(b) => b[b0..b1].iter().map(|v| v.to_f32()).collect(),
                    _ => candle_core::bail!("small-m matmul: unsupported bias dtype {:?}", bs.dtype()),
                })
            }
        };
        let epi = Epilogue { bias: bias.as_deref(), gelu: self.gelu };
        let out = match (xs, ws) {
            (CpuStorage::F32(x), CpuStorage::F32(w)) => CpuStorage::F32(matmul_t_slices::<f32, f32>(&x[x0..x1], &w[w0..w1], m, k, n, &epi)),
            (CpuStorage::BF16(x), CpuStorage::BF16(w)) if crate::kernels::amx::available() && crate::kernels::amx::supports(k) => {
                let (x, w) = (&x[x0..x1], &w[w0..w1]);
                // W's rows past the last whole tile go through the vector kernel.
                let tail = |rest: &[bf16], epi: &Epilogue| {
                    matmul_t_slices::<bf16, f32>(&x.iter().map(|v| v.to_f32()).collect::<Vec<_>>(), rest, m, k, rest.len() / k, epi)
                };
                CpuStorage::BF16(crate::kernels::amx::matmul_t(x, w, m, k, n, &epi, tail))
            }
            (CpuStorage::BF16(x), CpuStorage::BF16(w)) => {
                let xf: Vec<f32> = x[x0..x1].iter().map(|v| v.to_f32()).collect();
                CpuStorage::BF16(matmul_t_slices::<bf16, bf16>(&xf, &w[w0..w1], m, k, n, &epi))
            }
            _ => candle_core::bail!("small-m matmul: unsupported dtypes {:?} x {:?}", xs.dtype(), ws.dtype()),
        };
        Ok((out, Shape::from((m, n))))
    }
}

optional_third_operand!(SmallM, "small-m-matmul-t", "small-m-matmul-t-bias");

/// A weight element: widened to f32 (and, on x86_64, 16 or 8 of them loaded as f32 lanes).
pub trait Weight: Copy + Send + Sync {
    /// Rows from which the broadcast form pays for this type (`BROADCAST_MIN_ROWS_*`).
    const BROADCAST_MIN_ROWS: usize;
    /// Whether `fma8` reads the element before the weight too (then the slice's first weight
    /// is widened alone).
    const READS_BEFORE: bool;
    fn f32(self) -> f32;
    #[cfg(target_arch = "x86_64")]
    /// # Safety
    /// 16 elements must be readable at `p`, and the CPU must have AVX-512F.
    unsafe fn load16(p: *const Self) -> std::arch::x86_64::__m512;
    #[cfg(target_arch = "x86_64")]
    /// # Safety
    /// 8 elements must be readable at `p`, and the CPU must have AVX2.
    unsafe fn load8(p: *const Self) -> std::arch::x86_64::__m256;
    #[cfg(target_arch = "x86_64")]
    /// `acc[v] += w · x[v]` for the weight `w` at `p`, broadcast (with `READS_BEFORE`, read
    /// with the element before it: `p - 1` must be readable).
    ///
    /// # Safety
    /// As above, and the CPU must have AVX2 and FMA.
    unsafe fn fma8<const G: usize>(p: *const Self, x: &[std::arch::x86_64::__m256; G], acc: &mut [std::arch::x86_64::__m256; G]);
}
impl Weight for f32 {
    const BROADCAST_MIN_ROWS: usize = BROADCAST_MIN_ROWS_F32;
    const READS_BEFORE: bool = false;
    #[inline(always)]
    fn f32(self) -> f32 {
        self
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn load16(p: *const f32) -> std::arch::x86_64::__m512 {
        std::arch::x86_64::_mm512_loadu_ps(p)
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn load8(p: *const f32) -> std::arch::x86_64::__m256 {
        std::arch::x86_64::_mm256_loadu_ps(p)
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn fma8<const G: usize>(p: *const f32, x: &[std::arch::x86_64::__m256; G], acc: &mut [std::arch::x86_64::__m256; G]) {
        use std::arch::x86_64::*;
        let w = _mm256_broadcast_ss(&*p);
        for v in 0..G {
            acc[v] = _mm256_fmadd_ps(w, x[v], acc[v]);
        }
    }
}
impl Weight for bf16 {
    const BROADCAST_MIN_ROWS: usize = BROADCAST_MIN_ROWS_BF16;
    const READS_BEFORE: bool = true;
    /// bf16 is the top half of an f32.
    #[inline(always)]
    fn f32(self) -> f32 {
        f32::from_bits((self.to_bits() as u32) << 16)
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn load16(p: *const bf16) -> std::arch::x86_64::__m512 {
        use std::arch::x86_64::*;
        _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(_mm256_loadu_si256(p as *const __m256i))))
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn load8(p: *const bf16) -> std::arch::x86_64::__m256 {
        use std::arch::x86_64::*;
        _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(_mm_loadu_si128(p as *const __m128i))))
    }
    /// One 32-bit broadcast of the pair the weight ends (little-endian: the weight in the top
    /// half, where a bf16 sits in an f32), the other half masked off: one load and one integer
    /// op, where widening a scalar took four. A mask, as a shift of the pair the weight starts
    /// ran x0.92 as fast on a Zen 3 (its shifts likely share the FMA pipes). In asm, with its
    /// FMAs, as the compiler otherwise turns broadcast-then-mask into scalar ops and spills the
    /// accumulators.
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn fma8<const G: usize>(p: *const bf16, x: &[std::arch::x86_64::__m256; G], acc: &mut [std::arch::x86_64::__m256; G]) {
        use std::arch::asm;
        let m = std::arch::x86_64::_mm256_set1_epi32(0xffff_0000u32 as i32);
        match G {
            1 => asm!("vpbroadcastd {t}, dword ptr [{p} - 2]", "vpand {t}, {t}, {m}", "vfmadd231ps {a0}, {t}, {x0}",
                p = in(reg) p, m = in(ymm_reg) m, t = out(ymm_reg) _, a0 = inout(ymm_reg) acc[0], x0 = in(ymm_reg) x[0], options(pure, readonly, nostack, preserves_flags)),
            2 => {
                asm!("vpbroadcastd {t}, dword ptr [{p} - 2]", "vpand {t}, {t}, {m}", "vfmadd231ps {a0}, {t}, {x0}", "vfmadd231ps {a1}, {t}, {x1}",
                p = in(reg) p, m = in(ymm_reg) m, t = out(ymm_reg) _, a0 = inout(ymm_reg) acc[0], a1 = inout(ymm_reg) acc[1], x0 = in(ymm_reg) x[0], x1 = in(ymm_reg) x[1], options(pure, readonly, nostack, preserves_flags))
            }
            _ => unreachable!("panels are 1 or 2 vectors wide"),
        }
    }
}

/// An output element: f32, or bf16 rounded once from the f32 sum.
pub trait Output: Copy + Send + Sync {
    fn from_f32(v: f32) -> Self;
}
impl Output for f32 {
    #[inline(always)]
    fn from_f32(v: f32) -> f32 {
        v
    }
}
impl Output for bf16 {
    #[inline(always)]
    fn from_f32(v: f32) -> bf16 {
        bf16::from_f32(v)
    }
}

/// `y (m, n) = epi(x (m, k) · w (n, k)ᵀ)`, rows of `w` split across rayon's threads.
pub fn matmul_t_slices<W: Weight, O: Output>(x: &[f32], w: &[W], m: usize, k: usize, n: usize, epi: &Epilogue) -> Vec<O> {
    matmul_t_with(select_kernel::<W>(m), x, w, m, k, n, epi)
}

fn matmul_t_with<W: Weight, O: Output>(kernel: Kernel<W>, x: &[f32], w: &[W], m: usize, k: usize, n: usize, epi: &Epilogue) -> Vec<O> {
    assert_eq!(x.len(), m * k, "x is not (m, k)");
    assert_eq!(w.len(), n * k, "w is not (n, k)");
    let packed;
    let (xk, mp) = match kernel.packed_lanes {
        Some(lanes) => {
            let mp = m.next_multiple_of(lanes);
            packed = pack_transposed(x, m, k, mp);
            (&packed[..], mp)
        }
        None => (x, m),
    };
    // Transposed output (n, mp): each task owns whole rows of it, that is columns of `y`. The
    // kernels write every element before reading it, so neither buffer is zeroed first (at a
    // frame pass, ~4.5 MB a layer that `memset` spent ~1 % of the step on): `yt` is this
    // thread's scratch, reused across calls, and `y` is filled in its spare capacity.
    let mut scratch = YT.take();
    if scratch.len() < n * mp {
        scratch.resize(n * mp, 0.0);
    }
    let yt = &mut scratch[..n * mp];
    let mut y: Vec<O> = Vec::with_capacity(m * n);
    let columns = Columns { y: y.as_mut_ptr(), n };
    let threads = rayon::current_num_threads().max(1);
    let rows_per_task = (n.div_ceil(threads * 4)).next_multiple_of(TASK_ROWS).max(TASK_ROWS);
    yt.par_chunks_mut(rows_per_task * mp).enumerate().for_each(|(t, chunk)| {
        let n0 = t * rows_per_task;
        // SAFETY: callers pass a vector variant only on a CPU that has its ISA
        // (`kernel_for` of one of `vector_isas`); the slices' lengths are checked inside.
        unsafe { (kernel.run)(xk, mp, k, &w[n0 * k..(n0 + chunk.len() / mp) * k], chunk) };
        // In the task, so the gelu's tanh runs on every thread and a vector at a time, not
        // one scalar tanh at a time on the caller; so does the transpose into `y`, from the
        // chunk while it is in cache.
        epi.apply_to_columns(n0, chunk, mp);
        // SAFETY: the tasks' chunks are disjoint rows of `yt`, so they write disjoint columns.
        unsafe { columns.write(n0, chunk, mp, m) };
    });
    // SAFETY: the tasks' chunks cover all n rows of `yt`, and each wrote all m rows of its
    // columns of `y` into the capacity reserved above.
    unsafe { y.set_len(m * n) };
    YT.set(scratch);
    y
}

thread_local! {
    /// The calling thread's transposed-output scratch for `matmul_t_with`, kept between calls
    /// (its largest: a frame pass's fc1, 8192 x 32 f32, 1 MiB). Taken out while in use, so a
    /// call nested on this thread (rayon may run another task while it waits) gets a fresh one.
    static YT: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Columns per block of the output transpose: the block's rows of `yt` (64 x up to 32 f32,
/// 8 KiB) stay in L1 while each row of `y` gets 64 consecutive values, where a column at a
/// time wrote one value per cache line of `y` (at 8192 outputs, 32 KiB apart).
const TRANSPOSE_BLOCK: usize = 64;

/// `y (m, n)`, written a range of columns per task.
struct Columns<O> {
    y: *mut O,
    n: usize,
}

// SAFETY: each task writes only its own columns (`write`'s contract).
unsafe impl<O: Send> Sync for Columns<O> {}

impl<O: Output> Columns<O> {
    /// Columns `j0..j0 + rows` of `y` from `yt`'s rows (`mp` long, the first `m` lanes), a
    /// block of columns at a time.
    ///
    /// # Safety
    /// `y` holds `m * n` values, `j0 + rows <= n`, and no other thread touches these columns.
    unsafe fn write(&self, j0: usize, yt: &[f32], mp: usize, m: usize) {
        let rows = yt.len() / mp;
        assert!(j0 + rows <= self.n);
        for b0 in (0..rows).step_by(TRANSPOSE_BLOCK) {
            let block = &yt[b0 * mp..(b0 + TRANSPOSE_BLOCK).min(rows) * mp];
            for i in 0..m {
                let out = self.y.add(i * self.n + j0 + b0);
                for (r, row) in block.chunks_exact(mp).enumerate() {
                    *out.add(r) = O::from_f32(row[i]);
                }
            }
        }
    }
}

/// Lanes of packed `x` per group: the broadcast form's `GROUP` vectors of 8 f32.
const GROUP_LANES: usize = 16;

/// `x (m, k)` transposed and zero-padded to `mp` rows, group-major: lanes `g..g + w` (a group,
/// `w = min(GROUP_LANES, mp - g)`) as a `(k, w)` block at `g * k`, so that a panel walks one
/// contiguous stream (a group's tile is 32 KiB at K tiles of 512) where the `(k, mp)` layout
/// had it read every other cache line of the whole tile.
/// A group per task: at a frame pass's 30 rows, one per thread.
fn pack_transposed(x: &[f32], m: usize, k: usize, mp: usize) -> Vec<f32> {
    let mut xt = vec![0f32; k * mp];
    xt.par_chunks_mut(GROUP_LANES * k).enumerate().for_each(|(gi, block)| {
        let (g, width) = (gi * GROUP_LANES, block.len() / k);
        for (i, row) in x.chunks_exact(k).enumerate().skip(g).take(width.min(m.saturating_sub(g))) {
            for (c, v) in row.iter().enumerate() {
                block[c * width + i - g] = *v;
            }
        }
    });
    xt
}

/// Whether this CPU has a vector ISA the kernel is written for (AVX-512F, or AVX2 with FMA);
/// elsewhere candle's gemm is faster than the portable loops.
pub fn kernel_is_fast() -> bool {
    !crate::kernels::simd::vector_isas().is_empty()
}

/// Which vector ISA the kernel runs on here ("avx512", "avx2" or "portable").
pub fn kernel_isa() -> &'static str {
    crate::kernels::simd::vector_isas().first().map_or("portable", |isa| isa.name())
}

/// A kernel: `run(x, m, k, w, yt)` fills `yt (n_local, m)`; with `packed_lanes` it takes `x`
/// packed by `pack_transposed` and `m` rounded up to a multiple of those lanes.
struct Kernel<W> {
    run: unsafe fn(&[f32], usize, usize, &[W], &mut [f32]),
    packed_lanes: Option<usize>,
}

impl<W> Clone for Kernel<W> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<W> Copy for Kernel<W> {}

/// The kernel's two forms (see `vector`): dot products of rows, or weights broadcast against
/// columns of `x` packed transposed.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Form {
    Dot,
    Broadcast,
}

/// The kernel compiled for `isa` in `form` where it exists (the broadcast form is AVX2's only;
/// elsewhere the dot form), or (`None`) the portable loops, which the compiler vectorises for
/// the build's baseline target only.
fn kernel_for<W: Weight>(isa: Option<crate::kernels::simd::VectorIsa>, form: Form) -> Kernel<W> {
    let dot = |run| Kernel { run, packed_lanes: None };
    match (isa, form) {
        #[cfg(target_arch = "x86_64")]
        (Some(crate::kernels::simd::VectorIsa::Avx512), _) => dot(vector::rows_avx512::<W>),
        #[cfg(target_arch = "x86_64")]
        (Some(crate::kernels::simd::VectorIsa::Avx2), Form::Broadcast) => {
            Kernel { run: vector::broadcast_avx2::<W>, packed_lanes: Some(8) }
        }
        #[cfg(target_arch = "x86_64")]
        (Some(crate::kernels::simd::VectorIsa::Avx2), Form::Dot) => dot(vector::rows_avx2::<W>),
        _ => dot(portable_rows::<W>),
    }
}

/// Whether a product of `rows` rows of weights of type `W` takes the broadcast form here
/// (switched on, enough rows for `W`, and the CPU's widest ISA is AVX2).
fn takes_broadcast<W: Weight>(rows: usize) -> bool {
    rows >= W::BROADCAST_MIN_ROWS
        && crate::kernels::switch::current().broadcast
        && crate::kernels::simd::vector_isas().first() == Some(&crate::kernels::simd::VectorIsa::Avx2)
}

/// Whether the kernel takes `rows` rows of `dtype` weights in its broadcast form (for reports).
pub fn broadcast_form_for(rows: usize, dtype: DType) -> bool {
    match dtype {
        DType::F32 => takes_broadcast::<f32>(rows),
        DType::BF16 => takes_broadcast::<bf16>(rows),
        _ => false,
    }
}

/// The widest kernel this CPU runs, in the form that pays at `m` rows.
fn select_kernel<W: Weight>(m: usize) -> Kernel<W> {
    let form = if takes_broadcast::<W>(m) { Form::Broadcast } else { Form::Dot };
    kernel_for(crate::kernels::simd::vector_isas().first().copied(), form)
}

/// `yt (n_local, m)` for the rows of `w` given, one dot product at a time (the reference path).
unsafe fn portable_rows<W: Weight>(x: &[f32], m: usize, k: usize, w: &[W], yt: &mut [f32]) {
    let n = w.len() / k;
    for j in 0..n {
        for i in 0..m {
            let (xr, wr) = (&x[i * k..(i + 1) * k], &w[j * k..(j + 1) * k]);
            yt[j * m + i] = xr.iter().zip(wr).map(|(a, b)| a * b.f32()).sum();
        }
    }
}

/// The kernel, written once over a vector ISA (`crate::kernels::simd::isa`) and compiled for each behind
/// its `#[target_feature]` entry point.
#[cfg(target_arch = "x86_64")]
mod vector {
    use super::Weight;
    use crate::kernels::simd::isa::{Avx2, Avx512, Isa};

    /// The kernel's blocking per ISA, and how it loads `Weight`s into lanes.
    pub trait Blocking: Isa {
        /// Rows of `x` (at most 6) and of `w` (at most 4, dividing `TASK_ROWS`) per register
        /// block, sized to the register file: the block's accumulators plus `w`'s vectors and
        /// one of `x`.
        const ROWS_X: usize;
        const ROWS_W: usize;
        /// Columns of K per tile: the tile of up to 32 rows of `x` and `ROWS_W` rows of `w`
        /// stays in cache while every row block passes over it.
        const KC: usize;
        unsafe fn load_w<W: Weight>(p: *const W) -> Self::V;
    }

    /// 6 x 4 zmm accumulators, 10 loads per 24 FMAs, and M = 30 (a frame pass) splits into
    /// five full blocks; 30 x 256 f32 of `x` (30 KiB) fit a 48 KiB L1.
    impl Blocking for Avx512 {
        const ROWS_X: usize = 6;
        const ROWS_W: usize = 4;
        const KC: usize = 256;
        #[inline(always)]
        unsafe fn load_w<W: Weight>(p: *const W) -> Self::V {
            W::load16(p)
        }
    }

    /// 16 ymm registers: 4 x 3 accumulators + 3 of `w` + 1 of `x` (7 loads per 12 FMAs; 2 x 4
    /// measured the same on a Zen 3, within that box's noise). K tiles of 512: `x`'s tile
    /// (60 KiB at 30 rows) streams from L2, and on that Zen 3 the 30-row shapes ran ~1.25x
    /// faster (best of 25) than with tiles of 128 that fit its 32 KiB L1, as the tile calls and
    /// their parked accumulators are amortised over 4x the FMAs; 1024..8192 were no better.
    impl Blocking for Avx2 {
        const ROWS_X: usize = 4;
        const ROWS_W: usize = 3;
        const KC: usize = 512;
        #[inline(always)]
        unsafe fn load_w<W: Weight>(p: *const W) -> Self::V {
            W::load8(p)
        }
    }

    /// # Safety
    /// The CPU must have AVX-512F (`Avx512::available`).
    #[target_feature(enable = "avx512f")]
    pub unsafe fn rows_avx512<W: Weight>(x: &[f32], m: usize, k: usize, w: &[W], yt: &mut [f32]) {
        rows::<Avx512, W>(x, m, k, w, yt)
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA (`Avx2::available`).
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn rows_avx2<W: Weight>(x: &[f32], m: usize, k: usize, w: &[W], yt: &mut [f32]) {
        rows::<Avx2, W>(x, m, k, w, yt)
    }

    /// `yt (n_local, m)`: `ROWS_W` rows of `w` at a time against every `ROWS_X`-row block of
    /// `x`, over K in tiles of `KC` so that the tile of every row of `x` and of the rows of `w`
    /// stay in cache while all row blocks pass; W streams from memory once. Each row block's
    /// vector accumulators are parked between tiles.
    #[inline(always)]
    unsafe fn rows<I: Blocking, W: Weight>(x: &[f32], m: usize, k: usize, w: &[W], yt: &mut [f32]) {
        let n = w.len() / k;
        let full = k - k % I::LANES;
        // Parked accumulators, ROWS_X x ROWS_W per row block (row-major), kept small so
        // that they share L1 with the tiles.
        let block = I::ROWS_X * I::ROWS_W;
        let mut acc = vec![I::zero(); m.div_ceil(I::ROWS_X) * block];
        let mut j = 0;
        while j < n {
            let nr = I::ROWS_W.min(n - j);
            acc.iter_mut().for_each(|a| *a = I::zero());
            let mut c0 = 0;
            while c0 < full {
                let c1 = (c0 + I::KC).min(full);
                for (ib, acc_block) in acc.chunks_exact_mut(block).enumerate() {
                    let i = ib * I::ROWS_X;
                    let p = Block { i, j, k, c0, c1 };
                    match (I::ROWS_X.min(m - i), nr) {
                        (1, 1) => tile::<I, W, 1, 1>(x, w, p, acc_block),
                        (1, 2) => tile::<I, W, 1, 2>(x, w, p, acc_block),
                        (1, 3) => tile::<I, W, 1, 3>(x, w, p, acc_block),
                        (1, 4) => tile::<I, W, 1, 4>(x, w, p, acc_block),
                        (2, 1) => tile::<I, W, 2, 1>(x, w, p, acc_block),
                        (2, 2) => tile::<I, W, 2, 2>(x, w, p, acc_block),
                        (2, 3) => tile::<I, W, 2, 3>(x, w, p, acc_block),
                        (2, 4) => tile::<I, W, 2, 4>(x, w, p, acc_block),
                        (3, 1) => tile::<I, W, 3, 1>(x, w, p, acc_block),
                        (3, 2) => tile::<I, W, 3, 2>(x, w, p, acc_block),
                        (3, 3) => tile::<I, W, 3, 3>(x, w, p, acc_block),
                        (3, 4) => tile::<I, W, 3, 4>(x, w, p, acc_block),
                        (4, 1) => tile::<I, W, 4, 1>(x, w, p, acc_block),
                        (4, 2) => tile::<I, W, 4, 2>(x, w, p, acc_block),
                        (4, 3) => tile::<I, W, 4, 3>(x, w, p, acc_block),
                        (4, 4) => tile::<I, W, 4, 4>(x, w, p, acc_block),
                        (5, 1) => tile::<I, W, 5, 1>(x, w, p, acc_block),
                        (5, 2) => tile::<I, W, 5, 2>(x, w, p, acc_block),
                        (5, 3) => tile::<I, W, 5, 3>(x, w, p, acc_block),
                        (5, 4) => tile::<I, W, 5, 4>(x, w, p, acc_block),
                        (6, 1) => tile::<I, W, 6, 1>(x, w, p, acc_block),
                        (6, 2) => tile::<I, W, 6, 2>(x, w, p, acc_block),
                        (6, 3) => tile::<I, W, 6, 3>(x, w, p, acc_block),
                        (6, 4) => tile::<I, W, 6, 4>(x, w, p, acc_block),
                        _ => unreachable!("register blocks are at most 6 x 4"),
                    }
                }
                c0 = c1;
            }
            // Horizontal sums, plus the K tail past the last whole vector.
            for (ib, acc_block) in acc.chunks_exact(block).enumerate() {
                let i = ib * I::ROWS_X;
                for a in 0..I::ROWS_X.min(m - i) {
                    for b in 0..nr {
                        let mut s = I::sum(acc_block[a * I::ROWS_W + b]);
                        for t in full..k {
                            s += x[(i + a) * k + t] * w[(j + b) * k + t].f32();
                        }
                        yt[(j + b) * m + i + a] = s;
                    }
                }
            }
            j += nr;
        }
    }

    /// Where a register block sits: rows `i..` of x, rows `j..` of w (row length `k`), over
    /// columns `c0..c1` (multiples of the lane count).
    #[derive(Clone, Copy)]
    struct Block {
        i: usize,
        j: usize,
        k: usize,
        c0: usize,
        c1: usize,
    }

    /// `A` rows of `x` times `B` rows of `w` over the block's columns: the A·B accumulators
    /// come in from `parked`, live in registers over the tile, and go back.
    #[inline(always)]
    unsafe fn tile<I: Blocking, W: Weight, const A: usize, const B: usize>(x: &[f32], w: &[W], p: Block, parked: &mut [I::V]) {
        let Block { i, j, k, c0, c1 } = p;
        assert!((i + A) * k <= x.len() && (j + B) * k <= w.len() && c1 <= k && c0 % I::LANES == 0 && (c1 - c0) % I::LANES == 0);
        assert!(A <= I::ROWS_X && B <= I::ROWS_W && parked.len() == I::ROWS_X * I::ROWS_W);
        let (xp, wp) = (x.as_ptr(), w.as_ptr());
        let mut acc = [[I::zero(); B]; A];
        for a in 0..A {
            for b in 0..B {
                acc[a][b] = parked[a * I::ROWS_W + b];
            }
        }
        let mut c = c0;
        while c < c1 {
            let mut wv = [I::zero(); B];
            for b in 0..B {
                wv[b] = I::load_w(wp.add((j + b) * k + c));
            }
            for a in 0..A {
                let xv = I::load(xp.add((i + a) * k + c));
                for b in 0..B {
                    acc[a][b] = I::fmadd(xv, wv[b], acc[a][b]);
                }
            }
            c += I::LANES;
        }
        for a in 0..A {
            for b in 0..B {
                parked[a * I::ROWS_W + b] = acc[a][b];
            }
        }
    }

    /// The broadcast form's blocking per ISA (AVX2 only: no AVX-512 machine was at hand to
    /// measure it on, so there the dot form above runs at every row count).
    pub trait Panels: Isa {
        /// Rows of `w` per panel: their broadcasts times `GROUP` vectors of `x` fill the
        /// register file (AVX2: 6 x 2 accumulators + 2 of `x` + 1 broadcast = 15 ymm).
        const ROWS_W: usize;
        /// Columns of K per tile: a strip's tile of `w` (6 x 512 f32, 12 KiB) is reread from
        /// cache by the second group. Measured on a Zen 3 at 30 rows: 512 ≥ 256 > 128, and the
        /// tile loop outermost (`x`'s tile in L1 across strips) was no better.
        const KC: usize;
        /// `acc[v] += w · x[v]` for the weight at `p` broadcast (`Weight::fma8`).
        unsafe fn fma_w<W: Weight, const G: usize>(p: *const W, x: &[Self::V; G], acc: &mut [Self::V; G]);
    }

    /// Vectors of packed `x` per panel.
    const GROUP: usize = 2;

    impl Panels for Avx2 {
        const ROWS_W: usize = 6;
        const KC: usize = 512;
        #[inline(always)]
        unsafe fn fma_w<W: Weight, const G: usize>(p: *const W, x: &[Self::V; G], acc: &mut [Self::V; G]) {
            W::fma8(p, x, acc)
        }
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA (`Avx2::available`).
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn broadcast_avx2<W: Weight>(xt: &[f32], mp: usize, k: usize, w: &[W], yt: &mut [f32]) {
        broadcast_rows::<Avx2, W>(xt, mp, k, w, yt)
    }

    /// The broadcast form: `yt (n_local, mp)` from `xt`, that is `x` packed transposed with MP
    /// its row count rounded up to whole vectors, a group of lanes at a time
    /// (`pack_transposed`), so that a vector holds one column of
    /// `x` for 8 rows and each weight is broadcast against `GROUP` of them. The accumulators
    /// are whole outputs, not partial dot products: a panel covers 16 rows of `x` per weight
    /// read, needs no horizontal sums, and loads `x` twice per 12 FMAs where the dot form loads
    /// it 4 times (from L2 at 30 rows). Per strip of `ROWS_W` rows of `w`, over K in tiles of
    /// `KC`, every group of packed `x` in turn; the accumulators live in `yt` between tiles.
    #[inline(always)]
    unsafe fn broadcast_rows<I: Panels, W: Weight>(xt: &[f32], mp: usize, k: usize, w: &[W], yt: &mut [f32]) {
        let n = w.len() / k;
        assert!(xt.len() == k * mp && yt.len() == n * mp && mp.is_multiple_of(I::LANES) && GROUP * I::LANES == super::GROUP_LANES);
        let yp = yt.as_mut_ptr();
        let mut j = 0;
        while j < n {
            let nr = I::ROWS_W.min(n - j);
            let mut c0 = 0;
            while c0 < k {
                let c1 = (c0 + I::KC).min(k);
                let mut g = 0;
                while g < mp {
                    let p = Panel { j, k, c0, c1, g, mp };
                    match (nr, ((mp - g) / I::LANES).min(GROUP)) {
                        (1, 1) => panel::<I, W, 1, 1>(xt, w, p, yp),
                        (2, 1) => panel::<I, W, 2, 1>(xt, w, p, yp),
                        (3, 1) => panel::<I, W, 3, 1>(xt, w, p, yp),
                        (4, 1) => panel::<I, W, 4, 1>(xt, w, p, yp),
                        (5, 1) => panel::<I, W, 5, 1>(xt, w, p, yp),
                        (6, 1) => panel::<I, W, 6, 1>(xt, w, p, yp),
                        (1, 2) => panel::<I, W, 1, 2>(xt, w, p, yp),
                        (2, 2) => panel::<I, W, 2, 2>(xt, w, p, yp),
                        (3, 2) => panel::<I, W, 3, 2>(xt, w, p, yp),
                        (4, 2) => panel::<I, W, 4, 2>(xt, w, p, yp),
                        (5, 2) => panel::<I, W, 5, 2>(xt, w, p, yp),
                        (6, 2) => panel::<I, W, 6, 2>(xt, w, p, yp),
                        _ => unreachable!("panels are at most 6 rows of w by 2 vectors"),
                    }
                    g += GROUP * I::LANES;
                }
                c0 = c1;
            }
            j += nr;
        }
    }

    /// Where a panel sits: rows `j..` of `w` (row length `k`) over columns `c0..c1`, against
    /// lanes `g..` of packed `x`, whose rows are `mp` long, as `yt`'s are.
    #[derive(Clone, Copy)]
    struct Panel {
        j: usize,
        k: usize,
        c0: usize,
        c1: usize,
        g: usize,
        mp: usize,
    }

    /// `B` rows of `w` times `G` vectors of packed `x`, added to `yt`'s rows `j..j + B`,
    /// lanes `g..`, through `yp` (`yt`'s start; `broadcast_rows` checked its length).
    #[inline(always)]
    unsafe fn panel<I: Panels, W: Weight, const B: usize, const G: usize>(xt: &[f32], w: &[W], p: Panel, yp: *mut f32) {
        let Panel { j, k, c0, c1, g, mp } = p;
        assert!(c1 <= k && k * mp <= xt.len() && (j + B) * k <= w.len() && g + G * I::LANES <= mp && G * I::LANES <= super::GROUP_LANES);
        let (xp, wp) = (xt.as_ptr(), w.as_ptr());
        // The first tile starts the sums (`yt` is not zeroed); later ones add to what the
        // earlier tiles left in `yt`.
        let mut acc = [[I::zero(); G]; B];
        if c0 > 0 {
            for b in 0..B {
                for v in 0..G {
                    acc[b][v] = I::load(yp.add((j + b) * mp + g + v * I::LANES));
                }
            }
        }
        // The group's (k, width) block of the group-major packing (`pack_transposed`).
        let width = super::GROUP_LANES.min(mp - g);
        let xg = xp.add(g * k);
        // A bf16 weight is read with the one before it (`Weight::fma8`), so the slice's
        // first weight, in the first column of the first strip, is widened alone.
        let starts_slice = W::READS_BEFORE && j == 0 && c0 == 0;
        let wc = |c: usize| wp.add(j * k + c);
        if starts_slice {
            panel_column::<I, W, B, G, true>(xg, wc(0), k, &mut acc);
        }
        for c in c0 + starts_slice as usize..c1 {
            panel_column::<I, W, B, G, false>(xg.add(c * width), wc(c), k, &mut acc);
        }
        for b in 0..B {
            for v in 0..G {
                I::store(yp.add((j + b) * mp + g + v * I::LANES), acc[b][v]);
            }
        }
    }

    /// One column of a panel: `G` vectors of packed `x` at `xc`, times each of the `B` rows'
    /// weights (row `b`'s at `wc + b * k`), broadcast (`WIDEN_ALONE`: widened as a scalar, not
    /// read as a pair), added to the accumulators.
    #[inline(always)]
    unsafe fn panel_column<I: Panels, W: Weight, const B: usize, const G: usize, const WIDEN_ALONE: bool>(
        xc: *const f32,
        wc: *const W,
        k: usize,
        acc: &mut [[I::V; G]; B],
    ) {
        let mut xv = [I::zero(); G];
        for v in 0..G {
            xv[v] = I::load(xc.add(v * I::LANES));
        }
        for b in 0..B {
            let p = wc.add(b * k);
            if WIDEN_ALONE {
                let wb = I::splat((*p).f32());
                for v in 0..G {
                    acc[b][v] = I::fmadd(wb, xv[v], acc[b][v]);
                }
            } else {
                I::fma_w(p, &xv, &mut acc[b]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(x: &[f32], w: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut y = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                y[i * n + j] = (0..k).map(|t| x[i * k + t] as f64 * w[j * k + t] as f64).sum::<f64>() as f32;
            }
        }
        y
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len).map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 2001) as f32 / 1000.0 - 1.0).collect()
    }

    #[test]
    fn matches_a_plain_dot_product_on_edge_shapes() {
        // Row counts and widths that leave partial register blocks, panels and groups, a K
        // tail, several K tiles (past 512) and a strip of w cut short (n not a multiple of 6).
        let shapes = [
            (1, 16, 4),
            (3, 2048, 37),
            (30, 128, 512),
            (5, 19, 6),
            (32, 160, 9),
            (7, 8, 3),
            (30, 300, 13),
            (9, 1100, 7),
            (17, 520, 25),
            (24, 33, 11),
        ];
        for &(m, k, n) in &shapes {
            let (x, w) = (values(m * k, 1), values(n * k, 7));
            let want = reference(&x, &w, m, k, n);
            // Every kernel this CPU runs, in both forms (an AVX-512 machine checks its AVX2
            // variants too), and the portable loops.
            let kernels = || {
                crate::kernels::simd::vector_isas()
                    .iter()
                    .map(|&i| Some(i))
                    .chain([None])
                    .flat_map(|isa| [(isa, Form::Dot), (isa, Form::Broadcast)])
            };
            for (isa, form) in kernels() {
                for (a, b) in matmul_t_with::<_, f32>(kernel_for(isa, form), &x, &w, m, k, n, &Epilogue::NONE).iter().zip(&want) {
                    assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{isa:?} {form:?} ({m},{k},{n}): {a} vs {b}");
                }
            }
            let wb: Vec<bf16> = w.iter().map(|v| bf16::from_f32(*v)).collect();
            let wr: Vec<f32> = wb.iter().map(|v| v.to_f32()).collect();
            let want = reference(&x, &wr, m, k, n);
            for (isa, form) in kernels() {
                let wide = matmul_t_with::<_, f32>(kernel_for(isa, form), &x, &wb, m, k, n, &Epilogue::NONE);
                for (a, b) in wide.iter().zip(&want) {
                    assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{isa:?} {form:?} bf16 ({m},{k},{n}): {a} vs {b}");
                }
                // bf16 outputs, rounded in the tasks: each the f32 sum's rounding, in its place.
                let narrow = matmul_t_with::<_, bf16>(kernel_for(isa, form), &x, &wb, m, k, n, &Epilogue::NONE);
                assert!(narrow.iter().zip(&wide).all(|(a, b)| *a == bf16::from_f32(*b)), "{isa:?} {form:?} bf16 output ({m},{k},{n})");
            }
        }
    }

    #[test]
    fn the_broadcast_form_is_taken_from_its_row_count_per_weight_type_and_applies_the_epilogue() {
        assert_eq!(select_kernel::<f32>(BROADCAST_MIN_ROWS_F32 - 1).packed_lanes, None);
        assert_eq!(select_kernel::<bf16>(BROADCAST_MIN_ROWS_BF16 - 1).packed_lanes, None);
        let avx2_first = crate::kernels::simd::vector_isas().first() == Some(&crate::kernels::simd::VectorIsa::Avx2);
        assert_eq!(select_kernel::<f32>(BROADCAST_MIN_ROWS_F32).packed_lanes.is_some(), avx2_first);
        assert_eq!(select_kernel::<bf16>(BROADCAST_MIN_ROWS_BF16).packed_lanes.is_some(), avx2_first);
        // Bias and gelu on the padded transposed output: the rows past m are dropped.
        let (m, k, n) = (30, 64, 24);
        let (x, w, bias) = (values(m * k, 2), values(n * k, 4), values(n, 6));
        let epi = Epilogue { bias: Some(&bias), gelu: true };
        let plain = reference(&x, &w, m, k, n);
        let got = matmul_t_with::<_, f32>(
            kernel_for(crate::kernels::simd::vector_isas().first().copied(), Form::Broadcast),
            &x,
            &w,
            m,
            k,
            n,
            &epi,
        );
        for (idx, (a, b)) in got.iter().zip(&plain).enumerate() {
            let want = epi.apply(idx % n, *b);
            assert!((a - want).abs() <= 1e-4 * (1.0 + want.abs()), "({}, {}): {a} vs {want}", idx / n, idx % n);
        }
    }
}
