//! A trained decoder for the patch-sign-projection codes (`patch_codes`): the placeholder
//! tokenizer's encoder is a frozen random-projection quantiser (as BEST-RQ's), and this small
//! convolutional net plays the part of MagVIT-v2's conditional dynamic decoder (spec §7.4): it
//! maps a predicted code grid, conditioned on a context frame and that frame's own codes, to the
//! frame at the dynamic size. It predicts a residual over the context frame, so an untrained net
//! (zero output layer) is "copy the context".
//!
//! Layout, 128x224 frames and a 4x7 code grid. Everything learnt runs at half size or below:
//! the context frame goes down by three space-to-depth steps, each followed by a 3x3 conv, to
//! 16x28; each code cell's bits (the target's, the context's, and a changed flag) go through a
//! linear map and are repeated over the cell's 4x4 positions; a conv and two dilated residual
//! convs mix them across the frame; two upsampling stages with skips bring it back to 64x112,
//! where a head predicts, per full-size pixel (depth-to-space), how much of two fixed blurs of
//! the context to mix in and a colour residual:
//! `out = ctx + a1·(blur1(ctx) − ctx) + a2·(blur2(ctx) − ctx) + r`.
//!
//! The 3x3 convs are written as one matmul over the nine shifted views of the padded input
//! (weights (c_out, 9·c_in), column (3·dy + dx)·c_in + c_in_index): candle's CPU conv backward
//! goes through a direct `conv_transpose2d`, ~5x slower per FLOP than its gemm here.

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// The tokenizer this decoder belongs to, as recordings and cards name it.
pub const NAME: &str = "patch-sign-projection + trained conditional decoder (placeholder encoder, not MagVIT-v2)";

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PatchDecoderConfig {
    /// Bits per code (log2 of the dynamic codebook).
    pub bits: usize,
    /// Code grid (rows, cols).
    pub grid: (usize, usize),
    /// Frame size (height, width); each side must be the grid times 32.
    pub size: (usize, usize),
    /// Channels at 1/2, 1/4 and 1/8 of the frame size.
    pub widths: [usize; 3],
    /// Standard deviations (pixels) of the two fixed blurs the head mixes in.
    pub blur_sigmas: [f64; 2],
}

impl PatchDecoderConfig {
    /// For a model's dynamic branch: `codebook` codes on a `grid` of 32x32-pixel cells.
    pub fn for_codes(codebook: u32, grid: (usize, usize)) -> Self {
        Self {
            bits: codebook.trailing_zeros() as usize,
            grid,
            size: (grid.0 * 32, grid.1 * 32),
            widths: [16, 32, 64],
            blur_sigmas: [1.5, 4.0],
        }
    }

    /// Input channels per code cell: target bits, context bits, changed flag.
    fn code_channels(&self) -> usize {
        2 * self.bits + 1
    }
}

/// Head outputs per full-size pixel: two blur coefficients and an RGB residual.
const HEAD_OUTPUTS: usize = 5;

/// A 3x3 convolution (stride 1, "same" padding, dilation `dilation`; weight (c_out, c_in, 3, 3)
/// as candle's) as nine matmuls over shifted views of the flattened, padded input: with each
/// row padded by d zeros on the right and d rows above and below, tap (dy, dx) of output pixel
/// q = i·(W+d) + j reads flat index q + dy·d·(W+d) + dx·d, so every view is a plain offset.
#[derive(Debug)]
struct Conv3x3 {
    weight: Tensor,
    bias: Tensor,
    dilation: usize,
}

impl Conv3x3 {
    fn load(cin: usize, cout: usize, dilation: usize, vb: VarBuilder) -> Result<Self> {
        Self::load_init(cin, cout, dilation, candle_nn::init::DEFAULT_KAIMING_NORMAL, vb)
    }

    fn load_init(cin: usize, cout: usize, dilation: usize, init: Init, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints((cout, cin, 3, 3), "weight", init)?,
            bias: vb.get_with_hints(cout, "bias", Init::Const(0.0))?,
            dilation,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let (d, cout) = (self.dilation, self.bias.dim(0)?);
        let wp = w + d;
        // Flat padded input: d rows of zeros (plus d) before and after, rows padded to W + d.
        let flat = x.pad_with_zeros(3, 0, d)?.reshape((b, c, h * wp))?.pad_with_zeros(2, d * wp + d, d * wp + d)?;
        let n = h * wp;
        let mut y: Option<Tensor> = None;
        for dy in 0..3 {
            for dx in 0..3 {
                let tap = self.weight.narrow(2, dy, 1)?.narrow(3, dx, 1)?.reshape((cout, c))?;
                let view = flat.narrow(2, dy * d * wp + dx * d, n)?;
                let part = tap.broadcast_matmul(&view)?;
                y = Some(match y {
                    None => part,
                    Some(acc) => (acc + part)?,
                });
            }
        }
        let y = y.expect("nine taps").broadcast_add(&self.bias.reshape((1, cout, 1))?)?;
        y.reshape((b, cout, h, wp))?.narrow(3, 0, w)
    }
}

/// (B, C, H, W) -> (B, 4C, H/2, W/2): each 2x2 block's pixels become channels.
fn space_to_depth(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h / 2, 2, w / 2, 2))?.permute((0, 1, 3, 5, 2, 4))?.reshape((b, 4 * c, h / 2, w / 2))
}

/// (B, 4C, H, W) -> (B, C, 2H, 2W), the inverse of `space_to_depth`.
fn depth_to_space(x: &Tensor) -> Result<Tensor> {
    let (b, c4, h, w) = x.dims4()?;
    let c = c4 / 4;
    x.reshape((b, c, 2, 2, h, w))?.permute((0, 1, 4, 2, 5, 3))?.reshape((b, c, 2 * h, 2 * w))
}

/// The (n, n) matrix of a Gaussian blur along one axis, rows renormalised at the edges (so the
/// border does not darken).
fn blur_matrix(n: usize, sigma: f64) -> Result<Tensor> {
    let r = (3.0 * sigma).ceil() as isize;
    let mut m = vec![0f32; n * n];
    for i in 0..n as isize {
        let lo = (i - r).max(0);
        let hi = (i + r).min(n as isize - 1);
        let taps: Vec<f64> = (lo..=hi).map(|j| (-((j - i) as f64).powi(2) / (2.0 * sigma * sigma)).exp()).collect();
        let sum: f64 = taps.iter().sum();
        for (j, t) in (lo..=hi).zip(taps) {
            m[i as usize * n + j as usize] = (t / sum) as f32;
        }
    }
    Tensor::from_vec(m, (n, n), &Device::Cpu)
}

/// A separable blur of (B, C, H, W) frames: `rows` (H, H) on the left, `cols` (W, W) (transposed) on the right.
fn blur(x: &Tensor, (rows, cols): &(Tensor, Tensor)) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let x = x.reshape((b * c * h, w))?.matmul(&cols.t()?)?.reshape((b * c, h, w))?;
    rows.broadcast_matmul(&x)?.reshape((b, c, h, w))
}

#[derive(Debug)]
pub struct PatchDecoder {
    pub config: PatchDecoderConfig,
    down: [Conv3x3; 3],
    codes: candle_nn::Linear,
    mix: [Conv3x3; 3],
    up: [Conv3x3; 2],
    head: Conv3x3,
    /// (rows, cols) blur matrices of each `blur_sigmas` entry.
    blurs: [(Tensor, Tensor); 2],
}

impl PatchDecoder {
    pub fn load(config: &PatchDecoderConfig, vb: VarBuilder) -> Result<Self> {
        let c = config;
        if c.size != (c.grid.0 * 32, c.grid.1 * 32) {
            candle_core::bail!("patch decoder: frame size {:?} is not the grid {:?} times 32", c.size, c.grid);
        }
        let [w1, w2, w3] = c.widths;
        let down = [
            Conv3x3::load(4 * 3, w1, 1, vb.pp("down.0"))?,
            Conv3x3::load(4 * w1, w2, 1, vb.pp("down.1"))?,
            Conv3x3::load(4 * w2, w3, 1, vb.pp("down.2"))?,
        ];
        let codes = candle_nn::linear(c.code_channels(), w3, vb.pp("codes"))?;
        let mix = [
            Conv3x3::load(2 * w3, w3, 1, vb.pp("mix.0"))?,
            Conv3x3::load(w3, w3, 2, vb.pp("mix.1"))?,
            Conv3x3::load(w3, w3, 4, vb.pp("mix.2"))?,
        ];
        let up = [Conv3x3::load(w3 + w2, w2, 1, vb.pp("up.0"))?, Conv3x3::load(w2 + w1, w1, 1, vb.pp("up.1"))?];
        // The head starts at zero: an untrained decoder returns the context frame.
        let head = Conv3x3::load_init(w1, 4 * HEAD_OUTPUTS, 1, Init::Const(0.0), vb.pp("head"))?;
        let blur_pair = |sigma: f64| -> Result<(Tensor, Tensor)> { Ok((blur_matrix(c.size.0, sigma)?, blur_matrix(c.size.1, sigma)?)) };
        let blurs = [blur_pair(c.blur_sigmas[0])?, blur_pair(c.blur_sigmas[1])?];
        Ok(Self { config: c.clone(), down, codes, mix, up, head, blurs })
    }

    /// The per-cell input planes (B, rows, cols, 2·bits+1) of target codes over context codes:
    /// each bit as ±1 (most significant first, as `PatchCodes` packs them) and 1 where the code
    /// differs from the context's.
    pub fn code_planes(&self, target: &[Vec<u32>], context: &[Vec<u32>], device: &Device) -> Result<Tensor> {
        let c = &self.config;
        let cells = c.grid.0 * c.grid.1;
        let mut data = Vec::with_capacity(target.len() * c.code_channels() * cells);
        for (t, x) in target.iter().zip(context) {
            if t.len() != cells || x.len() != cells {
                candle_core::bail!(
                    "patch decoder: {} target / {} context codes, expected {cells} ({}x{} grid)",
                    t.len(),
                    x.len(),
                    c.grid.0,
                    c.grid.1
                );
            }
            for (&a, &b) in t.iter().zip(x) {
                for codes in [a, b] {
                    data.extend((0..c.bits).map(|i| if (codes >> (c.bits - 1 - i)) & 1 == 1 { 1f32 } else { -1.0 }));
                }
                data.push((a != b) as u8 as f32);
            }
        }
        Tensor::from_vec(data, (target.len(), c.grid.0, c.grid.1, c.code_channels()), device)
    }

    /// The decoded frames (B, 3, H, W) in [-1, 1] (unclamped) from context frames (B, 3, H, W)
    /// in [-1, 1] and `code_planes`.
    pub fn forward(&self, context: &Tensor, planes: &Tensor) -> Result<Tensor> {
        let relu = |x: Tensor| x.relu();
        let d1 = relu(self.down[0].forward(&space_to_depth(context)?)?)?;
        let d2 = relu(self.down[1].forward(&space_to_depth(&d1)?)?)?;
        let d3 = relu(self.down[2].forward(&space_to_depth(&d2)?)?)?;
        let (_, _, h3, w3) = d3.dims4()?;
        let codes = relu(self.codes.forward(planes)?)?.permute((0, 3, 1, 2))?.upsample_nearest2d(h3, w3)?;
        let mut m = relu(self.mix[0].forward(&Tensor::cat(&[&d3, &codes], 1)?)?)?;
        for layer in &self.mix[1..] {
            m = (&m + relu(layer.forward(&m)?)?)?;
        }
        let up = |x: &Tensor, skip: &Tensor, layer: &Conv3x3| -> Result<Tensor> {
            let (_, _, h, w) = skip.dims4()?;
            relu(layer.forward(&Tensor::cat(&[&x.upsample_nearest2d(h, w)?, skip], 1)?)?)
        };
        let u2 = up(&m, &d2, &self.up[0])?;
        let u1 = up(&u2, &d1, &self.up[1])?;
        let head = depth_to_space(&self.head.forward(&u1)?)?;
        let coef = |i: usize| head.narrow(1, i, 1);
        let residual = head.narrow(1, 2, 3)?;
        let (b1, b2) = ((blur(context, &self.blurs[0])? - context)?, (blur(context, &self.blurs[1])? - context)?);
        ((context + b1.broadcast_mul(&coef(0)?)?)? + b2.broadcast_mul(&coef(1)?)?)? + residual
    }
}

impl PatchDecoder {
    /// A trained decoder from `path` for codes of `dynamic_size` on `grid`, refusing a file
    /// whose tensors do not fit (every bad key named).
    pub fn from_file(path: &std::path::Path, dynamic_size: u32, grid: (usize, usize)) -> crate::error::Result<Self> {
        let cfg = PatchDecoderConfig::for_codes(dynamic_size, grid);
        let tensors = crate::weights::read_tensors(path)?;
        let bad = crate::weights::non_finite(&tensors)?;
        if !bad.is_empty() {
            crate::bail!("{}: {} tensor(s) hold NaN or infinite values: {}", path.display(), bad.len(), bad.join(", "));
        }
        let expected = crate::weights::probe(|vb| PatchDecoder::load(&cfg, vb))?;
        if let Some(report) = crate::weights::report(&expected, &tensors, &[]) {
            crate::bail!("{}: not a patch decoder for {dynamic_size} codes on a {grid:?} grid:\n{report}", path.display());
        }
        Ok(PatchDecoder::load(&cfg, VarBuilder::from_tensors(tensors, candle_core::DType::F32, &Device::Cpu))?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn the_shifted_view_conv_equals_candles_conv2d_and_the_reshapes_invert() {
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let x = Tensor::rand(-1f32, 1f32, (2, 5, 12, 18), &Device::Cpu).unwrap();
        for d in [1, 2, 4] {
            let c = Conv3x3::load(5, 7, d, vb.pp(format!("c{d}"))).unwrap();
            let bias = Tensor::rand(-1f32, 1f32, 7, &Device::Cpu).unwrap();
            let c = Conv3x3 { bias: bias.clone(), ..c };
            let want = x.conv2d(&c.weight, d, 1, d, 1).unwrap().broadcast_add(&bias.reshape((1, 7, 1, 1)).unwrap()).unwrap();
            let err = (c.forward(&x).unwrap() - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(err < 1e-5, "dilation {d}: max error {err}");
        }
        let s = space_to_depth(&x.narrow(3, 0, 16).unwrap()).unwrap();
        assert_eq!(s.dims(), &[2, 20, 6, 8]);
        assert_eq!(
            depth_to_space(&s).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            x.narrow(3, 0, 16).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        // A blur keeps a flat frame flat, edges included, and smooths a spike.
        let m = blur_matrix(9, 1.5).unwrap();
        let flat = blur(&Tensor::ones((1, 1, 9, 9), DType::F32, &Device::Cpu).unwrap(), &(m.clone(), m.clone())).unwrap();
        assert!(flat.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|v| (v - 1.0).abs() < 1e-5));
        let mut spike = vec![0f32; 81];
        spike[40] = 1.0;
        let b = blur(&Tensor::from_vec(spike, (1, 1, 9, 9), &Device::Cpu).unwrap(), &(m.clone(), m))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(b[40] < 0.2 && b[41] > 0.0 && b.iter().all(|&v| v <= b[40]) && (b[39] - b[41]).abs() < 1e-6, "{b:?}");
    }

    #[test]
    fn an_untrained_decoder_returns_the_context_and_the_codes_reach_the_output() {
        let cfg = PatchDecoderConfig::for_codes(8192, (4, 7));
        assert_eq!(cfg.size, (128, 224));
        let varmap = candle_nn::VarMap::new();
        let dec = PatchDecoder::load(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu)).unwrap();
        let ctx = Tensor::rand(-1f32, 1f32, (2, 3, 128, 224), &Device::Cpu).unwrap();
        let codes: Vec<Vec<u32>> = (0..2).map(|i| (0..28).map(|c| (c * 977 + i * 31) % 8192).collect()).collect();
        let same = dec.code_planes(&codes, &codes, &Device::Cpu).unwrap();
        assert_eq!(same.dims(), &[2, 4, 7, 27]);
        let out = dec.forward(&ctx, &same).unwrap();
        assert_eq!((out - &ctx).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
        // With a non-zero output layer a changed code moves the output.
        let data = varmap.data().lock().unwrap();
        let w = &data["head.weight"];
        w.set(&Tensor::ones_like(w.as_tensor()).unwrap()).unwrap();
        drop(data);
        let mut other = codes.clone();
        other[0][5] ^= 0b1011;
        let diff = dec.forward(&ctx, &dec.code_planes(&other, &codes, &Device::Cpu).unwrap()).unwrap() - dec.forward(&ctx, &same).unwrap();
        let per_sample = diff.unwrap().abs().unwrap().flatten_from(1).unwrap().max(1).unwrap().to_vec1::<f32>().unwrap();
        assert!(per_sample[0] > 0.0 && per_sample[1] == 0.0, "only the sample whose code changed moves: {per_sample:?}");
        assert!(dec.code_planes(&[vec![0; 27]], &[vec![0; 28]], &Device::Cpu).is_err());
    }
}
