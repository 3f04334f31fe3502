//! Where each kernel tap reads: the im2col of a band of output rows (forward, weight gradient)
//! and its adjoint, col2im (input gradient), from one description of the taps so the two
//! cannot disagree about padding, stride or upsampling.

use super::ConvSpec;
use candle_core::{Layout, Result};
use rayon::prelude::*;

/// Output columns (pixels) per band, aimed at: enough for gemm to run at speed, few enough that
/// the bands share out over the threads and the im2col buffer stays in the outer caches.
const BAND_COLUMNS: usize = 1024;
/// Largest im2col buffer per band (floats): 16 MiB.
const MAX_BAND_FLOATS: usize = 4 << 20;

/// The geometry of one convolution (h, w: the stored input, read as `spec` says; oh, ow
/// already count `spec.pad_after`).
#[derive(Clone, Copy, Debug)]
pub(super) struct Geometry {
    pub b: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub spec: ConvSpec,
    pub oh: usize,
    pub ow: usize,
}

impl Geometry {
    /// The geometry of input (b, c_in, h, w) under weights (c_out, c_in, kh, kw).
    pub fn new((b, c_in, h, w): (usize, usize, usize, usize), (c_out, kh, kw): (usize, usize, usize), spec: ConvSpec) -> Result<Self> {
        let (oh, ow) = spec
            .out_hw((h, w), (kh, kw))
            .ok_or_else(|| candle_core::Error::Msg(format!("conv2d kernel: a {kh}x{kw} kernel does not fit {h}x{w} under {spec:?}")))?;
        Ok(Geometry { b, c_in, c_out, h, w, kh, kw, spec, oh, ow })
    }

    /// The geometry of input layout `x` under weight layout `w`.
    pub fn of(x: &Layout, w: &Layout, spec: ConvSpec) -> Result<Self> {
        let (c_out, _, kh, kw) = w.shape().dims4()?;
        Self::new(x.shape().dims4()?, (c_out, kh, kw), spec)
    }

    pub fn k_size(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    pub fn plane(&self) -> usize {
        self.oh * self.ow
    }

    pub fn image(&self) -> usize {
        self.c_in * self.h * self.w
    }

    /// Multiply-adds of one pass (forward, or either gradient) as FLOPs.
    pub fn flops(&self) -> u64 {
        2 * (self.b * self.c_out * self.k_size() * self.plane()) as u64
    }

    /// A 1x1, stride-1, unpadded conv: its im2col is the image itself (channel rows of h·w).
    pub fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.spec == ConvSpec::new(1, 0)
    }

    /// Output rows per band, and the bands (image, first output row) in order.
    pub fn bands(&self) -> (usize, Vec<(usize, usize)>) {
        let rows = (BAND_COLUMNS.div_ceil(self.ow)).min(MAX_BAND_FLOATS / (self.k_size() * self.ow).max(1)).clamp(1, self.oh);
        (rows, (0..self.b).flat_map(|bi| (0..self.oh).step_by(rows).map(move |oy| (bi, oy))).collect())
    }

    /// Fills `col` ([k_size, rows·ow], row-major) with the im2col of output rows `oy0..oy0+rows`
    /// of one image `img` (C_in, H, W): row (c, i, j) holds, per output pixel, the (upsampled)
    /// input at (c, oy·s + i − p, ox·s + j − p), zero outside.
    pub fn im2col(&self, img: &[f32], oy0: usize, rows: usize, col: &mut [f32]) {
        let n = rows * self.ow;
        col.par_chunks_mut(n * self.kh * self.kw).zip(img.par_chunks(self.h * self.w)).for_each(|(chunk, plane)| {
            for (t, row) in chunk.chunks_exact_mut(n).enumerate() {
                self.fill_row(plane, oy0, rows, (t / self.kw, t % self.kw), row);
            }
        });
    }

    /// (rows, cols) of the input as the conv reads it: upsampled, then zero-padded by
    /// `padding` all round and `pad_after` more at the bottom and right.
    pub fn read_hw(&self) -> (usize, usize) {
        let ConvSpec { padding: p, pad_after, upsample: up, .. } = self.spec;
        (self.h * up + 2 * p + pad_after, self.w * up + 2 * p + pad_after)
    }

    /// The (h, w) of each phase plane the tiles read: the padded, upsampled input (`read_hw`)
    /// split by the stride s into s·s planes, phase (a, b) holding its pixels (y·s + a, x·s + b)
    /// at (y, x); at stride 1 the one plane is that input.
    pub fn phase_hw(&self) -> (usize, usize) {
        let ((hp, wp), s) = (self.read_hw(), self.spec.stride);
        (hp.div_ceil(s), wp.div_ceil(s))
    }

    /// Where tap (i, j) of output pixel 0 reads in a channel's phase planes (`read_phases`), in
    /// floats from the channel's start: phase (i % s, j % s), row i / s, column j / s.
    pub fn tap_offset(&self, i: usize, j: usize) -> usize {
        let ((hq, wq), s) = (self.phase_hw(), self.spec.stride);
        ((i % s) * s + j % s) * hq * wq + (i / s) * wq + j / s
    }

    /// One input channel `src` (h, w) written as its stride·stride phase planes (`phase_hw`,
    /// one after the other, zeros already), so that every tap of a run of consecutive output
    /// pixels reads consecutive floats of one plane.
    pub fn read_phases(&self, src: &[f32], dst: &mut [f32]) {
        let s = self.spec.stride;
        if s == 1 {
            return self.read_plane(src, dst);
        }
        let ConvSpec { padding: p, upsample: up, .. } = self.spec;
        let (hq, wq) = self.phase_hw();
        for yy in p..p + self.h * up {
            let from = &src[(yy - p) / up * self.w..][..self.w];
            for b in 0..s {
                let row = &mut dst[((yy % s) * s + b) * hq * wq + yy / s * wq..][..wq];
                // Padded column xx = xq·s + b reads input column (xx − p) / up where p <= xx < p + w·up.
                let xq0 = p.saturating_sub(b).div_ceil(s);
                let xq1 = (p + self.w * up).saturating_sub(b).div_ceil(s).min(wq);
                if xq0 >= xq1 {
                    continue;
                }
                if up == 1 {
                    let inputs = from[xq0 * s + b - p..].iter().step_by(s);
                    row[xq0..xq1].iter_mut().zip(inputs).for_each(|(d, v)| *d = *v);
                } else {
                    for (xq, d) in row.iter_mut().enumerate().take(xq1).skip(xq0) {
                        *d = from[(xq * s + b - p) / up];
                    }
                }
            }
        }
    }

    /// One input channel `src` (h, w) written as the conv reads it into `dst` (`read_hw`,
    /// zeros already): nearest-upsampled and placed inside the padding.
    pub fn read_plane(&self, src: &[f32], dst: &mut [f32]) {
        let ConvSpec { padding: p, upsample: up, .. } = self.spec;
        let wp = self.read_hw().1;
        for (yy, row) in dst.chunks_exact_mut(wp).skip(p).take(self.h * up).enumerate() {
            let from = &src[yy / up * self.w..][..self.w];
            let to = &mut row[p..p + self.w * up];
            if up == 1 {
                to.copy_from_slice(from);
            } else {
                to.chunks_exact_mut(up).zip(from).for_each(|(t, v)| t.fill(*v));
            }
        }
    }

    /// The adjoint of `im2col`: adds every entry of `col` ([k_size, rows·ow]) onto the input
    /// pixel it was read from in `img` (C_in, H, W); padding reads are dropped.
    pub fn col2im(&self, col: &[f32], oy0: usize, rows: usize, img: &mut [f32]) {
        let n = rows * self.ow;
        img.par_chunks_mut(self.h * self.w).zip(col.par_chunks(n * self.kh * self.kw)).for_each(|(plane, chunk)| {
            for (t, row) in chunk.chunks_exact(n).enumerate() {
                self.scatter_row(row, oy0, rows, (t / self.kw, t % self.kw), plane);
            }
        });
    }

    /// Tap column j's reads: output columns `first..last` read the upsampled input columns
    /// x0, x0 + s, …; the others read padding. `None` where every column reads padding.
    fn columns(&self, j: usize) -> Option<(usize, usize, usize)> {
        let ConvSpec { stride, padding: pad, upsample: up, .. } = self.spec;
        let w = self.w * up;
        let first = (pad.saturating_sub(j)).div_ceil(stride).min(self.ow);
        let last = if w + pad > j { ((w + pad - j - 1) / stride + 1).min(self.ow) } else { 0 };
        (first < last).then(|| (first, last, first * stride + j - pad))
    }

    /// The stored input row that tap row i reads for output row `oy`; `None` in the padding.
    fn input_row(&self, oy: usize, i: usize) -> Option<usize> {
        let ConvSpec { stride, padding: pad, upsample: up, .. } = self.spec;
        let iy = oy * stride + i;
        (iy >= pad && iy - pad < self.h * up).then(|| (iy - pad) / up)
    }

    /// One im2col row: kernel tap (i, j) of plane `plane` over output rows `oy0..oy0+rows`.
    fn fill_row(&self, plane: &[f32], oy0: usize, rows: usize, (i, j): (usize, usize), row: &mut [f32]) {
        let ConvSpec { stride, upsample: up, .. } = self.spec;
        let columns = self.columns(j);
        for (r, out) in row.chunks_exact_mut(self.ow).take(rows).enumerate() {
            let (Some((first, last, x0)), Some(y)) = (columns, self.input_row(oy0 + r, i)) else {
                out.fill(0.0);
                continue;
            };
            let src = &plane[y * self.w..(y + 1) * self.w];
            out[..first].fill(0.0);
            out[last..].fill(0.0);
            if stride == 1 && up == 1 {
                out[first..last].copy_from_slice(&src[x0..x0 + (last - first)]);
            } else {
                for (o, x) in out[first..last].iter_mut().zip(StoredColumns::new(x0, stride, up)) {
                    *o = src[x];
                }
            }
        }
    }

    /// The adjoint of `fill_row`: row's entries added back onto the pixels they were read from.
    fn scatter_row(&self, row: &[f32], oy0: usize, rows: usize, (i, j): (usize, usize), plane: &mut [f32]) {
        let ConvSpec { stride, upsample: up, .. } = self.spec;
        let Some((first, last, x0)) = self.columns(j) else { return };
        for (r, src) in row.chunks_exact(self.ow).take(rows).enumerate() {
            let Some(y) = self.input_row(oy0 + r, i) else { continue };
            let dst = &mut plane[y * self.w..(y + 1) * self.w];
            if stride == 1 && up == 1 {
                dst[x0..x0 + (last - first)].iter_mut().zip(&src[first..last]).for_each(|(d, s)| *d += s);
            } else {
                for (s, x) in src[first..last].iter().zip(StoredColumns::new(x0, stride, up)) {
                    dst[x] += s;
                }
            }
        }
    }
}

/// The stored columns x/up of the upsampled columns x0, x0 + s, x0 + 2s, …, kept as quotient
/// and remainder so no integer division runs per pixel (one costs more than the copy).
struct StoredColumns {
    quotient: usize,
    remainder: usize,
    stride: usize,
    up: usize,
}

impl StoredColumns {
    fn new(x0: usize, stride: usize, up: usize) -> Self {
        StoredColumns { quotient: x0 / up, remainder: x0 % up, stride, up }
    }
}

impl Iterator for StoredColumns {
    type Item = usize;

    fn next(&mut self) -> Option<usize> {
        let x = self.quotient;
        self.remainder += self.stride;
        while self.remainder >= self.up {
            self.remainder -= self.up;
            self.quotient += 1;
        }
        Some(x)
    }
}
