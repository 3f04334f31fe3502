//! The forward pass: convs of 3x3 (or any non-pointwise) kernels on the register tiles
//! (`tiles`), 1x1s and the rest per band of output rows, the im2col into a reused buffer, then
//! one gemm that writes straight into the NCHW output (bias and residual pre-filled).

use super::amx_tiles;
use super::gemm::{gemm, SharedOut, View};
use super::geometry::Geometry;
use super::tiles;
use super::{count_flops, f32_slice, ConvSpec};
use crate::kernels::norm::ChannelAffine;
use crate::kernels::simd::{vector_isas, VectorIsa};
use candle_core::{CpuStorage, Layout, Result, Shape};
use rayon::prelude::*;

/// conv(x, w) as `spec` reads it, plus an optional bias (C_out) and residual (the output), of
/// x as it is or as `prologue` (GroupNorm + SiLU) leaves it.
pub(super) struct Conv {
    pub spec: ConvSpec,
    pub bias: Option<Vec<f32>>,
    pub prologue: Option<ChannelAffine>,
}

optional_third_operand!(Conv, "im2col-band-conv2d", "im2col-band-conv2d-residual");

impl Conv {
    /// The convolution of x by w, accumulated onto `residual` (else zeros) plus the bias.
    fn run(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        residual: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let residual = residual.map(|(rs, rl)| f32_slice(rs, rl, "residual")).transpose()?;
        run_forward(self.spec, (xs, xl), (ws, wl), residual, self.bias.as_deref(), self.prologue.as_ref())
    }
}

/// `forward` on custom-op operands: the geometry from their layouts, the output storage and shape.
pub(super) fn run_forward(
    spec: ConvSpec,
    (xs, xl): (&CpuStorage, &Layout),
    (ws, wl): (&CpuStorage, &Layout),
    residual: Option<&[f32]>,
    bias: Option<&[f32]>,
    prologue: Option<&ChannelAffine>,
) -> Result<(CpuStorage, Shape)> {
    let g = Geometry::of(xl, wl, spec)?;
    if prologue.is_some_and(|p| p.len() != g.b * g.c_in) {
        candle_core::bail!("conv2d kernel: {} GroupNorm maps for {} x {} channels", prologue.map_or(0, |p| p.len()), g.b, g.c_in);
    }
    let out = forward(&g, Operands { x: f32_slice(xs, xl, "input")?, w: f32_slice(ws, wl, "weight")?, residual, bias, prologue });
    Ok((CpuStorage::F32(out), Shape::from((g.b, g.c_out, g.oh, g.ow))))
}

/// What a forward pass reads: the input x, as `prologue` (GroupNorm + SiLU, one map per image
/// and input channel) leaves it where given; the weights w ([c_out, k_size], already the gemm's
/// left operand); and what the output starts from, residual + bias.
#[derive(Clone, Copy)]
pub(super) struct Operands<'a> {
    pub x: &'a [f32],
    pub w: &'a [f32],
    pub residual: Option<&'a [f32]>,
    pub bias: Option<&'a [f32]>,
    pub prologue: Option<&'a ChannelAffine>,
}

/// The fewest output pixels per image the tiles take: below it a conv has few strips to share
/// out, most of them crossing rows, and its weights (packed per call) outweigh its pixels.
/// Measured with GroupNorm + residual, 512 channels (Intel Xeon AVX-512, 2 threads; tiles vs
/// gemm bands, GFLOP/s): 4x7 62 vs 148, 8x14 145 vs 240, 16x28 205 vs 245, 32x56 245 vs 215-245,
/// 64x112 (256 channels) 255 vs 215; the Downsamples to 56, 112 and 224 wide x1.2-1.4.
const TILES_MIN_PIXELS: usize = 1024;

/// The (b, c_out, oh, ow) output of `g` for `ops`: on the widest vector ISA's register tiles
/// (`tiles`; the prologue applied in their input copy), else (a 1x1 conv, whose im2col is the
/// image itself, an output under `TILES_MIN_PIXELS`, no vector ISA, or switched off) im2col
/// bands over gemm (the prologue applied up front); where bf16 convs were chosen and run here,
/// the AMX tiles take what they can (`forward_bf16`).
pub(super) fn forward(g: &Geometry, ops: Operands) -> Vec<f32> {
    let big = g.oh * g.ow >= TILES_MIN_PIXELS;
    if big && super::bf16_runs() && amx_tiles::takes(g) {
        return forward_bf16(g, ops);
    }
    let tiles = big && crate::kernels::switch::current().conv_tiles && !g.is_pointwise();
    let isa = vector_isas().first().copied().filter(|_| tiles);
    forward_on(g, isa, ops)
}

/// `forward` on `isa`'s tiles (one of `vector_isas()`), or the bands over gemm for `None`.
pub(super) fn forward_on(g: &Geometry, isa: Option<VectorIsa>, Operands { x, w, residual, bias, prologue }: Operands) -> Vec<f32> {
    assert!(isa.is_none_or(|i| vector_isas().contains(&i)), "conv2d kernel: {isa:?} is not this CPU's");
    count_flops(g);
    let (k_size, plane) = (g.k_size(), g.plane());
    if let Some(isa) = isa {
        let len = g.b * g.c_out * plane;
        let w = crate::kernels::tiles::PackedWeights::new(isa, w, g.c_out, k_size);
        let mut out = Vec::with_capacity(len);
        let start = tiles::Start { bias: bias.map(|b| &b[..g.c_out]), residual: residual.map(|r| &r[..len]) };
        // SAFETY: the ISA is this CPU's (asserted); `out` has room for g's
        // output, and `implicit` writes every value of it (its first k block stores
        // residual + bias + product everywhere) before anything reads it.
        unsafe {
            tiles::implicit(g, isa, x, prologue, &w, start, SharedOut(out.as_mut_ptr()));
            out.set_len(len);
        }
        return out;
    }
    let normalized: Vec<f32>;
    let x = match prologue {
        None => x,
        Some(p) => {
            let mut n = vec![0f32; x.len()];
            let plane = g.h * g.w;
            n.par_chunks_mut(plane)
                .zip(x.par_chunks(plane))
                .enumerate()
                .for_each(|(i, (o, xc))| p.apply(i / g.c_in, i % g.c_in, g.c_in, xc, o));
            normalized = n;
            &normalized
        }
    };
    // The gemm accumulates onto the output: start it at residual + bias.
    let mut out = match residual {
        Some(r) => r[..g.b * g.c_out * plane].to_vec(),
        None => vec![0f32; g.b * g.c_out * plane],
    };
    if let Some(bias) = bias {
        out.par_chunks_mut(plane).enumerate().for_each(|(i, p)| {
            let v = bias[i % g.c_out];
            p.iter_mut().for_each(|o| *o += v);
        });
    }
    let (rows_per_band, bands) = g.bands();
    let threads = rayon::current_num_threads();
    let ptr = SharedOut(out.as_mut_ptr());
    let band = |(bi, oy0): (usize, usize), col: &mut Vec<f32>, gemm_threads: usize| {
        let rows = rows_per_band.min(g.oh - oy0);
        let n = rows * g.ow;
        let img = &x[bi * g.image()..(bi + 1) * g.image()];
        let rhs = if g.is_pointwise() {
            // The band's columns of the image's channel rows, from oy0·w.
            View::rows(img[oy0 * g.w..].as_ptr(), g.h * g.w)
        } else {
            col.resize(k_size * n, 0.0);
            g.im2col(img, oy0, rows, col);
            View::rows(col.as_ptr(), n)
        };
        let p = ptr;
        // SAFETY: image bi's output rows oy0..oy0+rows are columns oy0·ow.. of its
        // (c_out, oh·ow) block, which no other band writes; rhs is k_size rows of n inside
        // `img` or `col`.
        unsafe {
            gemm(
                p.0.add(bi * g.c_out * plane + oy0 * g.ow),
                plane,
                View::rows(w.as_ptr(), k_size),
                rhs,
                (g.c_out, k_size, n),
                true,
                gemm_threads,
            )
        };
    };
    if bands.len() >= 2 * threads {
        bands.par_iter().for_each_init(Vec::new, |col, &bd| band(bd, col, 1));
    } else {
        let mut col = Vec::new();
        for &bd in &bands {
            band(bd, &mut col, threads);
        }
    }
    out
}

/// `forward` with bf16 operands on the AMX tile unit (`amx_tiles`).
///
/// Needs `amx::available()` and `amx_tiles::takes(g)` (asserted).
pub(super) fn forward_bf16(g: &Geometry, Operands { x, w, residual, bias, prologue }: Operands) -> Vec<f32> {
    assert!(crate::kernels::amx::available() && amx_tiles::takes(g), "conv2d kernel: the AMX tiles do not take {g:?}");
    count_flops(g);
    let len = g.b * g.c_out * g.plane();
    let a = amx_tiles::pack_weights(g, &w[..g.c_out * g.k_size()]);
    let mut out = Vec::with_capacity(len);
    // SAFETY: AMX is available and takes g (asserted); `out` has room for g's output, and
    // `implicit` stores every value of it (all channel blocks, every output pixel) before
    // anything reads it.
    unsafe {
        amx_tiles::implicit(g, x, prologue, &a, bias.map(|b| &b[..g.c_out]), residual.map(|r| &r[..len]), SharedOut(out.as_mut_ptr()));
        out.set_len(len);
    }
    out
}
