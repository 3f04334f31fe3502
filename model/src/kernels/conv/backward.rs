//! The training path: a convolution whose backward pass runs on the same im2col bands and
//! gemm as its forward. For y = w ⋆ x with col = im2col(x):
//!   dw = Σ_bands dy · colᵀ          (the weight gradient, one accumulating gemm per band)
//!   dx = col2im(wᵀ · dy)            (the input gradient, col2im the adjoint of im2col)
//! so padding, stride, `pad_after` and the never-materialised nearest upsampling are undone
//! exactly as they were read.
//!
//! Why: candle's conv2d backward goes through its conv_transpose2d and a conv2d of the
//! transposed operands, single-threaded dot products in places, which kept the small
//! MagVIT-v2 at ~18 s a training step on 2 cores (issue 28, part 4).

use super::forward::run_forward;
use super::gemm::{gemm, View};
use super::geometry::Geometry;
use super::{count_flops, f32_slice, ConvSpec};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// conv(x, w) (+ bias) as `spec` reads it, differentiable in every operand.
pub(super) struct TrainableConv {
    pub spec: ConvSpec,
}

impl TrainableConv {
    fn forward(&self, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, bias: Option<&[f32]>) -> Result<(CpuStorage, Shape)> {
        run_forward(self.spec, (xs, xl), (ws, wl), None, bias, None)
    }

    /// (dx, dw): each only where its operand tracks a gradient (an image input needs none).
    fn gradients(&self, x: &Tensor, w: &Tensor, dy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (_, _, h, wd) = x.dims4()?;
        let (_, _, kh, kw) = w.dims4()?;
        let dx = x.track_op().then(|| w.apply_op2_no_bwd(dy, &InputGradient { spec: self.spec, hw: (h, wd) })).transpose()?;
        let dw = w.track_op().then(|| x.apply_op2_no_bwd(dy, &WeightGradient { spec: self.spec, k: (kh, kw) })).transpose()?;
        Ok((dx, dw))
    }
}

impl CustomOp2 for TrainableConv {
    fn name(&self) -> &'static str {
        "im2col-band-conv2d-trainable"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout) -> Result<(CpuStorage, Shape)> {
        self.forward(xs, xl, ws, wl, None)
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        self.gradients(x, w, &dy.contiguous()?)
    }
}

/// With a bias (C_out) as the third operand: its gradient, Σ dy over images and pixels, is a
/// sum along contiguous rows, where candle's broadcast-add backward sums over strided dims.
impl CustomOp3 for TrainableConv {
    fn name(&self) -> &'static str {
        "im2col-band-conv2d-bias-trainable"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.forward(xs, xl, ws, wl, Some(f32_slice(bs, bl, "bias")?))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let (dx, dw) = self.gradients(x, w, &dy)?;
        let (b, c, h, wd) = dy.dims4()?;
        let db = bias.track_op().then(|| dy.reshape((b, c, h * wd))?.sum(2)?.sum(0)).transpose()?;
        Ok((dx, dw, db))
    }
}

/// (w, dy) -> dx for an input of `hw`.
struct InputGradient {
    spec: ConvSpec,
    hw: (usize, usize),
}

impl CustomOp2 for InputGradient {
    fn name(&self) -> &'static str {
        "im2col-band-conv2d-input-gradient"
    }

    fn cpu_fwd(&self, ws: &CpuStorage, wl: &Layout, gs: &CpuStorage, gl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (c_out, c_in, kh, kw) = wl.shape().dims4()?;
        let g = Geometry::new((gl.shape().dims4()?.0, c_in, self.hw.0, self.hw.1), (c_out, kh, kw), self.spec)?;
        check_output(&g, gl)?;
        let dx = input_gradient(&g, f32_slice(ws, wl, "weight")?, f32_slice(gs, gl, "output gradient")?);
        Ok((CpuStorage::F32(dx), Shape::from((g.b, g.c_in, g.h, g.w))))
    }
}

/// (x, dy) -> dw for a `k` kernel.
struct WeightGradient {
    spec: ConvSpec,
    k: (usize, usize),
}

impl CustomOp2 for WeightGradient {
    fn name(&self) -> &'static str {
        "im2col-band-conv2d-weight-gradient"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, gs: &CpuStorage, gl: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = Geometry::new(xl.shape().dims4()?, (gl.shape().dims4()?.1, self.k.0, self.k.1), self.spec)?;
        check_output(&g, gl)?;
        let dw = weight_gradient(&g, f32_slice(xs, xl, "input")?, f32_slice(gs, gl, "output gradient")?);
        Ok((CpuStorage::F32(dw), Shape::from((g.c_out, g.c_in, g.kh, g.kw))))
    }
}

fn check_output(g: &Geometry, dy: &Layout) -> Result<()> {
    let want = [g.b, g.c_out, g.oh, g.ow];
    if dy.dims() != want {
        candle_core::bail!("conv2d backward: output gradient of shape {:?}, the convolution's output is {want:?}", dy.dims());
    }
    Ok(())
}

/// dx (b, c_in, h, w) = col2im(wᵀ · dy), band by band within each image (the bands of one image
/// overlap in dx, so they run in order; col2im spreads over the channels). Images run one
/// after another on gemm's threads or, with at least as many as threads, in parallel.
fn input_gradient(g: &Geometry, w: &[f32], dy: &[f32]) -> Vec<f32> {
    count_flops(g);
    let (k_size, plane) = (g.k_size(), g.plane());
    let (rows_per_band, _) = g.bands();
    let image = |bi: usize, dx: &mut [f32], col: &mut Vec<f32>, threads: usize| {
        let wt = View::transposed(w.as_ptr(), k_size);
        for oy0 in (0..g.oh).step_by(rows_per_band) {
            let rows = rows_per_band.min(g.oh - oy0);
            let n = rows * g.ow;
            let dy_band = View::rows(dy[bi * g.c_out * plane + oy0 * g.ow..].as_ptr(), plane);
            if g.is_pointwise() {
                // SAFETY: the band's columns oy0·w.. of dx's c_in rows of h·w, this image's own.
                unsafe { gemm(dx[oy0 * g.w..].as_mut_ptr(), g.h * g.w, wt, dy_band, (g.c_in, g.c_out, n), false, threads) };
            } else {
                col.resize(k_size * n, 0.0);
                // SAFETY: col holds k_size rows of n; wᵀ is (k_size, c_out), dy's band (c_out, n).
                unsafe { gemm(col.as_mut_ptr(), n, wt, dy_band, (k_size, g.c_out, n), false, threads) };
                g.col2im(col, oy0, rows, dx);
            }
        }
    };
    let mut dx = vec![0f32; g.b * g.image()];
    let threads = rayon::current_num_threads();
    if threads > 1 && g.b >= threads {
        dx.par_chunks_mut(g.image()).enumerate().for_each_init(Vec::new, |col, (bi, d)| image(bi, d, col, 1));
    } else {
        let mut col = Vec::new();
        for (bi, d) in dx.chunks_mut(g.image()).enumerate() {
            image(bi, d, &mut col, threads);
        }
    }
    dx
}

/// dw (c_out, c_in·kh·kw) = Σ over images and bands of dy_band · col_bandᵀ. With several images
/// per thread, each fixed group of images sums into its own partial and the partials are
/// added in order, so the result does not depend on scheduling.
fn weight_gradient(g: &Geometry, x: &[f32], dy: &[f32]) -> Vec<f32> {
    count_flops(g);
    let (k_size, plane) = (g.k_size(), g.plane());
    let (rows_per_band, _) = g.bands();
    let image = |bi: usize, dw: &mut [f32], col: &mut Vec<f32>, threads: usize| {
        let img = &x[bi * g.image()..(bi + 1) * g.image()];
        for oy0 in (0..g.oh).step_by(rows_per_band) {
            let rows = rows_per_band.min(g.oh - oy0);
            let n = rows * g.ow;
            let dy_band = View::rows(dy[bi * g.c_out * plane + oy0 * g.ow..].as_ptr(), plane);
            let col_t = if g.is_pointwise() {
                View::transposed(img[oy0 * g.w..].as_ptr(), g.h * g.w)
            } else {
                col.resize(k_size * n, 0.0);
                g.im2col(img, oy0, rows, col);
                View::transposed(col.as_ptr(), n)
            };
            // SAFETY: dw holds c_out rows of k_size; dy's band is (c_out, n), colᵀ (n, k_size).
            unsafe { gemm(dw.as_mut_ptr(), k_size, dy_band, col_t, (g.c_out, n, k_size), true, threads) };
        }
    };
    let threads = rayon::current_num_threads();
    let mut dw = vec![0f32; g.c_out * k_size];
    if threads > 1 && g.b >= threads {
        let per_group = g.b.div_ceil(threads);
        let partials: Vec<Vec<f32>> = (0..g.b)
            .step_by(per_group)
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|b0| {
                let (mut part, mut col) = (vec![0f32; g.c_out * k_size], Vec::new());
                for bi in b0..(b0 + per_group).min(g.b) {
                    image(bi, &mut part, &mut col, 1);
                }
                part
            })
            .collect();
        for part in partials {
            dw.iter_mut().zip(part).for_each(|(d, p)| *d += p);
        }
    } else {
        let mut col = Vec::new();
        for bi in 0..g.b {
            image(bi, &mut dw, &mut col, threads);
        }
    }
    dw
}
