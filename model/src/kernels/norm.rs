//! GroupNorm, optionally fused with the SiLU after it (the MagVIT-v2 ResnetBlock's
//! `GN -> swish`), for NCHW f32 in one threaded pass per group: the statistics (two-pass, f64
//! sums) and then affine + SiLU written once. candle's GroupNorm is a chain of single-threaded
//! ops (mean, subtract, square, mean, sqrt, divide, scale, shift), each a pass over memory with
//! its own output, and SiLU another; at 128 x 256 x 448 that held one core for ~1 s per block.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// GroupNorm of `x` (B, C, …) over `groups` groups with per-channel `gamma`, `beta` and `eps`,
/// then SiLU when `silu`; `None` where this kernel does not apply (switched off, not CPU/f32,
/// gradients tracked, C not divisible by `groups`).
pub fn group_norm(x: &Tensor, groups: usize, gamma: &Tensor, beta: &Tensor, eps: f64, silu: bool) -> Result<Option<Tensor>> {
    if !applies(x, groups, gamma, beta)? || [x, gamma, beta].iter().any(|t| t.track_op()) {
        return Ok(None);
    }
    let op = GroupNorm { groups, gamma: gamma.to_vec1()?, beta: beta.to_vec1()?, eps, silu };
    x.contiguous()?.apply_op1_no_bwd(&op).map(Some)
}

/// Whether the kernels take this GroupNorm: switched on, CPU f32, (B, C, …) with C split evenly
/// into `groups` and per-channel γ, β.
fn applies(x: &Tensor, groups: usize, gamma: &Tensor, beta: &Tensor) -> Result<bool> {
    let c = if x.rank() >= 2 { x.dim(1)? } else { 0 };
    Ok(crate::kernels::switch::current().conv
        && [x, gamma, beta].iter().all(|t| t.dtype() == DType::F32 && t.device().is_cpu())
        && x.rank() >= 3
        && groups > 0
        && c % groups == 0
        && gamma.dims() == [c]
        && beta.dims() == [c])
}

struct GroupNorm {
    groups: usize,
    gamma: Vec<f32>,
    beta: Vec<f32>,
    eps: f64,
    silu: bool,
}

impl CustomOp1 for GroupNorm {
    fn name(&self) -> &'static str {
        "group-norm-silu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "input")?;
        let g = Groups::of(l, self.groups);
        Ok((CpuStorage::F32(normalize(&g, x, &self.gamma, &self.beta, self.eps, self.silu)), l.shape().clone()))
    }
}

/// How an NCHW input splits into groups: `channels` per group, `plane` values per channel.
#[derive(Clone, Copy)]
struct Groups {
    groups: usize,
    channels: usize,
    plane: usize,
}

impl Groups {
    fn of(l: &Layout, groups: usize) -> Self {
        let dims = l.shape().dims();
        Groups { groups, channels: dims[1] / groups, plane: dims[2..].iter().product() }
    }

    /// Values in one (image, group) block.
    fn len(&self) -> usize {
        self.channels * self.plane
    }
}

/// One (image, group) block's mean and 1/√(var + eps) (two-pass, f64 sums).
fn statistics(xs: &[f32], eps: f64) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = lane_sum(xs, |v| v) / n;
    let m = mean as f32;
    let var = lane_sum(xs, |v| (v - m) * (v - m)) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// Channel c's affine (a, b) with GroupNorm(x) = x·a + b: a = inv·γ, b = β − mean·inv·γ.
fn affine((mean, inv): (f64, f64), gamma: f32, beta: f32) -> (f32, f32) {
    ((inv * gamma as f64) as f32, (beta as f64 - mean * inv * gamma as f64) as f32)
}

/// x's GroupNorm as one affine map (a, b) per (image, channel), image-major: the statistics of
/// each (image, group) block, threaded over the blocks.
fn channel_maps(g: &Groups, x: &[f32], gamma: &[f32], beta: &[f32], eps: f64) -> Vec<(f32, f32)> {
    x.par_chunks(g.len())
        .enumerate()
        .flat_map_iter(|(bg, block)| {
            let stats = statistics(block, eps);
            let c0 = (bg % g.groups) * g.channels;
            (c0..c0 + g.channels).map(move |c| affine(stats, gamma[c], beta[c]))
        })
        .collect()
}

/// GroupNorm (then SiLU when `silu`) of x: its channel maps, then one threaded pass over the
/// channels.
fn normalize(g: &Groups, x: &[f32], gamma: &[f32], beta: &[f32], eps: f64, silu: bool) -> Vec<f32> {
    let maps = channel_maps(g, x, gamma, beta, eps);
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(g.plane).zip(x.par_chunks(g.plane)).zip(maps.par_iter()).for_each(|((o, xc), &map)| apply(xc, map, silu, o));
    out
}

/// One channel's values `xc` as GroupNorm (a, b) and then SiLU (when `silu`) leave them, into `out`.
fn apply(xc: &[f32], (a, b): (f32, f32), silu: bool, out: &mut [f32]) {
    out.iter_mut().zip(xc).for_each(|(y, &v)| *y = v * a + b);
    if silu {
        crate::kernels::simd::silu_in_place(out);
    }
}

/// GroupNorm (+ SiLU) of an NCHW input as per-(image, channel) affine maps, for a consumer that
/// reads every value once anyway (the conv's input copy) to apply while it reads: the maps
/// `group_norm` applies (`channel_maps`), so the values are bit for bit its output's.
pub struct ChannelAffine {
    /// (a, b) per image and channel, image-major: GroupNorm(x) = x·a + b.
    maps: Vec<(f32, f32)>,
    silu: bool,
}

impl ChannelAffine {
    /// The maps of x (B, C, …) contiguous, or `None` where `group_norm` would not apply.
    pub fn of(x: &Tensor, groups: usize, gamma: &Tensor, beta: &Tensor, eps: f64, silu: bool) -> Result<Option<Self>> {
        if !applies(x, groups, gamma, beta)? || [x, gamma, beta].iter().any(|t| t.track_op()) || !x.is_contiguous() {
            return Ok(None);
        }
        let (gamma, beta) = (gamma.to_vec1::<f32>()?, beta.to_vec1::<f32>()?);
        let (storage, layout) = x.storage_and_layout();
        let candle_core::Storage::Cpu(cpu) = &*storage else { return Ok(None) };
        let xs = f32_slice(cpu, layout, "input")?;
        Ok(Some(ChannelAffine { maps: channel_maps(&Groups::of(layout, groups), xs, &gamma, &beta, eps), silu }))
    }

    /// Channel `c` of image `image` (its values `xc`) normalised into `out`.
    pub fn apply(&self, image: usize, c: usize, channels: usize, xc: &[f32], out: &mut [f32]) {
        apply(xc, self.maps[image * channels + c], self.silu, out)
    }

    /// Maps held: images x channels.
    pub fn len(&self) -> usize {
        self.maps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.maps.is_empty()
    }
}

/// GroupNorm (+ SiLU) of `x` as `group_norm`, differentiable in x, γ and β: the training path
/// (the backward below), where gradients are tracked. `None` where it does not apply.
pub fn group_norm_with_grad(x: &Tensor, groups: usize, gamma: &Tensor, beta: &Tensor, eps: f64, silu: bool) -> Result<Option<Tensor>> {
    if !applies(x, groups, gamma, beta)? {
        return Ok(None);
    }
    x.contiguous()?.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, TrainableGroupNorm { groups, eps, silu }).map(Some)
}

/// GroupNorm (+ SiLU) with γ, β as operands, so they get gradients.
struct TrainableGroupNorm {
    groups: usize,
    eps: f64,
    silu: bool,
}

impl CustomOp3 for TrainableGroupNorm {
    fn name(&self) -> &'static str {
        "group-norm-silu-trainable"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, gamma, beta) = (f32_slice(xs, xl, "input")?, f32_slice(gs, gl, "gamma")?, f32_slice(bs, bl, "beta")?);
        Ok((CpuStorage::F32(normalize(&Groups::of(xl, self.groups), x, gamma, beta, self.eps, self.silu)), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c = gamma.dim(0)?;
        // One pass computes all three gradients, packed [dx | dγ | dβ].
        let packed = x.apply_op3_no_bwd(
            &Tensor::cat(&[gamma, beta], 0)?,
            &dy.contiguous()?,
            &GroupNormGradient { groups: self.groups, eps: self.eps, silu: self.silu },
        )?;
        let n = x.elem_count();
        let dx = packed.narrow(0, 0, n)?.reshape(x.shape())?;
        Ok((Some(dx), Some(packed.narrow(0, n, c)?), Some(packed.narrow(0, n + c, c)?)))
    }
}

/// (x, [γ | β], dout) -> [dx | dγ | dβ]. Per (image, group) block of m values with x̂ =
/// (x − mean)·inv and dy = dout·silu'(y) (or dout): dβ_c = Σ dy, dγ_c = Σ dy·x̂ (over images
/// and the plane), dx = inv·(γ_c·dy − mean(γ·dy) − x̂·mean(γ·dy·x̂)), the means over the block.
struct GroupNormGradient {
    groups: usize,
    eps: f64,
    silu: bool,
}

impl CustomOp3 for GroupNormGradient {
    fn name(&self) -> &'static str {
        "group-norm-silu-gradient"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
        ds: &CpuStorage,
        dl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, params, dout) = (f32_slice(xs, xl, "input")?, f32_slice(ps, pl, "gamma and beta")?, f32_slice(ds, dl, "output gradient")?);
        let g = Groups::of(xl, self.groups);
        let c = g.groups * g.channels;
        let (gamma, beta) = params.split_at(c);
        let mut out = vec![0f32; x.len() + 2 * c];
        let (dx, dparams) = out.split_at_mut(x.len());
        // Per block: (Σ dy, Σ dy·x̂) of each of its channels.
        let sums: Vec<Vec<(f64, f64)>> = dx
            .par_chunks_mut(g.len())
            .zip(x.par_chunks(g.len()).zip(dout.par_chunks(g.len())))
            .enumerate()
            .map(|(bg, (dxs, (xs, douts)))| {
                let (mean, inv) = statistics(xs, self.eps);
                let c0 = (bg % g.groups) * g.channels;
                let mut per_channel = Vec::with_capacity(g.channels);
                // Pass 1: dy into dx's place, and the channel sums.
                for ci in 0..g.channels {
                    let span = ci * g.plane..(ci + 1) * g.plane;
                    let (d, xc, oc) = (&mut dxs[span.clone()], &xs[span.clone()], &douts[span]);
                    if self.silu {
                        let (a, b) = affine((mean, inv), gamma[c0 + ci], beta[c0 + ci]);
                        d.iter_mut().zip(xc).for_each(|(y, &v)| *y = v * a + b);
                        crate::kernels::simd::silu_derivative_in_place(d);
                        d.iter_mut().zip(oc).for_each(|(y, &o)| *y *= o);
                    } else {
                        d.copy_from_slice(oc);
                    }
                    let m = mean as f32;
                    let sum_dy = lane_sum2(d, xc, |dy, _| dy);
                    let sum_dy_xhat = lane_sum2(d, xc, |dy, v| dy * (v - m)) * inv;
                    per_channel.push((sum_dy, sum_dy_xhat));
                }
                // Pass 2: dx = dy·(inv·γ_c) + x·q + r, q and r from the block's means.
                let m = g.len() as f64;
                let mean_gdy = per_channel.iter().zip(&gamma[c0..]).map(|((s, _), &gm)| s * gm as f64).sum::<f64>() / m;
                let mean_gdy_xhat = per_channel.iter().zip(&gamma[c0..]).map(|((_, t), &gm)| t * gm as f64).sum::<f64>() / m;
                let q = (-inv * inv * mean_gdy_xhat) as f32;
                let r = (-inv * mean_gdy + mean * inv * inv * mean_gdy_xhat) as f32;
                for (ci, (d, xc)) in dxs.chunks_mut(g.plane).zip(xs.chunks(g.plane)).enumerate() {
                    let p = (inv * gamma[c0 + ci] as f64) as f32;
                    d.iter_mut().zip(xc).for_each(|(dy, &v)| *dy = *dy * p + v * q + r);
                }
                per_channel
            })
            .collect();
        // dγ, dβ: the blocks' channel sums added over the images, in order.
        let (dgamma, dbeta) = dparams.split_at_mut(c);
        let (mut sg, mut sb) = (vec![0f64; c], vec![0f64; c]);
        for (bg, block) in sums.iter().enumerate() {
            let c0 = (bg % g.groups) * g.channels;
            for (ci, (s, t)) in block.iter().enumerate() {
                sb[c0 + ci] += s;
                sg[c0 + ci] += t;
            }
        }
        dgamma.iter_mut().zip(sg).for_each(|(d, v)| *d = v as f32);
        dbeta.iter_mut().zip(sb).for_each(|(d, v)| *d = v as f32);
        Ok((CpuStorage::F32(out), Shape::from(x.len() + 2 * c)))
    }
}

/// The f32 contents of a contiguous operand (`what` names it in the error).
fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    super::contiguous_f32(s, l, "group norm", what)
}

/// Σ f(x): in 16 f32 lanes over blocks of 1024 (so the loop vectorises), the blocks' sums in
/// f64 (so a group of ~10^6 values keeps its digits).
fn lane_sum(xs: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    lane_sum2(xs, xs, |v, _| f(v))
}

/// Σ f(a, b) over two equal-length slices, summed as `lane_sum` does.
fn lane_sum2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f64 {
    a.chunks(1024)
        .zip(b.chunks(1024))
        .map(|(ba, bb)| {
            let mut acc = [0f32; 16];
            let (mut la, mut lb) = (ba.chunks_exact(16), bb.chunks_exact(16));
            for (va, vb) in (&mut la).zip(&mut lb) {
                for l in 0..16 {
                    acc[l] += f(va[l], vb[l]);
                }
            }
            let tail: f32 = la.remainder().iter().zip(lb.remainder()).map(|(&p, &q)| f(p, q)).sum();
            acc.iter().map(|&a| a as f64).sum::<f64>() + tail as f64
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Module};

    #[test]
    fn matches_candles_group_norm_and_silu() {
        let dev = Device::Cpu;
        for (b, c, h, w, groups) in [(2, 64, 9, 13, 32), (1, 32, 16, 28, 32), (1, 96, 5, 7, 32), (3, 8, 4, 4, 4)] {
            let x = (Tensor::randn(0f32, 2.0, (b, c, h, w), &dev).unwrap() + 0.7).unwrap();
            let gamma = Tensor::randn(1f32, 0.3, c, &dev).unwrap();
            let beta = Tensor::randn(0f32, 0.3, c, &dev).unwrap();
            let gn = candle_nn::GroupNorm::new(gamma.clone(), beta.clone(), c, groups, 1e-6).unwrap();
            let want = gn.forward(&x).unwrap();
            for silu in [false, true] {
                let want = if silu { want.silu().unwrap() } else { want.clone() };
                let got = group_norm(&x, groups, &gamma, &beta, 1e-6, silu).unwrap().expect("kernel applies");
                let err = (got - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
                assert!(err < 2e-5, "{b}x{c}x{h}x{w} / {groups} silu {silu}: max error {err}");
            }
        }
    }

    #[test]
    fn gradients_match_candles_group_norm_and_silu() {
        let dev = Device::Cpu;
        for (b, c, h, w, groups) in [(2, 64, 9, 13, 32), (1, 32, 16, 28, 32), (3, 8, 4, 4, 4)] {
            let x = candle_core::Var::from_tensor(&(Tensor::randn(0f32, 2.0, (b, c, h, w), &dev).unwrap() + 0.7).unwrap()).unwrap();
            let gamma = candle_core::Var::from_tensor(&Tensor::randn(1f32, 0.3, c, &dev).unwrap()).unwrap();
            let beta = candle_core::Var::from_tensor(&Tensor::randn(0f32, 0.3, c, &dev).unwrap()).unwrap();
            let r = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap();
            for silu in [false, true] {
                let grads = |y: Tensor| {
                    let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
                    [&x, &gamma, &beta].map(|v| g.get(v).expect("a gradient").clone())
                };
                let gn = candle_nn::GroupNorm::new(gamma.as_tensor().clone(), beta.as_tensor().clone(), c, groups, 1e-6).unwrap();
                let want = gn.forward(&x).unwrap();
                let want = if silu { want.silu().unwrap() } else { want };
                let got = group_norm_with_grad(&x, groups, &gamma, &beta, 1e-6, silu).unwrap().expect("kernel applies");
                let max_abs = |t: &Tensor| t.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
                assert!(max_abs(&(&got - &want).unwrap()) < 2e-5, "forward {b}x{c}x{h}x{w} silu {silu}");
                for (name, got, want) in ["dx", "dgamma", "dbeta"].into_iter().zip(grads(got)).zip(grads(want)).map(|((n, g), w)| (n, g, w))
                {
                    assert_eq!(got.dims(), want.dims(), "{name}");
                    let err = max_abs(&(&got - &want).unwrap());
                    assert!(err <= 1e-4 * max_abs(&want).max(1.0), "{name} {b}x{c}x{h}x{w} / {groups} silu {silu}: max error {err}");
                }
            }
        }
    }
}
