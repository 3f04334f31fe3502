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
//!
//! Convolutions but the 1x1s skip the im2col altogether on the
//! project's own register tiles (`tiles`) where the CPU has AVX-512 or AVX2.
//!
//! `geometry`: where each tap reads (im2col and its adjoint col2im); `gemm`: the strided
//! product; `tiles`: the stride-1 path; `forward`: inference; `backward`: the training path
//! (`conv2d_with_grad`).

mod amx_tiles;
mod backward;
mod forward;
mod gemm;
mod geometry;
mod tiles;

use crate::kernels::norm::ChannelAffine;
use candle_core::{CpuStorage, DType, Layout, Result, Tensor};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Multiply-add FLOPs (2 per MAC) of every convolution this kernel ran in the process.
static FLOPS: AtomicU64 = AtomicU64::new(0);

/// FLOPs of the convolutions run by this kernel so far (benchmarks take differences).
pub fn flops_so_far() -> u64 {
    FLOPS.load(Ordering::Relaxed)
}

/// Whether inference convolutions run with bf16 operands on the AMX tile unit where the CPU
/// has it (`amx_tiles`); off unless chosen, since the rounding moves values (and codes near a
/// sign change). Process-wide like `kernels::switch`: a rollout never mixes precisions.
static BF16: AtomicBool = AtomicBool::new(false);

/// Chooses bf16 convolutions on AMX (where the CPU has it) from here on.
pub fn set_bf16(on: bool) {
    BF16.store(on, Ordering::Relaxed);
}

/// Whether `set_bf16` chose bf16 convolutions.
pub fn bf16_convs() -> bool {
    BF16.load(Ordering::Relaxed)
}

/// Whether bf16 convolutions would run here: chosen, and the CPU has AMX-BF16.
pub fn bf16_runs() -> bool {
    bf16_convs() && crate::kernels::amx::available()
}

/// The precision the convolutions run in, as recordings, eval tables and benches name it.
pub fn precision() -> &'static str {
    if bf16_runs() {
        "bf16 operands on AMX, f32 sums"
    } else {
        "f32"
    }
}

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
    pub(crate) fn out_hw(&self, (h, w): (usize, usize), (kh, kw): (usize, usize)) -> Option<(usize, usize)> {
        let span = |n: usize, k: usize| (n * self.upsample + 2 * self.padding + self.pad_after).checked_sub(k).map(|d| d / self.stride + 1);
        Some((span(h, kh)?, span(w, kw)?))
    }
}

fn f32_cpu(t: &Tensor) -> bool {
    t.dtype() == DType::F32 && t.device().is_cpu()
}

/// The output's (rows, cols) where the kernels take this convolution (switched on, CPU f32,
/// rank 4, matching channels, a C_out bias, a kernel that fits), else `None`.
fn output_hw(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, spec: ConvSpec) -> Result<Option<(usize, usize)>> {
    let applies = crate::kernels::switch::current().conv
        && [x, w].iter().all(|t| f32_cpu(t) && t.rank() == 4)
        && bias.is_none_or(|b| f32_cpu(b) && b.dims() == [w.dim(0).unwrap_or(0)])
        && x.dim(1)? == w.dim(1)?
        && spec.stride >= 1
        && spec.upsample >= 1;
    Ok(if applies { spec.out_hw((x.dim(2)?, x.dim(3)?), (w.dim(2)?, w.dim(3)?)) } else { None })
}

/// `x` (B, C_in, H, W) convolved with `w` (C_out, C_in, KH, KW) as `spec` reads it, plus
/// `bias` (C_out) and plus `residual` (the output's shape: a ResnetBlock's skip, added as the
/// gemm accumulates); `None` where this kernel does not apply (switched off, not CPU/f32,
/// gradients tracked, or shapes it does not take).
pub fn conv2d(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, residual: Option<&Tensor>, spec: ConvSpec) -> Result<Option<Tensor>> {
    if !inference_applies(x, w, bias, residual, spec)? {
        return Ok(None);
    }
    run(x, w, bias, residual, spec, None).map(Some)
}

/// Whether the inference op takes these operands: `output_hw`'s checks, no gradients tracked,
/// and a residual (if any) of the output's shape.
fn inference_applies(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, residual: Option<&Tensor>, spec: ConvSpec) -> Result<bool> {
    let tracked = [Some(x), Some(w), bias, residual].into_iter().flatten().any(|t| t.track_op());
    let Some((oh, ow)) = output_hw(x, w, bias, spec)?.filter(|_| !tracked) else { return Ok(false) };
    Ok(residual.is_none_or(|r| f32_cpu(r) && r.dims() == [x.dim(0).unwrap_or(0), w.dim(0).unwrap_or(0), oh, ow]))
}

/// The inference op on operands `conv2d` or `conv2d_after_group_norm` has checked.
fn run(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    residual: Option<&Tensor>,
    spec: ConvSpec,
    prologue: Option<ChannelAffine>,
) -> Result<Tensor> {
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    let op = forward::Conv { spec, bias: bias.map(|b| b.to_vec1()).transpose()?, prologue };
    match residual {
        Some(r) => x.apply_op3_no_bwd(&w, &r.contiguous()?, &op),
        None => x.apply_op2_no_bwd(&w, &op),
    }
}

/// GroupNorm's parameters, for a conv that applies them to its input (`conv2d_after_group_norm`).
pub struct GroupNormParams<'a> {
    pub groups: usize,
    pub gamma: &'a Tensor,
    pub beta: &'a Tensor,
    pub eps: f64,
    pub silu: bool,
}

/// `conv2d` of GroupNorm(x) (then SiLU where `norm.silu`) without forming the normalised
/// tensor: the statistics are one read of x and the affine + SiLU are applied as the conv reads
/// its input (the ResnetBlock's `GN -> swish -> conv`); bit for bit `conv2d` of
/// `kernels::norm::group_norm`'s output. `None` where either kernel does not apply.
pub fn conv2d_after_group_norm(
    x: &Tensor,
    norm: &GroupNormParams,
    w: &Tensor,
    bias: Option<&Tensor>,
    residual: Option<&Tensor>,
    spec: ConvSpec,
) -> Result<Option<Tensor>> {
    if !inference_applies(x, w, bias, residual, spec)? {
        return Ok(None);
    }
    let x = x.contiguous()?;
    let Some(prologue) = ChannelAffine::of(&x, norm.groups, norm.gamma, norm.beta, norm.eps, norm.silu)? else { return Ok(None) };
    run(&x, w, bias, residual, spec, Some(prologue)).map(Some)
}

/// `x` (B, C_in, H, W) convolved with `w` (C_out, C_in, KH, KW) as `spec` reads it, with a
/// backward pass on the same kernels (`backward`): the training path, where gradients are
/// tracked, plus `bias` (C_out). A residual stays with the caller (an add, whose gradient is the
/// identity). `None` where this kernel does not apply (switched off, not CPU/f32, shapes it
/// does not take).
pub fn conv2d_with_grad(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, spec: ConvSpec) -> Result<Option<Tensor>> {
    if output_hw(x, w, bias, spec)?.is_none() {
        return Ok(None);
    }
    let (x, w, op) = (x.contiguous()?, w.contiguous()?, backward::TrainableConv { spec });
    Ok(Some(match bias {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, op)?,
        None => x.apply_op2(&w, op)?,
    }))
}

/// Counts `g`'s multiply-adds into the process-wide FLOP counter.
fn count_flops(g: &geometry::Geometry) {
    FLOPS.fetch_add(g.flops(), Ordering::Relaxed);
}

/// The f32 contents of a contiguous operand (`what` names it in the error).
fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    super::contiguous_f32(s, l, "conv2d", what)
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

    /// The bf16 AMX conv against the f32 im2col bands run on the same operands rounded to bf16
    /// (after the GroupNorm + SiLU where one is applied): the products of bf16 pairs are exact,
    /// so only the summation order differs. Odd sizes, stride 1 and 2, Upsample, two channel
    /// groups and several k steps, bias and residual; bit-identical on one thread and on all.
    /// Runs where the CPU has AMX-BF16 (elsewhere there is nothing to check).
    #[test]
    fn bf16_tiles_match_the_f32_conv_of_bf16_rounded_operands() {
        use geometry::Geometry;
        if !crate::kernels::amx::available() {
            return;
        }
        let round = |v: &[f32]| v.iter().map(|x| f32::from_bits(amx_tiles::bf16_bits_for_tests(*x) << 16)).collect::<Vec<f32>>();
        let s = ConvSpec::new;
        let cases = [
            (1, 32, 32, (7, 9), s(1, 1), false),
            (2, 64, 64, (16, 28), s(1, 1), true), // two k steps, two channel groups, GroupNorm
            (1, 32, 32, (5, 70), s(1, 1), false), // rows wider than a pixel block pair
            (1, 64, 32, (9, 11), ConvSpec { pad_after: 1, ..s(2, 0) }, true), // Downsample
            (1, 32, 64, (6, 10), ConvSpec { upsample: 2, ..s(1, 1) }, false), // Upsample
        ];
        let single = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let dev = Device::Cpu;
        for (b, c_in, c_out, (h, w), spec, norm) in cases {
            let g = Geometry::new((b, c_in, h, w), (c_out, 3, 3), spec).unwrap();
            let rand = |n: usize, seed: u32| {
                (0..n).map(|i| ((i as u32 ^ seed).wrapping_mul(2654435761) >> 8) as f32 / (1 << 23) as f32 - 1.0).collect::<Vec<f32>>()
            };
            let (x, wt) = (rand(g.b * g.image(), 1), rand(c_out * g.k_size(), 2));
            let (bias, residual) = (rand(c_out, 3), rand(g.b * c_out * g.plane(), 4));
            let maps = norm.then(|| {
                let t = Tensor::from_vec(x.clone(), (b, c_in, h, w), &dev).unwrap();
                let (gamma, beta) = (Tensor::ones(c_in, DType::F32, &dev).unwrap(), Tensor::zeros(c_in, DType::F32, &dev).unwrap());
                ChannelAffine::of(&t, 8, &gamma, &beta, 1e-6, true).unwrap().unwrap()
            });
            // The reference: x as the prologue leaves it, then both operands rounded to bf16.
            let mut normalized = x.clone();
            if let Some(m) = &maps {
                for (i, (o, xc)) in normalized.chunks_mut(h * w).zip(x.chunks(h * w)).enumerate() {
                    m.apply(i / c_in, i % c_in, c_in, xc, o);
                }
            }
            let (xr, wr) = (round(&normalized), round(&wt));
            let reference = forward::Operands { x: &xr, w: &wr, residual: Some(&residual), bias: Some(&bias), prologue: None };
            let want = forward::forward_on(&g, None, reference);
            let ops = forward::Operands { x: &x, w: &wt, residual: Some(&residual), bias: Some(&bias), prologue: maps.as_ref() };
            let got = forward::forward_bf16(&g, ops);
            // Nothing stored past the output: the kernel on a buffer with sentinels behind it.
            let len = got.len();
            let mut guarded = vec![f32::NAN; len + 64];
            let a = amx_tiles::pack_weights(&g, &wt);
            // SAFETY: AMX is here and takes g; `guarded` has room for the output.
            unsafe { amx_tiles::implicit(&g, &x, maps.as_ref(), &a, Some(&bias), Some(&residual), gemm::SharedOut(guarded.as_mut_ptr())) };
            assert!(guarded[len..].iter().all(|v| v.is_nan()), "{spec:?}: stored past the output");
            assert!(guarded[..len].iter().zip(&got).all(|(p, q)| p.to_bits() == q.to_bits()), "{spec:?}: differs from forward_bf16");
            let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
            let err = got.iter().zip(&want).fold(0f32, |m, (p, q)| m.max((p - q).abs()));
            assert!(err <= 1e-6 * scale * g.k_size() as f32, "{b}x{c_in}x{h}x{w} -> {c_out} {spec:?} norm {norm}: max error {err}");
            let one = single.install(|| forward::forward_bf16(&g, ops));
            assert!(one.iter().zip(&got).all(|(p, q)| p.to_bits() == q.to_bits()), "{spec:?}: thread count changed the result");
        }
    }

    /// The register tiles on every ISA here against the im2col bands over gemm, on `forward`'s
    /// own operands (bias and residual), and bit-identical on one thread and on all.
    #[test]
    fn tiles_match_the_gemm_bands_on_every_isa() {
        use geometry::Geometry;
        let s = ConvSpec::new;
        let up = |u| ConvSpec { upsample: u, ..s(1, 1) };
        let cases = [
            (1, 3, 8, (7, 9), 3, s(1, 1)),    // odd sizes
            (2, 5, 13, (16, 28), 3, s(1, 1)), // channels not a multiple of either tile; batch 2
            (1, 60, 20, (5, 70), 3, s(1, 1)), // two k blocks (540 rows); rows wider than a strip
            (1, 4, 136, (6, 10), 3, s(1, 1)), // two channel groups
            (1, 3, 4, (2, 3), 3, s(1, 1)),    // smaller than the kernel
            (1, 2, 3, (1, 50), 3, s(1, 1)),   // one input row
            (2, 6, 5, (8, 14), 3, up(2)),     // Upsample
            (1, 4, 4, (4, 6), 1, ConvSpec { upsample: 2, ..s(1, 0) }),
            (1, 3, 5, (5, 6), 3, ConvSpec { pad_after: 1, ..s(1, 0) }),
            (1, 5, 9, (16, 28), 3, ConvSpec { pad_after: 1, ..s(2, 0) }), // Downsample
            (2, 60, 13, (9, 11), 3, ConvSpec { pad_after: 1, ..s(2, 0) }), // odd sizes, two k blocks
            (1, 3, 4, (7, 100), 3, s(2, 1)),                              // stride 2 inside padding; rows wider than a strip
            (1, 2, 3, (10, 13), 3, s(3, 1)),                              // stride 3
            (1, 2, 5, (3, 3), 3, s(2, 0)),                                // one output pixel
        ];
        let single = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        for (b, c_in, c_out, (h, w), k, spec) in cases {
            let g = Geometry::new((b, c_in, h, w), (c_out, k, k), spec).unwrap();
            let rand = |n: usize, seed: u32| {
                (0..n).map(|i| ((i as u32 ^ seed).wrapping_mul(2654435761) >> 8) as f32 / (1 << 23) as f32 - 1.0).collect::<Vec<f32>>()
            };
            let (x, wt) = (rand(g.b * g.image(), 1), rand(c_out * g.k_size(), 2));
            let (bias, residual) = (rand(c_out, 3), rand(g.b * c_out * g.plane(), 4));
            let ops = forward::Operands { x: &x, w: &wt, residual: Some(&residual), bias: Some(&bias), prologue: None };
            let want = forward::forward_on(&g, None, ops);
            let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
            for &isa in crate::kernels::simd::vector_isas() {
                let got = forward::forward_on(&g, Some(isa), ops);
                let err = got.iter().zip(&want).fold(0f32, |m, (p, q)| m.max((p - q).abs()));
                assert!(err <= 1e-6 * scale * g.k_size() as f32, "{isa:?} {b}x{c_in}x{h}x{w} -> {c_out} k{k} {spec:?}: max error {err}");
                let one = single.install(|| forward::forward_on(&g, Some(isa), ops));
                assert!(one.iter().zip(&got).all(|(p, q)| p.to_bits() == q.to_bits()), "{isa:?} {spec:?}: thread count changed the result");
            }
        }
    }

    /// The conv of GroupNorm + SiLU applied as it reads, bit for bit the conv of the normalised
    /// tensor: through the public op (the tiles at stride 1 and 2, the bands on an output under
    /// the tiles' size) and on the gemm bands directly (normalised up front), with bias and
    /// residual.
    #[test]
    fn conv_after_group_norm_is_conv_of_group_norm_bit_for_bit() {
        let dev = Device::Cpu;
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let bits = |v: Vec<f32>| v.into_iter().map(f32::to_bits).collect::<Vec<_>>();
        for (b, c_in, c_out, (h, w), groups, spec) in [
            (2, 8, 12, (33, 40), 4, ConvSpec::new(1, 1)),
            (1, 6, 5, (7, 5), 3, ConvSpec::new(2, 0)),
            (1, 4, 6, (65, 101), 2, ConvSpec::new(2, 0)),
        ] {
            let x = (Tensor::randn(0.5f32, 2.0, (b, c_in, h, w), &dev).unwrap() * 3.0).unwrap();
            let wt = Tensor::randn(0f32, 0.3, (c_out, c_in, 3, 3), &dev).unwrap();
            let bias = Tensor::randn(0f32, 1.0, c_out, &dev).unwrap();
            let (gamma, beta) = (Tensor::randn(1f32, 0.2, c_in, &dev).unwrap(), Tensor::randn(0f32, 0.2, c_in, &dev).unwrap());
            let norm = GroupNormParams { groups, gamma: &gamma, beta: &beta, eps: 1e-6, silu: true };
            let normalised = crate::kernels::norm::group_norm(&x, groups, &gamma, &beta, 1e-6, true).unwrap().unwrap();
            let (oh, ow) = spec.out_hw((h, w), (3, 3)).unwrap();
            let skip = Tensor::randn(0f32, 1.0, (b, c_out, oh, ow), &dev).unwrap();
            let want = bits(flat(&conv2d(&normalised, &wt, Some(&bias), Some(&skip), spec).unwrap().unwrap()));
            let got = bits(flat(&conv2d_after_group_norm(&x, &norm, &wt, Some(&bias), Some(&skip), spec).unwrap().unwrap()));
            assert!(got == want, "{spec:?}: differs from conv2d of group_norm");
            let g = geometry::Geometry::new((b, c_in, h, w), (c_out, 3, 3), spec).unwrap();
            let maps = ChannelAffine::of(&x, groups, &gamma, &beta, 1e-6, true).unwrap().unwrap();
            let (wv, bv, sv) = (flat(&wt), flat(&bias), flat(&skip));
            let bands = |x: &[f32], p: Option<&ChannelAffine>| {
                bits(forward::forward_on(&g, None, forward::Operands { x, w: &wv, residual: Some(&sv), bias: Some(&bv), prologue: p }))
            };
            assert!(
                bands(&flat(&x), Some(&maps)) == bands(&flat(&normalised), None),
                "{spec:?}: the bands' up-front normalisation differs"
            );
        }
        let tracked = candle_core::Var::randn(0f32, 1.0, (1, 4, 5, 5), &dev).unwrap();
        let (g1, b0) = (Tensor::ones(4, DType::F32, &dev).unwrap(), Tensor::zeros(4, DType::F32, &dev).unwrap());
        let norm = GroupNormParams { groups: 2, gamma: &g1, beta: &b0, eps: 1e-6, silu: true };
        let w = Tensor::randn(0f32, 1.0, (3, 4, 3, 3), &dev).unwrap();
        assert!(conv2d_after_group_norm(tracked.as_tensor(), &norm, &w, None, None, ConvSpec::new(1, 1)).unwrap().is_none());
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

    /// conv(x, w) as `spec` reads it from candle's basic ops only, tap by tap: the padded,
    /// upsampled input's rows i, i+s, … and columns j, j+s, … (index_select) contracted with
    /// w[:, :, i, j] over the channels. Its backward is candle's (scatter-add, matmul), an
    /// independent reference; candle's own conv2d backward gets strided odd sizes wrong.
    fn conv_by_taps(x: &Tensor, w: &Tensor, spec: ConvSpec) -> Tensor {
        let (b, _, h, wd) = x.dims4().unwrap();
        let (c_out, _, kh, kw) = w.dims4().unwrap();
        let (oh, ow) = spec.out_hw((h, wd), (kh, kw)).unwrap();
        let read = x.upsample_nearest2d(h * spec.upsample, wd * spec.upsample).unwrap();
        let read = read.pad_with_zeros(2, spec.padding, spec.padding + spec.pad_after).unwrap();
        let read = read.pad_with_zeros(3, spec.padding, spec.padding + spec.pad_after).unwrap();
        let picks = |start: usize, n: usize| {
            Tensor::from_vec((0..n).map(|o| (start + o * spec.stride) as u32).collect::<Vec<_>>(), n, x.device()).unwrap()
        };
        let mut y = Tensor::zeros((b, c_out, oh * ow), DType::F32, x.device()).unwrap();
        for i in 0..kh {
            for j in 0..kw {
                let tap = read.index_select(&picks(i, oh), 2).unwrap().index_select(&picks(j, ow), 3).unwrap();
                let tap = tap.reshape((b, (), oh * ow)).unwrap();
                let wij = w.narrow(2, i, 1).unwrap().narrow(3, j, 1).unwrap().squeeze(3).unwrap().squeeze(2).unwrap();
                y = (y + wij.unsqueeze(0).unwrap().broadcast_as((b, c_out, wij.dim(1).unwrap())).unwrap().matmul(&tap).unwrap()).unwrap();
            }
        }
        y.reshape((b, c_out, oh, ow)).unwrap()
    }

    /// Gradients of Σ r·conv(x, w) through `conv2d_with_grad` against `conv_by_taps` on `x`
    /// (b, c_in, h, w) and a k x k kernel; the forward also against candle's conv2d.
    fn check_gradients(b: usize, c_in: usize, c_out: usize, (h, w): (usize, usize), k: usize, spec: ConvSpec) {
        let dev = Device::Cpu;
        let x = candle_core::Var::randn(0f32, 1.0, (b, c_in, h, w), &dev).unwrap();
        let wt = candle_core::Var::randn(0f32, 0.3, (c_out, c_in, k, k), &dev).unwrap();
        let candle_conv = |x: &Tensor, wt: &Tensor| {
            let read = x.upsample_nearest2d(h * spec.upsample, w * spec.upsample).unwrap();
            let read = read.pad_with_zeros(3, 0, spec.pad_after).unwrap().pad_with_zeros(2, 0, spec.pad_after).unwrap();
            read.conv2d(wt, spec.padding, spec.stride, 1, 1).unwrap()
        };
        let max_abs = |t: &Tensor| t.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        let bias = candle_core::Var::randn(0f32, 1.0, c_out, &dev).unwrap();
        let by_taps = conv_by_taps(&x, &wt, spec);
        let candle_y = candle_conv(&x, &wt);
        assert!(max_abs(&(&by_taps - &candle_y).unwrap()) <= 1e-4 * max_abs(&candle_y).max(1.0), "the reference is a convolution");
        let want_y = by_taps.broadcast_add(&bias.reshape((1, c_out, 1, 1)).unwrap()).unwrap();
        let r = Tensor::randn(0f32, 1.0, want_y.dims(), &dev).unwrap();
        let grads = |y: Tensor| {
            let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            [&x, &wt, &bias].map(|v| g.get(v).expect("a gradient").clone())
        };
        let y = conv2d_with_grad(&x, &wt, Some(&bias), spec).unwrap().expect("kernel applies");
        let what = format!("{b}x{c_in}x{h}x{w} -> {c_out} k{k} {spec:?}");
        assert!(max_abs(&(&y - &want_y).unwrap()) <= 1e-4 * max_abs(&want_y).max(1.0), "forward {what}");
        let (got, want) = (grads(y), grads(want_y));
        for ((name, got), want) in ["dx", "dw", "dbias"].into_iter().zip(got).zip(want) {
            assert_eq!(got.dims(), want.dims(), "{name} shape {what}");
            let err = max_abs(&(&got - &want).unwrap());
            assert!(err <= 1e-5 * max_abs(&want).max(1.0) * (c_out * k * k * b) as f32, "{name} {what}: max error {err}");
            assert!(max_abs(&want) > 0.0, "{name} {what}: a zero gradient tests nothing");
        }
    }

    #[test]
    fn gradients_match_a_tap_by_tap_reference_on_edge_shapes() {
        let s = ConvSpec::new;
        check_gradients(1, 3, 8, (7, 9), 3, s(1, 1)); // odd sizes, padding 1
        check_gradients(3, 5, 7, (16, 28), 3, s(1, 1)); // images in parallel; channels not a multiple of 16
        check_gradients(1, 4, 6, (9, 13), 3, s(2, 0)); // stride 2, no padding
        check_gradients(2, 4, 6, (10, 14), 3, s(2, 1)); // stride 2, padding
        check_gradients(2, 17, 9, (5, 11), 1, s(1, 0)); // 1x1 (the image is its own im2col)
        check_gradients(1, 6, 5, (6, 7), 1, s(2, 0)); // 1x1 strided
        check_gradients(1, 3, 4, (2, 3), 3, s(1, 1)); // smaller than the kernel, padded
        check_gradients(1, 2, 3, (40, 60), 3, s(1, 1)); // several bands (their dx rows overlap)
        check_gradients(1, 8, 4, (3, 3), 3, s(1, 0)); // one output pixel
        check_gradients(2, 6, 5, (16, 28), 3, ConvSpec { pad_after: 1, ..s(2, 0) }); // Downsample
        check_gradients(1, 5, 4, (7, 9), 3, ConvSpec { pad_after: 1, ..s(2, 0) });
        check_gradients(2, 6, 5, (8, 14), 3, ConvSpec { upsample: 2, ..s(1, 1) }); // Upsample
        check_gradients(1, 3, 7, (5, 3), 3, ConvSpec { upsample: 2, ..s(1, 1) });
    }

    #[test]
    fn gradients_are_bit_identical_run_to_run() {
        let dev = Device::Cpu;
        for b in [1, 4] {
            let x = candle_core::Var::randn(0f32, 1.0, (b, 8, 24, 40), &dev).unwrap();
            let w = candle_core::Var::randn(0f32, 0.1, (12, 8, 3, 3), &dev).unwrap();
            let run = || {
                let g = conv2d_with_grad(&x, &w, None, ConvSpec::new(1, 1))
                    .unwrap()
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                [flat(g.get(&x).unwrap()), flat(g.get(&w).unwrap())].concat()
            };
            let a = run();
            for _ in 0..3 {
                assert!(a.iter().zip(run()).all(|(p, q)| p.to_bits() == q.to_bits()), "batch {b}");
            }
        }
    }

    #[test]
    fn an_untracked_input_gets_no_gradient_computed() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1, 2, 5, 5), &dev).unwrap();
        let w = candle_core::Var::randn(0f32, 1.0, (3, 2, 3, 3), &dev).unwrap();
        let g = conv2d_with_grad(&x, &w, None, ConvSpec::new(1, 1)).unwrap().unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g.get(&x).is_none() && g.get(&w).is_some());
    }
}
