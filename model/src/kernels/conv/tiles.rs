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

use super::geometry::Geometry;
use crate::kernels::norm::ChannelAffine;
use crate::kernels::simd::VectorIsa;
use crate::kernels::tiles::{
    gather, multiply, strip_width, tile_rows, KeptBuffer, Line, PackedWeights, SharedOut, Strip, CHANNEL_BLOCKS, KC, LINE, MAX_NR,
    STRIPS_PER_TASK,
};
use rayon::prelude::*;

/// What an output starts from: bias (c_out) and residual (the output's shape), either absent.
pub(super) struct Start<'a> {
    pub bias: Option<&'a [f32]>,
    pub residual: Option<&'a [f32]>,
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
    let mut read = KeptBuffer::take(g.b * read_len + MAX_NR);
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
                    stream: false,
                };
                multiply(isa, &strip);
            }
        }
    };
    // One panel per thread, not per task.
    (0..g.b * chunks * groups).into_par_iter().for_each_init(|| vec![Line([0.0; LINE]); KC * nr / LINE], task);
    read.give_back();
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
