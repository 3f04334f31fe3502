//! The register tiles that the tokenizer's 3x3 convolutions (`conv::tiles`) and the prefill's
//! linears (`large_m`) are made of: a strip of NR consecutive outputs of MR rows (AVX-512
//! 8 x 48, AVX2 6 x 16) accumulated over a k block of packed broadcasts (`PackedWeights`)
//! times a panel of NR-wide rows, and the buffer both keep from one call to the next
//! (`KeptBuffer`). The lanes are the output's consecutive columns (a conv's pixels, a linear's
//! output features), so a tile adds onto row-major output rows as they lie.

use crate::kernels::simd::VectorIsa;
use rayon::prelude::*;

/// Rows of k (channels x taps) per block: each block is one pass of adds onto a task's output
/// tiles, and a task's block of packed weights (128 channels: 256 KiB) stays in L2. Tried on
/// the released tokenizer's shapes: 64 and 128 lose up to 30 % at 512 input channels.
pub(super) const KC: usize = 512;
/// The widest strip of any ISA's tile (AVX-512: 3 vectors of 16).
pub(super) const MAX_NR: usize = 48;
/// Floats in a cache line: a panel row is a whole number of them on every ISA.
pub(super) const LINE: usize = 16;
/// Strips per task (of the implicit conv, of a linear), at most: 384 pixels on AVX-512.
pub(super) const STRIPS_PER_TASK: usize = 8;
/// Tile-row blocks of output rows per task (a conv's channels, a linear's rows of x) (128 on AVX-512).
pub(super) const CHANNEL_BLOCKS: usize = 16;
/// How many strips ahead a panel's gather asks for its rows into L2: a 3x3 conv's k block
/// reads ~170 rows of the input copy at once, more streams than the hardware prefetcher
/// follows, and at 256x448 the copy (59 MB at 128 channels) is past L3. Measured on AMD EPYC
/// Zen 5, AVX-512, one 3x3 conv after GroupNorm (`cargo bench --bench conv`, alternated five
/// rounds, one thread): 128x256x448 150 -> 165 GFLOP/s, 256x128x224 169 -> 182, 512x32x56
/// 154 -> 156; 2, 4 and 8 strips within noise of each other.
pub(super) const PREFETCH_STRIPS: usize = 4;

/// Pixels per strip (the tile's width) on `isa`.
pub(super) fn strip_width(isa: VectorIsa) -> usize {
    match isa {
        VectorIsa::Avx512 => 48,
        VectorIsa::Avx2 => 16,
    }
}

/// Output channels per tile on `isa`.
pub(super) fn tile_rows(isa: VectorIsa) -> usize {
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
    pub(super) fn block(&self, k0: usize) -> *const f32 {
        self.data[k0 * self.c_pad..].as_ptr()
    }
}

/// One cache line of a strip's panel, aligned so that a tile's vector loads never split a line.
#[derive(Clone, Copy)]
#[repr(align(64))]
#[allow(dead_code)] // written and read through pointers only
pub(super) struct Line(pub [f32; LINE]);

/// One strip's product for one k block: `out` += w[:, k0..k0 + kc] · B (on the first block,
/// `first`: `out` = bias + residual + that, `out` not read), where B is the strip's panel: row
/// k the floats at `b + k·row` (`row`: the ISA's full strip width, also for a narrower tail).
/// The strip's lanes are `lanes` consecutive pixels of a grid `wp` pixels wide from column `x`,
/// of which columns below `ow` are output pixels (at `out` + row · ow + column; rows of channel
/// co `plane` apart) and the rest never stored.
pub(super) struct Strip {
    /// The k block of the packed weights (`PackedWeights::block`).
    pub a: *const f32,
    pub kc: usize,
    pub c_out: usize,
    pub b: *const f32,
    pub row: usize,
    pub out: *mut f32,
    pub first: bool,
    /// The bias at the strip's first channel, or null.
    pub bias: *const f32,
    /// The residual where `out` points, laid out as the output, or null.
    pub residual: *const f32,
    pub x: usize,
    pub ow: usize,
    pub wp: usize,
    pub lanes: usize,
    pub plane: usize,
    /// The panel streams from memory (a linear's W packed at load), so its rows are asked in
    /// `STREAM_AHEAD` rows ahead of the FMAs; a conv's gathered panel sits in L1 already.
    pub stream: bool,
}

/// Panel rows (k) ahead that a streaming strip asks for.
const STREAM_AHEAD: usize = 16;

/// A raw output pointer the tasks of one call share; each writes only its own part.
#[derive(Clone, Copy)]
pub(crate) struct SharedOut(pub *mut f32);
// SAFETY: every user writes disjoint parts of the output (see each call site).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

/// The big scratch buffer of the last call (a conv's input copy, a linear's packed weights), kept
/// for the next: at full size a copy is tens of MB, and
/// glibc maps every buffer over 32 MiB anew, so a fresh one is faulted in page by page at every
/// call (at 128x256x448 and 256x128x224 a tenth to a fifth of the conv's time on AMD EPYC Zen 5,
/// two threads: `cargo bench --bench conv`, four rounds alternated). Holds at most
/// `KeptBuffer::KEPT` floats between convs; concurrent convs each take their own.
pub(super) struct KeptBuffer(Vec<f32>);

static KEPT: std::sync::Mutex<Vec<f32>> = std::sync::Mutex::new(Vec::new());

impl KeptBuffer {
    /// 1 GiB: a batch of 18 dynamic frames at 128 channels reads 270 MB.
    const KEPT: usize = 1 << 28;

    /// A buffer of `len` floats, the kept one where there is one; only the floats past what it
    /// held before are zeroed here (each conv zeroes what it reads: its channels, the slack).
    pub(super) fn take(len: usize) -> Self {
        let mut v = std::mem::take(&mut *KEPT.lock().unwrap_or_else(|e| e.into_inner()));
        if v.len() < len {
            v.resize(len, 0.0);
        }
        v.truncate(len);
        KeptBuffer(v)
    }

    /// Keeps the buffer for the next conv, unless a larger one is kept already or it is over
    /// `KEPT`.
    pub(super) fn give_back(self) {
        let mut kept = KEPT.lock().unwrap_or_else(|e| e.into_inner());
        if self.0.capacity() <= Self::KEPT && self.0.capacity() > kept.capacity() {
            *kept = self.0;
        }
    }
}

impl std::ops::Deref for KeptBuffer {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

impl std::ops::DerefMut for KeptBuffer {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.0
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
pub(super) unsafe fn gather(isa: VectorIsa, strip: *const f32, offsets: &[usize], panel: *mut f32) {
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
pub(super) unsafe fn multiply(isa: VectorIsa, s: &Strip) {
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
                if s.stream {
                    for v in 0..VECS {
                        _mm_prefetch::<_MM_HINT_T0>(b.wrapping_add(super::STREAM_AHEAD * s.row + v * I::LANES) as *const i8);
                    }
                }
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
