//! 2-D convolution for the MagVIT-v2 tokenizer (NCHW, f32): im2col of a band of output rows
//! into a reused buffer, then one gemm per band that writes straight into the NCHW output
//! (bias pre-filled), so no layout change, weight copy or output scatter happens per call.
//!
//! Why: candle's CPU conv2d (tiled im2col) converts the input to NHWC and re-lays the weights
//! on one thread at every call, gathers its im2col tile with stride-`tile` writes and scatters
//! the result back to NCHW, element by element; at the released tokenizer's sizes that left it
//! 3–4x behind upstream PyTorch (issue 28). Here the im2col row of (channel, kh, kw) is, per
//! output row, one shifted copy of an input row (a memcpy at stride 1); the weights
//! [c_out, c_in·kh·kw] are already the gemm's left operand; bands run in parallel with a
//! single-threaded gemm each (no nested pools), or, when there are too few bands to share out,
//! one after another on gemm's own threads.

use candle_core::{backend::BackendStorage, CpuStorage, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// Multiply-add FLOPs (2 per MAC) of every convolution this kernel ran in the process.
static FLOPS: AtomicU64 = AtomicU64::new(0);

/// FLOPs of the convolutions run by this kernel so far (benchmarks take differences).
pub fn flops_so_far() -> u64 {
    FLOPS.load(Ordering::Relaxed)
}

/// Output columns (pixels) per band, aimed at: enough for gemm to run at speed, few enough that
/// the bands share out over the threads and the im2col buffer stays in the outer caches.
const BAND_COLUMNS: usize = 1024;
/// Largest im2col buffer per band (floats): 16 MiB.
const MAX_BAND_FLOATS: usize = 4 << 20;

/// How the input is read: `stride`, zero `padding` on every side plus `pad_after` more at the
/// bottom and right (MagVIT's Downsample pads right and bottom by one), over the input
/// upsampled `upsample` times by nearest neighbour (its Upsample), never materialised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    pub stride: usize,
    pub padding: usize,
    pub pad_after: usize,
    pub upsample: usize,
}

impl ConvSpec {
    pub fn new(stride: usize, padding: usize) -> Self {
        ConvSpec { stride, padding, pad_after: 0, upsample: 1 }
    }

    /// Output (rows, cols) of an (h, w) input under a (kh, kw) kernel, if the kernel fits.
    fn out_hw(&self, (h, w): (usize, usize), (kh, kw): (usize, usize)) -> Option<(usize, usize)> {
        let span = |n: usize, k: usize| (n * self.upsample + 2 * self.padding + self.pad_after).checked_sub(k).map(|d| d / self.stride + 1);
        Some((span(h, kh)?, span(w, kw)?))
    }
}

/// `x` (B, C_in, H, W) convolved with `w` (C_out, C_in, KH, KW) as `spec` reads it, plus
/// `bias` (C_out) and plus `residual` (the output's shape: a ResnetBlock's skip, added as the
/// gemm accumulates); `None` where this kernel does not apply (switched off, not CPU/f32,
/// gradients tracked, or shapes it does not take).
pub fn conv2d(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, residual: Option<&Tensor>, spec: ConvSpec) -> Result<Option<Tensor>> {
    let f32_cpu = |t: &Tensor| t.dtype() == DType::F32 && t.device().is_cpu() && !t.track_op();
    let applies = crate::kernels::switch::current().conv
        && [x, w].iter().all(|t| f32_cpu(t) && t.rank() == 4)
        && bias.is_none_or(|b| f32_cpu(b) && b.dims() == [w.dim(0).unwrap_or(0)])
        && x.dim(1)? == w.dim(1)?
        && spec.stride >= 1
        && spec.upsample >= 1;
    let Some((oh, ow)) = spec.out_hw((x.dim(2)?, x.dim(3)?), (w.dim(2)?, w.dim(3)?)).filter(|_| applies) else { return Ok(None) };
    if residual.is_some_and(|r| !f32_cpu(r) || r.dims() != [x.dim(0).unwrap_or(0), w.dim(0).unwrap_or(0), oh, ow]) {
        return Ok(None);
    }
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    let op = Conv { spec, bias: bias.map(|b| b.to_vec1()).transpose()? };
    Ok(Some(match residual {
        Some(r) => x.apply_op3_no_bwd(&w, &r.contiguous()?, &op)?,
        None => x.apply_op2_no_bwd(&w, &op)?,
    }))
}

struct Conv {
    spec: ConvSpec,
    bias: Option<Vec<f32>>,
}

/// The geometry of one convolution (h, w: the stored input, read as `spec` says; oh, ow
/// already count `spec.pad_after`).
#[derive(Clone, Copy)]
struct Geometry {
    c_in: usize,
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    spec: ConvSpec,
    oh: usize,
    ow: usize,
}

impl Geometry {
    fn k_size(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    /// Fills `col` ([k_size, rows·ow], row-major) with the im2col of output rows `oy0..oy0+rows`
    /// of one image `img` (C_in, H, W): row (c, i, j) holds, per output pixel, the (upsampled)
    /// input at (c, oy·s + i − p, ox·s + j − p), zero outside.
    fn im2col(&self, img: &[f32], oy0: usize, rows: usize, col: &mut [f32]) {
        let n = rows * self.ow;
        col.par_chunks_mut(n * self.kh * self.kw).enumerate().for_each(|(c, chunk)| {
            let plane = &img[c * self.h * self.w..(c + 1) * self.h * self.w];
            for i in 0..self.kh {
                for j in 0..self.kw {
                    let row = &mut chunk[(i * self.kw + j) * n..(i * self.kw + j + 1) * n];
                    self.fill_row(plane, oy0, rows, i, j, row);
                }
            }
        });
    }

    /// One im2col row: kernel tap (i, j) of plane `plane` over output rows `oy0..oy0+rows`.
    fn fill_row(&self, plane: &[f32], oy0: usize, rows: usize, i: usize, j: usize, row: &mut [f32]) {
        let ConvSpec { stride, padding: pad, upsample: up, .. } = self.spec;
        let (h, w) = (self.h * up, self.w * up);
        // Output columns whose input column ox·s + j − p lies inside 0..w.
        let first = (pad.saturating_sub(j)).div_ceil(stride).min(self.ow);
        let last = if w + pad > j { ((w + pad - j - 1) / stride + 1).min(self.ow) } else { 0 };
        for (r, out) in row.chunks_exact_mut(self.ow).take(rows).enumerate() {
            let iy = (oy0 + r) * stride + i;
            if iy < pad || iy - pad >= h || first >= last {
                out.fill(0.0);
                continue;
            }
            let y = (iy - pad) / up;
            let src = &plane[y * self.w..(y + 1) * self.w];
            out[..first].fill(0.0);
            out[last..].fill(0.0);
            let x0 = first * stride + j - pad;
            if stride == 1 && up == 1 {
                out[first..last].copy_from_slice(&src[x0..x0 + (last - first)]);
            } else {
                for (o, x) in out[first..last].iter_mut().zip((x0..).step_by(stride)) {
                    *o = src[x / up];
                }
            }
        }
    }
}

/// dst (m, n; row stride `dst_rs`) += lhs (m, k; row-major) · rhs (k, n; row stride `rhs_rs`).
///
/// # Safety
/// `dst` must hold m rows of n at stride `dst_rs`, `lhs` m·k floats and `rhs` k rows of n at
/// stride `rhs_rs`, and no other thread may touch dst's m rows of n.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_into(
    dst: *mut f32,
    dst_rs: usize,
    lhs: &[f32],
    rhs: *const f32,
    rhs_rs: usize,
    (m, k, n): (usize, usize, usize),
    threads: usize,
) {
    let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        dst_rs as isize,
        true,
        lhs.as_ptr(),
        1,
        k as isize,
        rhs,
        1,
        rhs_rs as isize,
        1.0,
        1.0,
        false,
        false,
        false,
        parallelism,
    )
}

/// A raw pointer the band tasks share; each writes only its own output columns.
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);
// SAFETY: the bands write disjoint columns of the output (see `Conv::run`).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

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
        let (CpuStorage::F32(x), CpuStorage::F32(w)) = (xs, ws) else {
            candle_core::bail!("conv2d kernel: f32 input and weight expected, got {:?} and {:?}", xs.dtype(), ws.dtype());
        };
        let residual = match residual {
            Some((CpuStorage::F32(r), rl)) => Some(&r[rl.start_offset()..rl.start_offset() + rl.shape().elem_count()]),
            Some((rs, _)) => candle_core::bail!("conv2d kernel: f32 residual expected, got {:?}", rs.dtype()),
            None => None,
        };
        let (b, c_in, h, wd) = xl.shape().dims4()?;
        let (c_out, _, kh, kw) = wl.shape().dims4()?;
        let (x, w) = (&x[xl.start_offset()..], &w[wl.start_offset()..]);
        let spec = self.spec;
        let (oh, ow) = spec
            .out_hw((h, wd), (kh, kw))
            .ok_or_else(|| candle_core::Error::Msg(format!("conv2d kernel: a {kh}x{kw} kernel does not fit {h}x{wd} under {spec:?}")))?;
        let g = Geometry { c_in, h, w: wd, kh, kw, spec, oh, ow };
        let (k_size, plane) = (g.k_size(), g.oh * g.ow);
        FLOPS.fetch_add(2 * (b * c_out * k_size * plane) as u64, Ordering::Relaxed);
        // The gemm accumulates onto the output: start it at residual + bias.
        let mut out = match residual {
            Some(r) => r.to_vec(),
            None => vec![0f32; b * c_out * plane],
        };
        if let Some(bias) = &self.bias {
            out.par_chunks_mut(plane).enumerate().for_each(|(i, p)| {
                let v = bias[i % c_out];
                p.iter_mut().for_each(|o| *o += v);
            });
        }
        let rows_per_band = (BAND_COLUMNS.div_ceil(g.ow)).min(MAX_BAND_FLOATS / (k_size * g.ow).max(1)).clamp(1, g.oh);
        let bands: Vec<(usize, usize)> = (0..b).flat_map(|bi| (0..g.oh).step_by(rows_per_band).map(move |oy| (bi, oy))).collect();
        let threads = rayon::current_num_threads();
        let ptr = SharedOut(out.as_mut_ptr());
        let band = |(bi, oy0): (usize, usize), col: &mut Vec<f32>, gemm_threads: usize| {
            let rows = rows_per_band.min(g.oh - oy0);
            let n = rows * g.ow;
            let img = &x[bi * c_in * h * wd..(bi + 1) * c_in * h * wd];
            // A 1x1 stride-1 unpadded conv reads the image itself as its im2col: channel rows
            // of h·w, the band's columns from oy0·w.
            let (rhs, rhs_rs) = if kh == 1 && kw == 1 && spec == ConvSpec::new(1, 0) {
                (img[oy0 * wd..].as_ptr(), h * wd)
            } else {
                col.resize(k_size * n, 0.0);
                g.im2col(img, oy0, rows, col);
                (col.as_ptr(), n)
            };
            let p = ptr;
            // SAFETY: image bi's output rows oy0..oy0+rows are columns oy0·ow.. of its
            // (c_out, oh·ow) block, which no other band writes; rhs is k_size rows of n at
            // stride rhs_rs inside `img` or `col`.
            unsafe { gemm_into(p.0.add(bi * c_out * plane + oy0 * g.ow), plane, w, rhs, rhs_rs, (c_out, k_size, n), gemm_threads) };
        };
        if bands.len() >= 2 * threads {
            bands.par_iter().for_each_init(Vec::new, |col, &bd| band(bd, col, 1));
        } else {
            let mut col = Vec::new();
            for &bd in &bands {
                band(bd, &mut col, threads);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, c_out, g.oh, g.ow))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The kernel against candle's conv2d on `x` (b, c_in, h, w) and a (c_out, c_in, k, k) kernel,
    /// read as `spec` says (candle: the upsampled and padded input formed first).
    fn check(b: usize, c_in: usize, c_out: usize, (h, w): (usize, usize), k: usize, spec: ConvSpec) {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (b, c_in, h, w), &dev).unwrap();
        let wt = Tensor::randn(0f32, 0.3, (c_out, c_in, k, k), &dev).unwrap();
        let bias = Tensor::randn(0f32, 1.0, c_out, &dev).unwrap();
        let read = x.upsample_nearest2d(h * spec.upsample, w * spec.upsample).unwrap();
        let read = read.pad_with_zeros(3, 0, spec.pad_after).unwrap().pad_with_zeros(2, 0, spec.pad_after).unwrap();
        let plain = read.conv2d(&wt, spec.padding, spec.stride, 1, 1).unwrap();
        let want = plain.broadcast_add(&bias.reshape((1, c_out, 1, 1)).unwrap()).unwrap();
        let skip = Tensor::randn(0f32, 1.0, want.dims(), &dev).unwrap();
        let max_abs = |t: Tensor| t.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        let tol = 1e-5 * max_abs(want.clone()).max(1.0) * (c_in * k * k) as f32;
        for (bias, residual, want) in
            [(Some(&bias), None, want.clone()), (Some(&bias), Some(&skip), (&want + &skip).unwrap()), (None, None, plain)]
        {
            let got = conv2d(&x, &wt, bias, residual, spec).unwrap().expect("kernel applies");
            assert_eq!(got.dims(), want.dims(), "shape for {b}x{c_in}x{h}x{w} k{k} {spec:?}");
            let err = max_abs((got - &want).unwrap());
            assert!(
                err <= tol,
                "{b}x{c_in}x{h}x{w} k{k} {spec:?} bias {} residual {}: max error {err}",
                bias.is_some(),
                residual.is_some()
            );
        }
    }

    #[test]
    fn matches_candle_on_edge_shapes() {
        let s = ConvSpec::new;
        check(1, 3, 8, (7, 9), 3, s(1, 1)); // odd sizes, padding 1
        check(2, 5, 7, (16, 28), 3, s(1, 1)); // channel counts not a multiple of the vector width
        check(1, 4, 6, (9, 13), 3, s(2, 0)); // stride 2, no padding
        check(1, 4, 6, (10, 14), 3, s(2, 1)); // stride 2, padding
        check(2, 17, 9, (5, 11), 1, s(1, 0)); // 1x1
        check(1, 6, 5, (6, 7), 1, s(2, 0)); // 1x1 strided
        check(1, 3, 4, (2, 3), 3, s(1, 1)); // smaller than the kernel, padded
        check(1, 2, 3, (40, 60), 3, s(1, 1)); // several bands
        check(1, 8, 4, (3, 3), 3, s(1, 0)); // one output pixel
                                            // MagVIT's Downsample (right/bottom pad 1, stride 2) and Upsample (nearest x2, conv3x3).
        check(2, 6, 5, (16, 28), 3, ConvSpec { pad_after: 1, ..s(2, 0) });
        check(1, 5, 4, (7, 9), 3, ConvSpec { pad_after: 1, ..s(2, 0) });
        check(2, 6, 5, (8, 14), 3, ConvSpec { upsample: 2, ..s(1, 1) });
        check(1, 3, 7, (5, 3), 3, ConvSpec { upsample: 2, ..s(1, 1) });
        check(1, 4, 4, (4, 6), 1, ConvSpec { upsample: 2, ..s(1, 0) });
    }

    #[test]
    fn results_are_bit_identical_run_to_run() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 16, 48, 56), &dev).unwrap();
        let w = Tensor::randn(0f32, 0.1, (24, 16, 3, 3), &dev).unwrap();
        let run = || conv2d(&x, &w, None, None, ConvSpec::new(1, 1)).unwrap().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let a = run();
        for _ in 0..3 {
            assert!(a.iter().zip(run()).all(|(p, q)| p.to_bits() == q.to_bits()));
        }
    }

    #[test]
    fn does_not_apply_where_gradients_are_tracked() {
        let dev = Device::Cpu;
        let x = candle_core::Var::randn(0f32, 1.0, (1, 2, 5, 5), &dev).unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 2, 3, 3), &dev).unwrap();
        assert!(conv2d(x.as_tensor(), &w, None, None, ConvSpec::new(1, 1)).unwrap().is_none());
    }
}
