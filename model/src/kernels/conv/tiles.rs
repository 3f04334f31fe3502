//! The tokenizer's 3x3 convolutions (the ResnetBlocks', conv_in/out, Upsample's over the nearest
//! x2 input, Downsample's at stride 2) on the project's own register tiles, with no im2col: each
//! image is copied once as the conv reads it (zero-padded, upsampled, and at stride s split
//! into s·s phase planes, so that a strided tap still reads consecutive floats), and a tile's B
//! operand, tap (c, i, j) of a strip of consecutive pixels, is then one row of that copy at a
//! fixed offset. Per k block a strip's rows are gathered once into an aligned panel that every
//! output-channel block of the task then reads as one forward stream, while the rows of a strip
//! a few on are prefetched; the weights are packed once per call so a tile's broadcasts are one
//! forward stream too. The copy's buffer is kept from one conv to the next (`ReadCopy`). A
//! ResnetBlock's GroupNorm + SiLU is applied in that copy (`prologue`), so its output is never
//! written.
//!
//! Why: the im2col bands over gemm wrote and re-packed 9 copies of every input; here there are
//! none, and the Upsample convs no longer gather through the x2 index per pixel. Measured side
//! by side (`uniworld bench --tokenizer released --reps 3`, Intel Xeon AVX-512, 2 threads):
//! x1.14–1.29 faster per frame than the bands over gemm (before the strided convs joined them).
//! The 1x1 convs stay on gemm (their im2col is the image itself; the tiles ran them slower).
//! The panel: without it each k's row lay at its own tap offset, mostly across two cache lines
//! and fetched again from L2 by each of the 16 channel blocks; gathered once (1/16 of the reads)
//! into aligned lines, the conv ran a median x1.09–1.15 faster on AMD EPYC Zen 3, AVX2 (one 3x3
//! conv after GroupNorm at 128x256x448, 256x64x112, 512x32x56 and 128x128x224, five rounds
//! alternated in one sitting).
//!
//! Tiles: AVX-512 8 channels x 48 pixels (24 zmm accumulators), AVX2 6 x 16 (12 ymm); the
//! pixels are the vector lanes, so a tile adds onto NCHW output rows as they lie.

use super::gemm::SharedOut;
use super::geometry::Geometry;
use crate::kernels::norm::ChannelAffine;
use crate::kernels::simd::VectorIsa;
use rayon::prelude::*;

/// Rows of k (channels x taps) per block: each block is one pass of adds onto a task's output
/// tiles, and a task's block of packed weights (128 channels: 256 KiB) stays in L2. Tried on
/// the released tokenizer's shapes: 64 and 128 lose up to 30 % at 512 input channels.
const KC: usize = 512;
/// The widest strip of any ISA's tile (AVX-512: 3 vectors of 16).
const MAX_NR: usize = 48;
/// Floats in a cache line: a panel row is a whole number of them on every ISA.
const LINE: usize = 16;
/// Strips per task of the implicit conv, at most: 384 pixels on AVX-512.
const STRIPS_PER_TASK: usize = 8;
/// Tile-row blocks of output channels per task of the implicit conv (128 on AVX-512).
const CHANNEL_BLOCKS: usize = 16;
/// How many strips ahead a panel's gather asks for its rows into L2: a 3x3 conv's k block
/// reads ~170 rows of the input copy at once, more streams than the hardware prefetcher
/// follows, and at 256x448 the copy (59 MB at 128 channels) is past L3. Measured on AMD EPYC
/// Zen 5, AVX-512, one 3x3 conv after GroupNorm (`cargo bench --bench conv`, alternated five
/// rounds, one thread): 128x256x448 150 -> 165 GFLOP/s, 256x128x224 169 -> 182, 512x32x56
/// 154 -> 156; 2, 4 and 8 strips within noise of each other.
const PREFETCH_STRIPS: usize = 4;

/// Pixels per strip (the tile's width) on `isa`.
fn strip_width(isa: VectorIsa) -> usize {
    match isa {
        VectorIsa::Avx512 => 48,
        VectorIsa::Avx2 => 16,
    }
}

/// Output channels per tile on `isa`.
fn tile_rows(isa: VectorIsa) -> usize {
    match isa {
        VectorIsa::Avx512 => 8,
        VectorIsa::Avx2 => 6,
    }
}

/// The weights [c_out, k_size] laid out as the tiles read them: per KC-row block of k, per
/// block of MR output channels, kc rows of MR values, so a tile's broadcasts are one forward
/// stream rather than MR rows k_size floats apart. Channels past c_out up to a whole block
/// are zeros.
pub(super) struct PackedWeights {
    data: Vec<f32>,
    /// c_out rounded up to a whole number of MR blocks.
    c_pad: usize,
}

impl PackedWeights {
    pub fn new(isa: VectorIsa, w: &[f32], c_out: usize, k_size: usize) -> Self {
        let mr = tile_rows(isa);
        let c_pad = c_out.div_ceil(mr) * mr;
        let mut data = vec![0f32; c_pad * k_size];
        // Block (k0, channel block cb) starts at k0·c_pad + cb·MR·kc: the blocks before k0 are
        // all KC rows of c_pad.
        data.par_chunks_mut(KC * c_pad).enumerate().for_each(|(kb, blocks)| {
            let k0 = kb * KC;
            let kc = KC.min(k_size - k0);
            for (cb, block) in blocks.chunks_mut(mr * kc).enumerate() {
                // Each weight row read forward, written every MR floats.
                for r in 0..mr.min(c_out - cb * mr) {
                    let row = &w[(cb * mr + r) * k_size + k0..][..kc];
                    block[r..].iter_mut().step_by(mr).zip(row).for_each(|(d, v)| *d = *v);
                }
            }
        });
        PackedWeights { data, c_pad }
    }

    /// The k block starting at row k0 (a multiple of KC).
    fn block(&self, k0: usize) -> *const f32 {
        self.data[k0 * self.c_pad..].as_ptr()
    }
}

/// One cache line of a strip's panel, aligned so that a tile's vector loads never split a line.
#[derive(Clone, Copy)]
#[repr(align(64))]
#[allow(dead_code)] // written and read through pointers only
struct Line([f32; LINE]);

/// What an output starts from: bias (c_out) and residual (the output's shape), either absent.
pub(super) struct Start<'a> {
    pub bias: Option<&'a [f32]>,
    pub residual: Option<&'a [f32]>,
}

/// One strip's product for one k block: `out` += w[:, k0..k0 + kc] · B (on the first block,
/// `first`: `out` = bias + residual + that, `out` not read), where B is the strip's panel: row
/// k the floats at `b + k·row` (`row`: the ISA's full strip width, also for a narrower tail).
/// The strip's lanes are `lanes` consecutive pixels of a grid `wp` pixels wide from column `x`,
/// of which columns below `ow` are output pixels (at `out` + row · ow + column; rows of channel
/// co `plane` apart) and the rest never stored.
struct Strip {
    /// The k block of the packed weights (`PackedWeights::block`).
    a: *const f32,
    kc: usize,
    c_out: usize,
    b: *const f32,
    row: usize,
    out: *mut f32,
    first: bool,
    /// The bias at the strip's first channel, or null.
    bias: *const f32,
    /// The residual where `out` points, laid out as the output, or null.
    residual: *const f32,
    x: usize,
    ow: usize,
    wp: usize,
    lanes: usize,
    plane: usize,
}

/// out (b, c_out, oh, ow) += the conv `g` over x, with no im2col at all: each image is read
/// once into its zero-padded (and upsampled) copy, as phase planes `wp` wide at stride > 1
/// (`Geometry::phase_hw`). Output pixel (y, x) taken as q = y·wp + x on that width, tap (c, i, j)
/// of the strip of pixels q.. is the row of NR floats at (c, i, j) + q of the copy, so strips
/// run on across output rows; the wp − ow
/// columns in between are computed and never stored. Strips share out over the threads. The
/// first k block writes every output value as `start` + its product (the output is not read
/// before), the others add on.
///
/// # Safety
/// `isa` must be this CPU's; `out` must have room for g's output, written
/// by no one else.
pub(super) unsafe fn implicit(
    g: &Geometry,
    isa: VectorIsa,
    x: &[f32],
    prologue: Option<&ChannelAffine>,
    w: &PackedWeights,
    start: Start,
    out: SharedOut,
) {
    // Each channel as its stride² phase planes (one at stride 1), `wp` wide: output pixel
    // (y, x) reads tap (i, j) at (y + i / s, x + j / s) of phase (i % s, j % s).
    let ((hp, wp), s) = (g.phase_hw(), g.spec.stride);
    let channel_len = s * s * hp * wp;
    let read_len = g.c_in * channel_len;
    // A tile's loads reach past the last pixel by up to NR - 1 floats (lanes never stored).
    let mut read = ReadCopy::take(g.b * read_len + MAX_NR);
    read[g.b * read_len..].fill(0.0);
    read[..g.b * read_len].par_chunks_mut(channel_len).enumerate().for_each_init(Vec::new, |normalized, (p, phases)| {
        phases.fill(0.0);
        copy_channel(g, x, prologue, (p / g.c_in, p % g.c_in), normalized, phases)
    });
    let per_channel = g.kh * g.kw;
    let offsets: Vec<usize> = (0..g.k_size())
        .map(|t| {
            let (c, i, j) = (t / per_channel, t % per_channel / g.kw, t % g.kw);
            c * channel_len + g.tap_offset(i, j)
        })
        .collect();
    let (nr, mc) = (strip_width(isa), CHANNEL_BLOCKS * tile_rows(isa));
    // Tasks: per image, chunks of up to STRIPS_PER_TASK strips of the grid's pixels up to the
    // last output pixel, times groups of up to mc output channels (so a task's output and
    // weight block stay in L2), at least 4 per thread where the conv is small.
    let pixels = (g.oh - 1) * wp + g.ow;
    let (strips, groups) = (pixels.div_ceil(nr), g.c_out.div_ceil(mc));
    let want = (4 * rayon::current_num_threads()).div_ceil(g.b * groups);
    let per_task = STRIPS_PER_TASK.min(strips.div_ceil(want)).max(1);
    let chunks = strips.div_ceil(per_task);
    let read_at = read.as_ptr() as usize;
    let (bias_at, residual_at) = (start.bias.map_or(0, |b| b.as_ptr() as usize), start.residual.map_or(0, |r| r.as_ptr() as usize));
    // SAFETY: each task adds onto its own output pixels and channels of image bi; every tap
    // row read lies inside `read` (the last strip's full-width loads inside its slack).
    let task = |panel: &mut Vec<Line>, t: usize| unsafe {
        let o = out;
        let (bi, chunk, group) = (t / (chunks * groups), t / groups % chunks, t % groups);
        let (first, co0) = (chunk * per_task * nr, group * mc);
        let last = pixels.min(first + per_task * nr);
        // Per k block, every channel block of the group runs over a strip's panel while it is
        // in cache.
        for k0 in (0..g.k_size()).step_by(KC) {
            let kc = KC.min(g.k_size() - k0);
            for q in (first..last).step_by(nr) {
                let (strip_at, panel_at) = ((read_at as *const f32).add(bi * read_len + q), panel.as_mut_ptr() as *mut f32);
                gather(isa, strip_at, &offsets[k0..k0 + kc], panel_at);
                let at = (bi * g.c_out + co0) * g.plane() + q / wp * g.ow;
                let strip = Strip {
                    a: w.block(k0).add(co0 * kc),
                    kc,
                    c_out: mc.min(g.c_out - co0),
                    b: panel_at,
                    row: nr,
                    out: o.0.add(at),
                    first: k0 == 0,
                    bias: if bias_at == 0 { std::ptr::null() } else { (bias_at as *const f32).add(co0) },
                    residual: if residual_at == 0 { std::ptr::null() } else { (residual_at as *const f32).add(at) },
                    x: q % wp,
                    ow: g.ow,
                    wp,
                    lanes: nr.min(last - q),
                    plane: g.plane(),
                };
                multiply(isa, &strip);
            }
        }
    };
    // One panel per thread, not per task.
    (0..g.b * chunks * groups).into_par_iter().for_each_init(|| vec![Line([0.0; LINE]); KC * nr / LINE], task);
    read.give_back();
}

/// The input copy of the last conv, kept for the next: at full size a copy is tens of MB, and
/// glibc maps every buffer over 32 MiB anew, so a fresh one is faulted in page by page at every
/// call (at 128x256x448 and 256x128x224 a tenth to a fifth of the conv's time on AMD EPYC Zen 5,
/// two threads: `cargo bench --bench conv`, four rounds alternated). Holds at most
/// `ReadCopy::KEPT` floats between convs; concurrent convs each take their own.
struct ReadCopy(Vec<f32>);

static KEPT_COPY: std::sync::Mutex<Vec<f32>> = std::sync::Mutex::new(Vec::new());

impl ReadCopy {
    /// 1 GiB: a batch of 18 dynamic frames at 128 channels reads 270 MB.
    const KEPT: usize = 1 << 28;

    /// A buffer of `len` floats, the kept one where there is one; only the floats past what it
    /// held before are zeroed here (each conv zeroes what it reads: its channels, the slack).
    fn take(len: usize) -> Self {
        let mut v = std::mem::take(&mut *KEPT_COPY.lock().unwrap_or_else(|e| e.into_inner()));
        if v.len() < len {
            v.resize(len, 0.0);
        }
        v.truncate(len);
        ReadCopy(v)
    }

    /// Keeps the buffer for the next conv, unless a larger one is kept already or it is over
    /// `KEPT`.
    fn give_back(self) {
        let mut kept = KEPT_COPY.lock().unwrap_or_else(|e| e.into_inner());
        if self.0.capacity() <= Self::KEPT && self.0.capacity() > kept.capacity() {
            *kept = self.0;
        }
    }
}

impl std::ops::Deref for ReadCopy {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

impl std::ops::DerefMut for ReadCopy {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.0
    }
}

/// Channel c of image bi of x as the conv reads it (`Geometry::read_phases`, into `dst`, zeroed
/// by the caller), through the prologue (GroupNorm + SiLU) where there is one, `normalized` its
/// scratch.
pub(super) fn copy_channel(
    g: &Geometry,
    x: &[f32],
    prologue: Option<&ChannelAffine>,
    (bi, c): (usize, usize),
    normalized: &mut Vec<f32>,
    dst: &mut [f32],
) {
    let src = &x[bi * g.image() + c * g.h * g.w..][..g.h * g.w];
    match prologue {
        None => g.read_phases(src, dst),
        Some(norm) => {
            // The whole channel at once, as GroupNorm's own kernel normalises it.
            normalized.resize(src.len(), 0.0);
            norm.apply(bi, c, g.c_in, src, normalized);
            g.read_phases(normalized, dst)
        }
    }
}

/// The runs of `lanes` consecutive grid pixels from grid column `x0` (a grid `wp` wide, rows
/// running on) that land on output pixels (columns below `ow`): per grid row, the output
/// offset of its first such pixel from the output row of column 0, and its lanes from..to.
pub(super) fn output_runs(x0: usize, lanes: usize, wp: usize, ow: usize) -> impl Iterator<Item = (usize, usize, usize)> {
    let (mut row, mut x, mut l) = (x0 / wp, x0 % wp, 0);
    std::iter::from_fn(move || loop {
        if l >= lanes {
            return None;
        }
        let run = (wp - x).min(lanes - l);
        let stored = ow.saturating_sub(x).min(run);
        let out = (row * ow + x, l, l + stored);
        (row, x, l) = (row + 1, 0, l + run);
        if stored > 0 {
            return Some(out);
        }
    })
}

/// The strip's panel: row k the strip's full width of floats at `strip + offsets[k]`, into
/// `panel` (row k at `panel + k·width`, 64-byte aligned), while the same rows `PREFETCH_STRIPS`
/// strips on are asked into L2. Inline vector moves: as a `memcpy` call per 192-byte row the
/// gather took a third of the tile's time on AMD EPYC Zen 5 (perf, one thread).
///
/// # Safety
/// `isa` must be this CPU's; every row read must lie inside the read copy, `panel` must have
/// room for `offsets.len()` aligned rows.
unsafe fn gather(isa: VectorIsa, strip: *const f32, offsets: &[usize], panel: *mut f32) {
    #[cfg(target_arch = "x86_64")]
    match isa {
        VectorIsa::Avx512 => x86::gather_avx512(strip, offsets, panel),
        VectorIsa::Avx2 => x86::gather_avx2(strip, offsets, panel),
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (isa, strip, offsets, panel);
}

/// # Safety
/// `isa` must be this CPU's; `s`'s pointers must cover what it names.
unsafe fn multiply(isa: VectorIsa, s: &Strip) {
    #[cfg(target_arch = "x86_64")]
    match isa {
        VectorIsa::Avx512 => x86::strip_avx512(s),
        VectorIsa::Avx2 => x86::strip_avx2(s),
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (isa, s);
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{output_runs, Strip, MAX_NR, PREFETCH_STRIPS};
    use crate::kernels::simd::isa::{Avx2, Avx512, Isa};

    /// A strip on AVX-512: 8 channels x 48 pixels, or 16 / 32 pixels for a narrower tail.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn strip_avx512(s: &Strip) {
        match s.lanes.div_ceil(Avx512::LANES) {
            1 => strip::<Avx512, 8, 1>(s),
            2 => strip::<Avx512, 8, 2>(s),
            _ => strip::<Avx512, 8, 3>(s),
        }
    }

    /// `super::gather` on AVX-512: rows of 48 floats.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn gather_avx512(strip: *const f32, offsets: &[usize], panel: *mut f32) {
        gather_rows::<Avx512, 3>(strip, offsets, panel)
    }

    /// `super::gather` on AVX2: rows of 16 floats.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn gather_avx2(strip: *const f32, offsets: &[usize], panel: *mut f32) {
        gather_rows::<Avx2, 2>(strip, offsets, panel)
    }

    #[inline(always)]
    unsafe fn gather_rows<I: Isa, const VECS: usize>(strip: *const f32, offsets: &[usize], panel: *mut f32) {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T1};
        let ahead = PREFETCH_STRIPS * VECS * I::LANES;
        for (k, offset) in offsets.iter().enumerate() {
            let (from, to) = (strip.add(*offset), panel.add(k * VECS * I::LANES));
            for v in 0..VECS {
                // A prefetch never faults: past the copy's end it is only a wasted hint.
                _mm_prefetch::<_MM_HINT_T1>(from.wrapping_add(ahead + v * I::LANES) as *const i8);
                I::store(to.add(v * I::LANES), I::load(from.add(v * I::LANES)));
            }
        }
    }

    /// A strip on AVX2: 6 channels x 16 pixels, or 8 for a narrower tail.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn strip_avx2(s: &Strip) {
        match s.lanes.div_ceil(Avx2::LANES) {
            1 => strip::<Avx2, 6, 1>(s),
            _ => strip::<Avx2, 6, 2>(s),
        }
    }

    /// Every MR-channel block of `s.out` += its weights · the strip, MR x VECS vectors of
    /// accumulators held in registers over the block's kc rows. A last block short of MR
    /// channels has zero weights in its missing rows (computed, not stored); lanes past `s.lanes` or on
    /// columns past `s.ow` are computed from whatever lies there and never stored.
    #[inline(always)]
    unsafe fn strip<I: Isa, const MR: usize, const VECS: usize>(s: &Strip) {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let nr = VECS * I::LANES;
        for co in (0..s.c_out).step_by(MR) {
            let rows = MR.min(s.c_out - co);
            let a = s.a.add(co * s.kc);
            // What the sums land on (the output, or on the first k block the residual), asked
            // into L1 now so its loads after the k loop do not stall: each channel row's
            // stored lanes are consecutive floats from column x, also across a row's end.
            let onto = if !s.first { s.out as *const f32 } else { s.residual };
            if !onto.is_null() {
                for r in 0..rows {
                    let row = onto.wrapping_add((co + r) * s.plane + s.x);
                    for line in 0..=VECS {
                        _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(line * I::LANES) as *const i8);
                    }
                }
            }
            let mut acc = [[I::zero(); VECS]; MR];
            for k in 0..s.kc {
                let b = s.b.add(k * s.row);
                let mut bv = [I::zero(); VECS];
                for v in 0..VECS {
                    bv[v] = I::load(b.add(v * I::LANES));
                }
                for r in 0..MR {
                    let av = I::splat(*a.add(k * MR + r));
                    for v in 0..VECS {
                        acc[r][v] = I::fmadd(av, bv[v], acc[r][v]);
                    }
                }
            }
            let c = s.out.add(co * s.plane);
            // Adds `sum` (lane l: channel co + r, offset `at` + l − from from `c`) onto what
            // it lands on, in the lanes from..to only, or in all of them when `whole`.
            let add_onto = |r: usize, sum: I::V, at: usize, from: usize, to: usize, whole: bool| {
                let p = c.add(at).wrapping_sub(from);
                let load = |q: *const f32| if whole { I::load(q) } else { I::load_lanes(q, from, to) };
                let onto = if !s.first {
                    load(p)
                } else {
                    let bias = I::splat(if s.bias.is_null() { 0.0 } else { *s.bias.add(co + r) });
                    if s.residual.is_null() {
                        bias
                    } else {
                        I::add(bias, load(s.residual.add(co * s.plane + at).wrapping_sub(from)))
                    }
                };
                if whole {
                    I::store(p, I::add(onto, sum))
                } else {
                    I::store_lanes(p, I::add(onto, sum), from, to)
                }
            };
            if rows == MR && s.lanes == nr && s.x + nr <= s.ow {
                for r in 0..MR {
                    for v in 0..VECS {
                        add_onto(r, acc[r][v], r * s.plane + s.x + v * I::LANES, 0, I::LANES, true);
                    }
                }
                continue;
            }
            // A strip that runs past the row's output columns (or the grid), or a last channel
            // block short of MR: the accumulators parked, then each vector's lanes stored run by
            // run along the grid rows (`wp` wide), masked to the output columns (below `ow`).
            let mut tile = [[0f32; MAX_NR]; MR];
            for r in 0..MR {
                for v in 0..VECS {
                    I::store(tile[r].as_mut_ptr().add(v * I::LANES), acc[r][v]);
                }
            }
            for (r, parked) in tile.iter().enumerate().take(rows) {
                for v in 0..VECS {
                    let sum = I::load(parked.as_ptr().add(v * I::LANES));
                    let lanes = s.lanes.min(nr).saturating_sub(v * I::LANES).min(I::LANES);
                    for (at, from, to) in output_runs(s.x + v * I::LANES, lanes, s.wp, s.ow) {
                        add_onto(r, sum, r * s.plane + at, from, to, false);
                    }
                }
            }
        }
    }
}
