//! The prefill's matmuls, `y = gelu?(x · Wᵀ + b)` with `x` (M, K) of many rows and `W` (N, K)
//! as `nn.Linear` stores it, on the register tiles the tokenizer's convolutions run on
//! (`kernels::tiles`): x's rows are the tiles' broadcast operand and W, packed once per call
//! into strips of NR rows transposed (`pack_strips`, into the kept buffer), their lanes, so
//! each output row's NR consecutive features are one tile row. Each task adds bias and gelu
//! to its own outputs after its last k block, while they are in L2 (candle adds the bias and
//! the gelu as two more passes over the output). bf16 weights are widened as they are packed
//! and the sums kept in f32, rounded once at the end. Products run here on AVX-512 only (`isa`).
//!
//! Why: at the real-size prefill's shapes (1521 rows; 2048x2048, 2048->8192, 8192->2048)
//! candle's gemm (the `gemm` crate) reached 190–330 GFLOP/s against a 370–450 FMA probe on
//! an AMD EPYC Zen 5 (AVX-512, 2 threads), an eighth of its time packing (perf, prefill); the
//! tiles ran the first two x1.08–1.29 faster in f32 but fc2's 8192 columns at a median x0.95
//! (so those stay on candle's gemm: `MAX_K_F32`), and bf16 x1.05–1.41 faster than the widened
//! f32 gemm (`cargo bench -p uniworld-model --bench linear`, the two alternated per repetition).
//! Results are the same sums in the same order at any thread count.
//!
//! A layer may hold W packed once, at load (`PackedLinear`, what the backbone's layers do where
//! `packs`): then every product of it takes the tiles, a step's few rows included (at 30 rows
//! the per-call packing had cost twice the product; over packed W the tiles ran x1.6–1.9
//! faster than the small-M kernel there, x1.2–1.3 at 3 rows, with the panel's rows asked in
//! ahead as they stream from memory), and fc2's 8192 columns too (x0.98–1.10 of candle's gemm).

use super::tiles::{
    multiply, strip_width, tile_rows, KeptBuffer, Line, PackedWeights, SharedOut, Strip, CHANNEL_BLOCKS, KC, LINE, STRIPS_PER_TASK,
};
use crate::kernels::simd::VectorIsa;
use candle_core::{backend::BackendStorage, CpuStorage, DType, Layout, Result, Shape, Tensor};
use half::bf16;
use rayon::prelude::*;

/// Rows of `x` from which the tiles take a product: one task's rows (16 tiles of 8 on
/// AVX-512); below that packing W costs more of the call, and the step loop's few rows are
/// `small_m`'s.
pub const MIN_ROWS: usize = 128;

/// Columns of `x` beyond which f32 products stay on candle's gemm: at fc2's 8192 the tiles
/// ran x0.90–1.11 of its speed, median x0.95 (twelve runs of the linear bench on the AMD EPYC
/// Zen 5 box; at 2048, x1.08–1.29). bf16 products take the tiles at any K (fc2's ran x1.05
/// faster than the widened f32 gemm, which copies W per call).
pub const MAX_K_F32: usize = 4096;

/// Whether the tiles take `x · Wᵀ`: switched on, AVX-512 here (`isa`), CPU, no gradient, f32 x f32
/// or bf16 x bf16 (the latter where AMX does not take it), contiguous, at least `MIN_ROWS`
/// rows, f32 at most `MAX_K_F32` columns, and a weight of at least `small_m::MIN_WEIGHT_ELEMS` (the small presets' linears stay
/// on candle's gemm, so their shipped results keep their bits).
pub fn applies(x: &Tensor, w: &Tensor) -> Result<bool> {
    let k = x.dim(candle_core::D::Minus1)?;
    let rows = x.elem_count() / k.max(1);
    let dtypes = matches!((x.dtype(), w.dtype()), (DType::F32, DType::F32) | (DType::BF16, DType::BF16));
    Ok(crate::kernels::switch::current().large_m
        && isa().is_some()
        && dtypes
        && !(x.dtype() == DType::BF16 && crate::kernels::amx::available())
        && rows >= MIN_ROWS
        && (x.dtype() == DType::BF16 || k <= MAX_K_F32)
        && super::linear_operands_fit(x, w, k)?)
}

/// Whether this CPU runs the tiles' products at all (switch aside).
pub fn runs_here() -> bool {
    isa().is_some()
}

/// The ISA the tiles take products on: AVX-512 only. They were measured against candle's
/// gemm there; on an AVX2-only CPU (6 x 16 tiles) that comparison has not been run, so those
/// products stay on candle's gemm (the tests still check the AVX2 tiles' sums).
fn isa() -> Option<VectorIsa> {
    crate::kernels::simd::vector_isas().first().copied().filter(|i| *i == VectorIsa::Avx512)
}

/// `gelu?(x · Wᵀ + b)` over `x` (…, K) flattened to rows, reshaped back to (…, N), in x's
/// dtype. Needs `applies(x, w)`.
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, gelu: bool) -> Result<Tensor> {
    super::rows_through(x, w, bias, &LargeM { gelu })
}

struct LargeM {
    gelu: bool,
}

/// A linear layer's W (N, K) packed once, at load, into the tiles' strips (`pack_strips`),
/// with its bias: every product of the layer, the step loop's few rows included, then takes
/// the tiles without a per-call copy of W (at a frame pass's 30 rows that copy cost twice the
/// product itself). Holds the only copy of W where the layer keeps no plain one: `unpacked`
/// gives it back.
pub struct PackedLinear {
    panels: Vec<Line>,
    bias: Option<Vec<f32>>,
    n: usize,
    k: usize,
    isa: VectorIsa,
}

impl std::fmt::Debug for PackedLinear {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedLinear({} -> {}, {:?})", self.k, self.n, self.isa)
    }
}

/// Whether `w` is packed at load (`PackedLinear::pack`): the tiles and packing switched on, the tiles running here
/// (`isa`), an f32 matrix on the CPU, no gradient tracked (so no trained `Var`), contiguous, and
/// at least `small_m::MIN_WEIGHT_ELEMS` values (the small presets keep candle's paths and bits).
pub fn packs(w: &Tensor) -> bool {
    let on = crate::kernels::switch::current();
    on.large_m && on.packed && isa().is_some() && w.dtype() == DType::F32 && super::linear_weight_fits(w)
}

impl PackedLinear {
    /// W (N, K) and its bias (N) packed, where `packs(w)`; else `None`.
    pub fn pack(w: &Tensor, bias: Option<&Tensor>) -> Result<Option<Self>> {
        let Some(isa) = isa().filter(|_| packs(w)) else { return Ok(None) };
        // `packs` asked for at least MIN_WEIGHT_ELEMS values, so K > 0.
        let (n, k) = w.dims2()?;
        let bias = match bias {
            Some(b) if b.dims1()? != n => candle_core::bail!("large-m packing: the bias must be {n} values, got {:?}", b.dims()),
            Some(b) => Some(b.to_dtype(DType::F32)?.to_vec1::<f32>()?),
            None => None,
        };
        let (storage, layout) = w.storage_and_layout();
        let candle_core::Storage::Cpu(CpuStorage::F32(v)) = &*storage else { candle_core::bail!("large-m packing: f32 CPU W expected") };
        let Some((w0, w1)) = layout.contiguous_offsets() else { candle_core::bail!("large-m packing: contiguous W expected") };
        Ok(Some(Self::from_rows(isa, &v[w0..w1], bias, (n, k))))
    }

    /// W's `n` rows of `k` packed for `isa`'s tiles.
    fn from_rows(isa: VectorIsa, w: &[f32], bias: Option<Vec<f32>>, (n, k): (usize, usize)) -> Self {
        assert!(w.len() == n * k && bias.as_ref().is_none_or(|b| b.len() == n), "large-m packing: W or bias of the wrong size");
        let nr = strip_width(isa);
        let len = n.div_ceil(nr) * k * nr;
        let mut panels = vec![Line([0.0; LINE]); len.div_ceil(LINE)];
        // SAFETY: `panels` holds len.div_ceil(LINE)·LINE ≥ len floats.
        let dest = unsafe { std::slice::from_raw_parts_mut(panels.as_mut_ptr() as *mut f32, len) };
        pack_strips(w, n, k, nr, dest);
        Self { panels, bias, n, k, isa }
    }

    /// (N, K).
    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    fn panels(&self) -> &[f32] {
        let len = self.n.div_ceil(strip_width(self.isa)) * self.k * strip_width(self.isa);
        // SAFETY: `pack` sized `panels` to at least `len` floats.
        unsafe { std::slice::from_raw_parts(self.panels.as_ptr() as *const f32, len) }
    }

    /// W (N, K) and the bias back, as `pack` took them, for the paths that take the plain form.
    pub fn unpacked(&self) -> Result<(Tensor, Option<Tensor>)> {
        let (n, k, nr) = (self.n, self.k, strip_width(self.isa));
        let panels = self.panels();
        let mut w = vec![0f32; n * k];
        w.par_chunks_mut(k * nr).enumerate().for_each(|(s, rows)| {
            for (j, row) in rows.chunks_mut(k).enumerate() {
                row.iter_mut().zip(panels[s * k * nr + j..].iter().step_by(nr)).for_each(|(d, v)| *d = *v);
            }
        });
        let dev = candle_core::Device::Cpu;
        Ok((Tensor::from_vec(w, (n, k), &dev)?, self.bias.as_ref().map(|b| Tensor::from_vec(b.clone(), n, &dev)).transpose()?))
    }

    /// gelu?(x · Wᵀ + b) over f32 `x` (…, K) on the CPU, reshaped back to (…, N).
    pub fn forward(&self, x: &Tensor, gelu: bool) -> Result<Tensor> {
        let k = x.dim(candle_core::D::Minus1)?;
        if k != self.k || x.dtype() != DType::F32 || !x.device().is_cpu() {
            candle_core::bail!(
                "large-m packed linear: f32 CPU x of {} columns expected, got {:?} {:?} {:?}",
                self.k,
                x.dtype(),
                x.dims(),
                x.device()
            );
        }
        let mut out_dims = x.dims().to_vec();
        *out_dims.last_mut().expect("rank >= 1") = self.n;
        x.contiguous()?.reshape((x.elem_count() / k, k))?.apply_op1_no_bwd(&PackedOp { w: self, gelu })?.reshape(out_dims)
    }
}

/// `PackedLinear::forward`'s custom op over x's rows.
struct PackedOp<'a> {
    w: &'a PackedLinear,
    gelu: bool,
}

impl candle_core::CustomOp1 for PackedOp<'_> {
    fn name(&self) -> &'static str {
        "large-m-packed-linear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (m, k) = l.shape().dims2()?;
        let x = super::contiguous_f32(s, l, "large-m packed linear", "x")?;
        let w = self.w;
        let y = tiles_on_panels(w.isa, x, w.panels(), w.bias.as_deref(), self.gelu, (m, k, w.n));
        Ok((CpuStorage::F32(y), Shape::from((m, w.n))))
    }
}

/// The f32 values of a contiguous f32 or bf16 operand (`what` names it in errors).
fn widened<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<std::borrow::Cow<'a, [f32]>> {
    let Some((a, b)) = l.contiguous_offsets() else { candle_core::bail!("large-m matmul: contiguous {what} expected") };
    Ok(match s {
        CpuStorage::F32(v) => std::borrow::Cow::Borrowed(&v[a..b]),
        CpuStorage::BF16(v) => std::borrow::Cow::Owned(v[a..b].par_iter().map(|v| v.to_f32()).collect()),
        _ => candle_core::bail!("large-m matmul: f32 or bf16 {what} expected, got {:?}", s.dtype()),
    })
}

impl LargeM {
    fn run(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bias: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, k) = xl.shape().dims2()?;
        let (n, wk) = wl.shape().dims2()?;
        let Some(isa) = isa().filter(|_| wk == k) else { candle_core::bail!("large-m matmul: needs AVX-512F and W (N, {k})") };
        let Some((w0, w1)) = wl.contiguous_offsets() else { candle_core::bail!("large-m matmul: contiguous W expected") };
        if k == 0 {
            candle_core::bail!("large-m matmul: x and W have no columns (K = 0)");
        }
        let bias = bias.map(|(s, l)| widened(s, l, "bias")).transpose()?;
        if bias.as_ref().is_some_and(|b| b.len() != n) {
            candle_core::bail!("large-m matmul: the bias must be {n} values");
        }
        let x = widened(xs, xl, "x")?;
        let y = match ws {
            CpuStorage::F32(w) => tiles_linear(isa, &x, &w[w0..w1], bias.as_deref(), self.gelu, (m, k, n)),
            CpuStorage::BF16(w) => tiles_linear(isa, &x, &w[w0..w1], bias.as_deref(), self.gelu, (m, k, n)),
            _ => candle_core::bail!("large-m matmul: f32 or bf16 W expected, got {:?}", ws.dtype()),
        };
        let out = match xs.dtype() {
            DType::BF16 => CpuStorage::BF16(y.par_iter().map(|v| bf16::from_f32(*v)).collect()),
            _ => CpuStorage::F32(y),
        };
        Ok((out, Shape::from((m, n))))
    }
}

optional_third_operand!(LargeM, "large-m-matmul-t", "large-m-matmul-t-bias");

/// A weight element the packing widens to f32.
trait Widen: Copy + Send + Sync {
    fn f32(self) -> f32;
}
impl Widen for f32 {
    fn f32(self) -> f32 {
        self
    }
}
impl Widen for bf16 {
    fn f32(self) -> f32 {
        self.to_f32()
    }
}

/// y (m, n) = gelu?(x (m, k) · wᵀ + bias), `w` n rows of k, packed for this call into the
/// kept buffer.
fn tiles_linear<W: Widen>(
    isa: VectorIsa,
    x: &[f32],
    w: &[W],
    bias: Option<&[f32]>,
    gelu: bool,
    (m, k, n): (usize, usize, usize),
) -> Vec<f32> {
    assert!(k > 0, "large-m tiles: K = 0");
    if m == 0 || n == 0 {
        return Vec::new();
    }
    let nr = strip_width(isa);
    // Panels from a cache line on, so that no tile load splits a line (a strip's k block,
    // kc·nr floats, is a whole number of lines on every ISA).
    let len = n.div_ceil(nr) * k * nr;
    let mut buffer = KeptBuffer::take(len + LINE);
    let skew = buffer.as_ptr().align_offset(LINE * 4).min(LINE);
    let panels = &mut buffer[skew..skew + len];
    pack_strips(w, n, k, nr, panels);
    let y = tiles_on_panels(isa, x, panels, bias, gelu, (m, k, n));
    buffer.give_back();
    y
}

/// y (m, n) = gelu?(x (m, k) · wᵀ + bias) from W packed by `pack_strips` into `panels`. Tasks:
/// chunks of up to STRIPS_PER_TASK strips of output features times groups of up to
/// CHANNEL_BLOCKS tiles of x's rows (so a task's outputs and its block of packed x stay in
/// L2), at least 4 per thread.
fn tiles_on_panels(
    isa: VectorIsa,
    x: &[f32],
    panels: &[f32],
    bias: Option<&[f32]>,
    gelu: bool,
    (m, k, n): (usize, usize, usize),
) -> Vec<f32> {
    assert!(k > 0, "large-m tiles: K = 0");
    let (nr, mc) = (strip_width(isa), CHANNEL_BLOCKS * tile_rows(isa));
    let (strips, groups) = (n.div_ceil(nr), m.div_ceil(mc));
    assert!(x.len() == m * k && panels.len() == strips * k * nr, "large-m tiles: operands of the wrong size");
    if m == 0 || n == 0 {
        return Vec::new();
    }
    let a = PackedWeights::new(isa, x, m, k);
    let want = (4 * rayon::current_num_threads()).div_ceil(groups);
    let per_task = STRIPS_PER_TASK.min(strips.div_ceil(want)).max(1);
    let chunks = strips.div_ceil(per_task);
    let mut out: Vec<f32> = Vec::with_capacity(m * n);
    let (panels_at, out_at) = (panels.as_ptr() as usize, SharedOut(out.as_mut_ptr()));
    // SAFETY: each task writes its own rows co0.. and columns first..last of `out`, all of
    // them (its first k block stores every one); every panel read lies inside `panels`.
    let task = |t: usize| unsafe {
        let o = out_at;
        let (chunk, group) = (t / groups, t % groups);
        let (first, co0) = (chunk * per_task * nr, group * mc);
        let last = n.min(first + per_task * nr);
        let rows = mc.min(m - co0);
        for k0 in (0..k).step_by(KC) {
            let kc = KC.min(k - k0);
            for q in (first..last).step_by(nr) {
                let strip = Strip {
                    a: a.block(k0).add(co0 * kc),
                    kc,
                    c_out: rows,
                    b: (panels_at as *const f32).add((q / nr * k + k0) * nr),
                    row: nr,
                    out: o.0.add(co0 * n),
                    first: k0 == 0,
                    bias: std::ptr::null(),
                    residual: std::ptr::null(),
                    x: q,
                    ow: n,
                    wp: n,
                    lanes: nr.min(last - q),
                    plane: n,
                    stream: true,
                };
                multiply(isa, &strip);
            }
        }
        for r in co0..co0 + rows {
            let y = std::slice::from_raw_parts_mut(o.0.add(r * n + first), last - first);
            if let Some(b) = bias {
                y.iter_mut().zip(&b[first..last]).for_each(|(v, b)| *v += b);
            }
            if gelu {
                crate::kernels::simd::gelu_in_place(y);
            }
        }
    };
    (0..chunks * groups).into_par_iter().for_each(task);
    // SAFETY: the tasks wrote all m·n values.
    unsafe { out.set_len(m * n) };
    out
}

/// w (n rows of k) as strips of `nr` rows transposed: strip s holds, per k, the nr values
/// w[s·nr + j][k] (zeros past the last row), so a tile reads a strip's k block forward.
fn pack_strips<W: Widen>(w: &[W], n: usize, k: usize, nr: usize, panels: &mut [f32]) {
    const KB: usize = 16;
    panels.par_chunks_mut(k * nr).enumerate().for_each(|(s, strip)| {
        let rows = nr.min(n - s * nr);
        for k0 in (0..k).step_by(KB) {
            let kb = KB.min(k - k0);
            let block = &mut strip[k0 * nr..(k0 + kb) * nr];
            for j in 0..nr {
                if j < rows {
                    let from = &w[(s * nr + j) * k + k0..][..kb];
                    block[j..].iter_mut().step_by(nr).zip(from).for_each(|(d, v)| *d = v.f32());
                } else {
                    block[j..].iter_mut().step_by(nr).for_each(|d| *d = 0.0);
                }
            }
        }
    });
}
#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Module;

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len).map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 2001) as f32 / 1000.0 - 1.0).collect()
    }

    /// gelu?(x · wᵀ + b) in f64, one output at a time.
    fn reference(x: &[f32], w: &[f32], b: &[f32], gelu: bool, (m, k, n): (usize, usize, usize)) -> Vec<f64> {
        let mut y = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                let dot: f64 = (0..k).map(|t| x[i * k + t] as f64 * w[j * k + t] as f64).sum::<f64>() + b[j] as f64;
                y[i * n + j] = if gelu { crate::kernels::simd::scalar_gelu(dot as f32) as f64 } else { dot };
            }
        }
        y
    }

    #[test]
    fn tiles_match_the_sums_on_edge_shapes_on_every_isa_here() {
        // Rows short of a tile and of a task, features short of a strip and of a task, k short
        // of and across a k block (KC = 512).
        for (m, k, n) in [(1, 3, 1), (13, 37, 50), (131, 600, 97), (257, 1100, 400)] {
            let (x, w, b) = (values(m * k, 1), values(n * k, 2), values(n, 3));
            let scale = (k as f64).sqrt();
            for gelu in [false, true] {
                let want = reference(&x, &w, &b, gelu, (m, k, n));
                for &isa in crate::kernels::simd::vector_isas() {
                    let got = tiles_linear(isa, &x, &w, Some(&b), gelu, (m, k, n));
                    assert_eq!(got.len(), m * n);
                    let worst = got.iter().zip(&want).map(|(g, w)| (*g as f64 - w).abs()).fold(0f64, f64::max);
                    assert!(worst <= 1e-5 * scale, "{isa:?} {m}x{k}x{n} gelu {gelu}: off by {worst}");
                }
            }
        }
    }

    #[test]
    fn weights_packed_at_load_give_the_per_call_sums_at_every_row_count_and_unpack_exactly() {
        // A step's 1, 3 and 30 rows, a tile row and one past it, a prefill-like 131; features
        // short of a strip; k across a k block.
        for (k, n) in [(37, 50), (600, 97)] {
            let (w, b) = (values(n * k, 2), values(n, 3));
            for &isa in crate::kernels::simd::vector_isas() {
                let packed = PackedLinear::from_rows(isa, &w, Some(b.clone()), (n, k));
                let (wt, bt) = packed.unpacked().unwrap();
                assert_eq!(wt.flatten_all().unwrap().to_vec1::<f32>().unwrap(), w, "{isa:?} W unpacks to itself");
                assert_eq!(bt.unwrap().to_vec1::<f32>().unwrap(), b);
                for m in [1, 3, 7, 8, 9, 30, 131] {
                    let x = values(m * k, 1);
                    for gelu in [false, true] {
                        let per_call = tiles_linear(isa, &x, &w, Some(&b), gelu, (m, k, n));
                        let at_load = tiles_on_panels(isa, &x, packed.panels(), packed.bias.as_deref(), gelu, (m, k, n));
                        assert_eq!(at_load, per_call, "{isa:?} {m}x{k}x{n} gelu {gelu}: the same sums in the same order");
                        let want = reference(&x, &w, &b, gelu, (m, k, n));
                        let worst = at_load.iter().zip(&want).map(|(g, w)| (*g as f64 - w).abs()).fold(0f64, f64::max);
                        assert!(worst <= 1e-5 * (k as f64).sqrt(), "{isa:?} {m}x{k}x{n}: off by {worst}");
                    }
                }
            }
        }
    }

    #[test]
    fn only_real_size_untrained_f32_weights_are_packed_and_the_packed_forward_checks_x() {
        let dev = candle_core::Device::Cpu;
        let (n, k) = (1024, 256); // n·k = MIN_WEIGHT_ELEMS
        let w = Tensor::from_vec(values(n * k, 3), (n, k), &dev).unwrap();
        assert_eq!(packs(&w), isa().is_some(), "a real-size f32 weight is packed where the tiles run");
        assert!(!packs(&w.narrow(0, 0, n / 2).unwrap().contiguous().unwrap()), "a small preset's weight is not");
        assert!(!packs(&w.to_dtype(DType::BF16).unwrap()), "bf16 weights keep their paths");
        assert!(!packs(&candle_core::Var::from_tensor(&w).unwrap()), "a trained Var is not");
        assert!(!packs(&w.t().unwrap()), "nor a non-contiguous one");
        let Some(p) = PackedLinear::pack(&w, None).unwrap() else { return };
        let x = Tensor::from_vec(values(2 * 30 * k, 9), (2, 30, k), &dev).unwrap();
        let got = p.forward(&x, false).unwrap();
        assert_eq!(got.dims(), &[2, 30, n]);
        let want = x.broadcast_matmul(&w.t().unwrap()).unwrap();
        let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-3, "{diff}");
        let err = p.forward(&x.narrow(2, 0, 100).unwrap(), false).unwrap_err().to_string();
        assert!(err.contains("256 columns"), "{err}");
        let err = p.forward(&x.to_dtype(DType::BF16).unwrap(), false).unwrap_err().to_string();
        assert!(err.contains("f32"), "{err}");
    }

    #[test]
    fn empty_products_are_empty_and_no_columns_is_an_error() {
        let dev = candle_core::Device::Cpu;
        for &isa in crate::kernels::simd::vector_isas() {
            assert!(tiles_linear(isa, &[], &values(5 * 4, 1), None, true, (0, 4, 5)).is_empty());
            assert!(tiles_linear::<f32>(isa, &values(3 * 4, 1), &[], None, true, (3, 4, 0)).is_empty());
        }
        if isa().is_some() {
            let err =
                linear(&Tensor::zeros((3, 0), DType::F32, &dev).unwrap(), &Tensor::zeros((5, 0), DType::F32, &dev).unwrap(), None, false);
            assert!(err.unwrap_err().to_string().contains("K = 0"));
        }
    }

    #[test]
    fn results_are_bit_identical_across_thread_counts_and_runs() {
        let (m, k, n) = (300, 1030, 200);
        let (x, w, b) = (values(m * k, 4), values(n * k, 5), values(n, 6));
        for &isa in crate::kernels::simd::vector_isas() {
            let run = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                pool.install(|| tiles_linear(isa, &x, &w, Some(&b), true, (m, k, n)))
            };
            let one = run(1);
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&one), bits(&run(3)), "{isa:?}: 1 vs 3 threads");
            assert_eq!(bits(&one), bits(&run(1)), "{isa:?}: run to run");
        }
    }

    #[test]
    fn a_kept_buffer_from_a_larger_call_leaves_no_trace() {
        let Some(&isa) = crate::kernels::simd::vector_isas().first() else { return };
        let big = (200, 700, 300);
        let _ = tiles_linear(isa, &values(big.0 * big.1, 7), &values(big.2 * big.1, 8), None, false, big);
        let (m, k, n) = (20, 50, 70);
        let (x, w, b) = (values(m * k, 9), values(n * k, 10), vec![0f32; n]);
        let want = reference(&x, &w, &b, false, (m, k, n));
        let got = tiles_linear(isa, &x, &w, None, false, (m, k, n));
        let worst = got.iter().zip(&want).map(|(g, w)| (*g as f64 - w).abs()).fold(0f64, f64::max);
        assert!(worst <= 1e-5 * (k as f64).sqrt(), "off by {worst}");
    }

    #[test]
    fn the_prefill_rows_take_the_tiles_and_agree_with_candle() {
        let dev = candle_core::Device::Cpu;
        let (m, k, n) = (MIN_ROWS + 5, 512, 1024);
        let x = Tensor::from_vec(values(m * k, 11), (1, m, k), &dev).unwrap();
        let w = Tensor::from_vec(values(n * k, 12), (n, k), &dev).unwrap();
        let b = Tensor::from_vec(values(n, 13), n, &dev).unwrap();
        let vector = isa().is_some();
        assert_eq!(applies(&x, &w).unwrap(), vector);
        assert!(!applies(&x.narrow(1, 0, MIN_ROWS - 1).unwrap(), &w).unwrap(), "fewer rows than a task stay off the tiles");
        assert!(
            !applies(
                &x.narrow(2, 0, 256).unwrap().contiguous().unwrap(),
                &w.narrow(1, 0, 256).unwrap().narrow(0, 0, 512).unwrap().contiguous().unwrap()
            )
            .unwrap(),
            "a small weight stays on candle's gemm"
        );
        let wide_k = MAX_K_F32 + 16;
        let (xk, wk) = (Tensor::zeros((m, wide_k), DType::F32, &dev).unwrap(), Tensor::zeros((64, wide_k), DType::F32, &dev).unwrap());
        assert!(!applies(&xk, &wk).unwrap(), "f32 beyond MAX_K_F32 columns stays on candle's gemm");
        let bf = |t: &Tensor| t.to_dtype(DType::BF16).unwrap();
        assert_eq!(applies(&bf(&xk), &bf(&wk)).unwrap(), vector && !crate::kernels::amx::available(), "bf16 takes the tiles at any K");
        let tracked = candle_core::Var::from_tensor(&x).unwrap();
        assert!(!applies(tracked.as_tensor(), &w).unwrap(), "no gradients through the tiles");
        if !vector {
            return;
        }
        let want = candle_nn::Linear::new(w.clone(), Some(b.clone())).forward(&x).unwrap();
        let got = linear(&x, &w, Some(&b), false).unwrap();
        assert_eq!(got.dims(), &[1, m, n]);
        let diff = (&got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff <= 1e-4, "vs candle: {diff}");
        let gelu = linear(&x, &w, Some(&b), true).unwrap();
        let want_gelu = crate::kernels::ops::gelu(&want).unwrap();
        let diff = (gelu - want_gelu).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff <= 1e-4, "gelu vs candle: {diff}");
    }

    #[test]
    fn bf16_is_the_f32_product_of_the_widened_values_rounded_once() {
        if isa().is_none() {
            return;
        }
        let dev = candle_core::Device::Cpu;
        let (m, k, n) = (MIN_ROWS, 512, 512);
        let x = Tensor::from_vec(values(m * k, 14), (m, k), &dev).unwrap().to_dtype(DType::BF16).unwrap();
        let w = Tensor::from_vec(values(n * k, 15), (n, k), &dev).unwrap().to_dtype(DType::BF16).unwrap();
        let b = Tensor::from_vec(values(n, 16), n, &dev).unwrap().to_dtype(DType::BF16).unwrap();
        assert_eq!(applies(&x, &w).unwrap(), !crate::kernels::amx::available());
        let f32_of = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
        let bits = |t: Tensor| f32_of(&t).flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        let wide = linear(&f32_of(&x), &f32_of(&w), Some(&f32_of(&b)), true).unwrap();
        assert_eq!(bits(linear(&x, &w, Some(&b), true).unwrap()), bits(wide.to_dtype(DType::BF16).unwrap()));
    }
}
