//! bf16 convolutions on the AMX tile unit (opt-in: `conv::set_bf16`), the same implicit conv
//! as `tiles` with no im2col: each image is copied once as the conv reads it (padded, phase
//! planes at stride > 1, GroupNorm + SiLU applied), rounded to bf16 with channel pairs
//! interleaved — pixel p of pair (2c, 2c+1) is one 32-bit word — so that one strided
//! `tileloadd` of 16 pair rows is a B tile ("VNNI": row = k pair, column = pixel) for 16
//! consecutive output pixels of one tap; the weights, rounded to bf16 and laid out
//! [c_out][tap][c_in], give the A tiles straight. A 2x2 block of C tiles (32 channels x 32
//! pixels, f32) accumulates over the whole K and is stored once as bias + residual + product.
//!
//! Why: on a CPU with AMX (Sapphire Rapids and later) `tdpbf16ps` does 16x16x32 multiply-adds
//! where an AVX-512 FMA does 16, so the f32 conv's FLOP floor is no longer the limit; products of
//! bf16 pairs are exact in f32, so the result is the f32 conv of bf16-rounded operands up to
//! summation order. The rounding (2^-9 relative per operand) moves values, so it is a choice
//! the caller makes, never the default: LFQ codes near a sign change can flip.

use super::gemm::SharedOut;
use super::geometry::Geometry;
use super::tiles::copy_channel;
use crate::kernels::norm::ChannelAffine;
use crate::kernels::tiles::output_runs;
use rayon::prelude::*;

/// Rows of a tile: output channels of a C tile and pixels of its columns.
const T: usize = 16;
/// bf16 per tile row: input channels per k step.
const KT: usize = 32;
/// 32-pixel blocks per task.
const BLOCKS_PER_TASK: usize = 8;

/// Whether the tile unit takes this conv: input channels in whole k steps, output channels in
/// whole 2-tile blocks, a real kernel (1x1s stay on gemm).
pub(super) fn takes(g: &Geometry) -> bool {
    g.c_in.is_multiple_of(KT) && g.c_out.is_multiple_of(2 * T) && !g.is_pointwise()
}

/// The bf16 bits of `x`, rounded to nearest even (finite x; infinities stay infinite).
#[inline(always)]
fn bf16_bits(x: f32) -> u32 {
    let b = x.to_bits();
    b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16
}

/// `bf16_bits` for the tests' reference.
#[cfg(test)]
pub(super) fn bf16_bits_for_tests(x: f32) -> u32 {
    bf16_bits(x)
}

/// The weights [c_out, c_in·kh·kw] as bf16 [c_out][tap][c_in]: an A tile is 16 rows of 32
/// consecutive input channels at one tap.
pub(super) fn pack_weights(g: &Geometry, w: &[f32]) -> Vec<u16> {
    let taps = g.kh * g.kw;
    let mut a = vec![0u16; g.c_out * g.k_size()];
    a.par_chunks_mut(g.k_size()).enumerate().for_each(|(co, row)| {
        for c in 0..g.c_in {
            for t in 0..taps {
                row[t * g.c_in + c] = bf16_bits(w[co * g.k_size() + c * taps + t]) as u16;
            }
        }
    });
    a
}

/// out (b, c_out, oh, ow) = bias + residual + the conv `g` of x (bf16 operands, f32 sums).
///
/// # Safety
/// `amx::available()` must hold and `takes(g)`; `out` must have room for g's output, written by
/// no one else; `bias` (c_out) and `residual` (the output's shape) as given.
pub(super) unsafe fn implicit(
    g: &Geometry,
    x: &[f32],
    prologue: Option<&ChannelAffine>,
    a: &[u16],
    bias: Option<&[f32]>,
    residual: Option<&[f32]>,
    out: SharedOut,
) {
    let ((hp, wp), s) = (g.phase_hw(), g.spec.stride);
    let channel_len = s * s * hp * wp;
    let pairs = g.c_in / 2;
    // The last pixel block pair reads up to 2·T − 1 words past the last pixel (never stored).
    let mut read = vec![0u32; g.b * pairs * channel_len + 2 * T];
    read[..g.b * pairs * channel_len].par_chunks_mut(channel_len).enumerate().for_each_init(
        || (Vec::new(), vec![0f32; channel_len], vec![0f32; channel_len]),
        |(normalized, lo, hi), (p, words)| {
            let (bi, cp) = (p / pairs, p % pairs);
            for (plane, c) in [(&mut *lo, 2 * cp), (&mut *hi, 2 * cp + 1)] {
                plane.fill(0.0);
                copy_channel(g, x, prologue, (bi, c), normalized, plane);
            }
            words.iter_mut().zip(lo.iter().zip(hi.iter())).for_each(|(w, (l, h))| *w = bf16_bits(*l) | (bf16_bits(*h) << 16));
        },
    );
    let offsets: Vec<usize> = (0..g.kh * g.kw).map(|t| g.tap_offset(t / g.kw, t % g.kw)).collect();
    let pixels = (g.oh - 1) * wp + g.ow;
    let block_pairs = pixels.div_ceil(2 * T);
    let chunks = block_pairs.div_ceil(BLOCKS_PER_TASK);
    let groups = g.c_out / (2 * T);
    let job = Job {
        g: *g,
        read: read.as_ptr() as usize,
        a: a.as_ptr() as usize,
        offsets: &offsets,
        channel_len,
        wp,
        pixels,
        bias,
        residual,
        out: out.0 as usize,
    };
    (0..g.b * chunks).into_par_iter().for_each(|t| {
        let (bi, chunk) = (t / chunks, t % chunks);
        let first = chunk * BLOCKS_PER_TASK;
        // SAFETY: as the caller promised; each task writes its own pixels of image bi.
        unsafe { job.run(bi, first..(first + BLOCKS_PER_TASK).min(block_pairs), groups) };
    });
}

/// What every task reads (pointers as addresses so the closure is Send).
struct Job<'a> {
    g: Geometry,
    read: usize,
    a: usize,
    offsets: &'a [usize],
    channel_len: usize,
    wp: usize,
    pixels: usize,
    bias: Option<&'a [f32]>,
    residual: Option<&'a [f32]>,
    out: usize,
}

impl Job<'_> {
    /// Pixel block pairs `blocks` of image `bi`, every 32-channel group.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn run(&self, bi: usize, blocks: std::ops::Range<usize>, groups: usize) {
        use std::arch::asm;
        let g = &self.g;
        crate::kernels::amx::configure_tiles();
        let k = g.k_size();
        let (a_stride, b_stride) = (k * 2, self.channel_len * 4);
        let image = (self.read as *const u32).add(bi * (g.c_in / 2) * self.channel_len);
        let mut c = [[0f32; T * T]; 4];
        for block in blocks {
            let q = block * 2 * T;
            for group in 0..groups {
                let n = group * 2 * T;
                asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
                for (t, &off) in self.offsets.iter().enumerate() {
                    for c0 in (0..g.c_in).step_by(KT) {
                        let a0 = (self.a as *const u16).add(n * k + t * g.c_in + c0);
                        let a1 = a0.add(T * k);
                        let b0 = image.add(c0 / 2 * self.channel_len + off + q);
                        let b1 = b0.add(T);
                        // tmm4/5: channels n.., n+16..; tmm6/7: pixels q.., q+16..; C[n-block][pixel block]
                        // in tmm0 (0,0), tmm1 (0,1), tmm2 (1,0), tmm3 (1,1).
                        asm!(
                            "tileloadd tmm4, [{a0} + {sa}*1]",
                            "tileloadd tmm6, [{b0} + {sb}*1]",
                            "tileloadd tmm7, [{b1} + {sb}*1]",
                            "tdpbf16ps tmm0, tmm4, tmm6",
                            "tdpbf16ps tmm1, tmm4, tmm7",
                            "tileloadd tmm5, [{a1} + {sa}*1]",
                            "tdpbf16ps tmm2, tmm5, tmm6",
                            "tdpbf16ps tmm3, tmm5, tmm7",
                            a0 = in(reg) a0, a1 = in(reg) a1, b0 = in(reg) b0, b1 = in(reg) b1,
                            sa = in(reg) a_stride, sb = in(reg) b_stride,
                            options(nostack, readonly)
                        );
                    }
                }
                asm!("tilestored [{p} + {s}*1], tmm0", "tilestored [{q} + {s}*1], tmm1", "tilestored [{r} + {s}*1], tmm2", "tilestored [{u} + {s}*1], tmm3",
                     p = in(reg) c[0].as_mut_ptr(), q = in(reg) c[1].as_mut_ptr(), r = in(reg) c[2].as_mut_ptr(), u = in(reg) c[3].as_mut_ptr(), s = in(reg) 64usize, options(nostack));
                for (idx, tile) in c.iter().enumerate() {
                    let (n_base, q_base) = (n + idx / 2 * T, q + idx % 2 * T);
                    if q_base >= self.pixels {
                        continue;
                    }
                    for (r, row) in tile.chunks_exact(T).enumerate() {
                        self.store(bi, n_base + r, q_base, row);
                    }
                }
            }
        }
        asm!("tilerelease", options(nostack, nomem));
    }

    #[cfg(not(target_arch = "x86_64"))]
    unsafe fn run(&self, _: usize, _: std::ops::Range<usize>, _: usize) {}

    /// Channel `co`'s sums for grid pixels q.. (16 lanes) stored as bias + residual + sum at
    /// the output pixels among them: lanes run along grid rows `wp` wide, each row's run
    /// masked to the output columns (below `ow`) and to the grid's last pixel.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store(&self, bi: usize, co: usize, q: usize, sums: &[f32]) {
        use crate::kernels::simd::isa::{Avx512, Isa};
        let g = &self.g;
        let plane = g.plane();
        let channel = (self.out as *mut f32).add((bi * g.c_out + co) * plane);
        let residual = self.residual.map(|r| r[(bi * g.c_out + co) * plane..].as_ptr());
        let bias = Avx512::splat(self.bias.map_or(0.0, |b| b[co]));
        let sum = Avx512::load(sums.as_ptr());
        let lanes = (self.pixels - q).min(T);
        let (row, x) = (q / self.wp, q % self.wp);
        if lanes == T && x + T <= g.ow {
            // All 16 lanes on one output row: plain vectors.
            let at = row * g.ow + x;
            let onto = match residual {
                Some(r) => Avx512::add(bias, Avx512::load(r.add(at))),
                None => bias,
            };
            return Avx512::store(channel.add(at), Avx512::add(onto, sum));
        }
        for (at, from, to) in output_runs(q, lanes, self.wp, g.ow) {
            let onto = match residual {
                Some(r) => Avx512::add(bias, Avx512::load_lanes(r.add(at).wrapping_sub(from), from, to)),
                None => bias,
            };
            Avx512::store_lanes(channel.add(at).wrapping_sub(from), Avx512::add(onto, sum), from, to);
        }
    }
}

// SAFETY: the addresses are read-only inputs and an output whose pixels tasks split.
unsafe impl Sync for Job<'_> {}
