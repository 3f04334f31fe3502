//! I3D (Inception-v1 inflated to 3-D; Carreira & Zisserman 2017), the FVD feature extractor:
//! the 400 Kinetics-400 logits of a clip (reference metrics.md §4.1), under the key names of the
//! common PyTorch port (piergiaj/pytorch-i3d `InceptionI3d`: `Conv3d_1a_7x7.conv3d.weight`,
//! `Conv3d_1a_7x7.bn.running_mean`, `Mixed_3b.b1b.conv3d.weight`, `logits.conv3d.bias`, …) with
//! TF "SAME" padding as TF-Hub's model has. No weights ship (none are available here);
//! `uniworld eval --i3d FILE` loads a user's `.safetensors` or PyTorch state dict.
//!
//! Input as upstream's protocol feeds it: frames bilinearly resized to 224 x 224 and scaled from
//! [0, 255] to [-1, 1]; the logits are averaged over the remaining time steps.

use crate::weights::Expected;
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;
use image::RgbImage;
use nalgebra::DVector;
use std::collections::HashMap;

/// Batch-norm epsilon of the TF model (and the port).
const BN_EPS: f64 = 1e-3;
pub const FEATURES: usize = 400;
const SIZE: u32 = 224;

/// TF "SAME" padding of one dimension of length `len`: (before, after).
pub fn same_padding(len: usize, kernel: usize, stride: usize) -> (usize, usize) {
    let total = if len.is_multiple_of(stride) { kernel.saturating_sub(stride) } else { kernel.saturating_sub(len % stride) };
    (total / 2, total - total / 2)
}

/// Zero-pads (B, C, T, H, W) for a SAME window of `kernel` / `stride`.
fn pad_same(x: &Tensor, kernel: [usize; 3], stride: [usize; 3]) -> Result<Tensor> {
    let mut x = x.clone();
    for d in 0..3 {
        let (before, after) = same_padding(x.dim(2 + d)?, kernel[d], stride[d]);
        if before + after > 0 {
            x = x.pad_with_zeros(2 + d, before, after)?;
        }
    }
    Ok(x)
}

/// Frames t·stride + offset of (B, C, T, H, W) as a batch of images (B·T', C, H, W).
fn frames(x: &Tensor, offset: usize, stride: usize, count: usize) -> Result<Tensor> {
    let (b, c, _, h, w) = x.dims5()?;
    let idx = Tensor::from_vec((0..count).map(|t| (offset + t * stride) as u32).collect::<Vec<_>>(), count, x.device())?;
    x.index_select(&idx, 2)?.permute((0, 2, 1, 3, 4))?.reshape((b * count, c, h, w))
}

/// (B·T, C, H, W) back to (B, C, T, H, W).
fn unframe(x: &Tensor, b: usize) -> Result<Tensor> {
    let (bt, c, h, w) = x.dims4()?;
    x.reshape((b, bt / b, c, h, w))?.permute((0, 2, 1, 3, 4))?.contiguous()
}

/// A valid 3-D convolution of padded (B, C, T, H, W) with (O, C, kt, kh, kw), as a sum over
/// the kernel's time offsets of 2-D convolutions (candle has no conv3d). Spatial strides equal.
pub fn conv3d_valid(x: &Tensor, w: &Tensor, stride: [usize; 3]) -> Result<Tensor> {
    let (b, _, t, _, _) = x.dims5()?;
    let kt = w.dim(2)?;
    let t_out = (t - kt) / stride[0] + 1;
    let mut sum: Option<Tensor> = None;
    for dt in 0..kt {
        let y = frames(x, dt, stride[0], t_out)?.conv2d(&w.narrow(2, dt, 1)?.squeeze(2)?.contiguous()?, 0, stride[1], 1, 1)?;
        sum = Some(match sum {
            None => y,
            Some(s) => (s + y)?,
        });
    }
    unframe(&sum.expect("kernel has at least one time step"), b)
}

/// Conv3d (+ folded batch norm) (+ ReLU), SAME padding (`Unit3D` of the port).
#[derive(Debug)]
struct Unit3d {
    weight: Tensor,
    /// Per output channel: y = conv · scale + shift (batch norm folded, or the conv bias).
    scale: Option<Tensor>,
    shift: Option<Tensor>,
    kernel: [usize; 3],
    stride: [usize; 3],
    relu: bool,
}

impl Unit3d {
    fn load(vb: VarBuilder, cin: usize, cout: usize, kernel: [usize; 3], stride: [usize; 3]) -> Result<Self> {
        let weight = vb.pp("conv3d").get((cout, cin, kernel[0], kernel[1], kernel[2]), "weight")?;
        let bn = vb.pp("bn");
        let (gamma, beta, mean, var) =
            (bn.get(cout, "weight")?, bn.get(cout, "bias")?, bn.get(cout, "running_mean")?, bn.get(cout, "running_var")?);
        let scale = (gamma / (var + BN_EPS)?.sqrt()?)?;
        let shift = (beta - (mean * &scale)?)?;
        Ok(Self { weight, scale: Some(scale), shift: Some(shift), kernel, stride, relu: true })
    }

    /// The classifier: conv with bias, no batch norm, no activation.
    fn load_logits(vb: VarBuilder, cin: usize, cout: usize) -> Result<Self> {
        let weight = vb.pp("conv3d").get((cout, cin, 1, 1, 1), "weight")?;
        let bias = vb.pp("conv3d").get(cout, "bias")?;
        Ok(Self { weight, scale: None, shift: Some(bias), kernel: [1; 3], stride: [1; 3], relu: false })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = conv3d_valid(&pad_same(x, self.kernel, self.stride)?, &self.weight, self.stride)?;
        let per_channel = |t: &Tensor| t.reshape((1, t.dim(0)?, 1, 1, 1));
        let y = match &self.scale {
            Some(s) => y.broadcast_mul(&per_channel(s)?)?,
            None => y,
        };
        let y = match &self.shift {
            Some(s) => y.broadcast_add(&per_channel(s)?)?,
            None => y,
        };
        if self.relu {
            y.relu()
        } else {
            Ok(y)
        }
    }
}

/// Max pool with SAME zero padding (`MaxPool3dSamePadding`; inputs are ReLU outputs, >= 0).
fn max_pool_same(x: &Tensor, kernel: [usize; 3], stride: [usize; 3]) -> Result<Tensor> {
    let x = pad_same(x, kernel, stride)?;
    let (b, _, t, _, _) = x.dims5()?;
    let spatial = unframe(&frames(&x, 0, 1, t)?.max_pool2d_with_stride((kernel[1], kernel[2]), (stride[1], stride[2]))?, b)?;
    let t_out = (t - kernel[0]) / stride[0] + 1;
    let pooled: Vec<Tensor> = (0..t_out).map(|i| spatial.narrow(2, i * stride[0], kernel[0])?.max_keepdim(2)).collect::<Result<_>>()?;
    Tensor::cat(&pooled, 2)
}

/// Four branches concatenated: 1x1; 1x1 -> 3x3x3; 1x1 -> 3x3x3; 3x3x3 max pool -> 1x1.
#[derive(Debug)]
struct Inception {
    b0: Unit3d,
    b1a: Unit3d,
    b1b: Unit3d,
    b2a: Unit3d,
    b2b: Unit3d,
    b3b: Unit3d,
}

impl Inception {
    fn load(vb: VarBuilder, cin: usize, o: [usize; 6]) -> Result<Self> {
        let unit = |name: &str, i: usize, out: usize, k: usize| Unit3d::load(vb.pp(name), i, out, [k; 3], [1; 3]);
        Ok(Self {
            b0: unit("b0", cin, o[0], 1)?,
            b1a: unit("b1a", cin, o[1], 1)?,
            b1b: unit("b1b", o[1], o[2], 3)?,
            b2a: unit("b2a", cin, o[3], 1)?,
            b2b: unit("b2b", o[3], o[4], 3)?,
            b3b: unit("b3b", cin, o[5], 1)?,
        })
    }

    fn out_channels(o: [usize; 6]) -> usize {
        o[0] + o[2] + o[4] + o[5]
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let b0 = self.b0.forward(x)?;
        let b1 = self.b1b.forward(&self.b1a.forward(x)?)?;
        let b2 = self.b2b.forward(&self.b2a.forward(x)?)?;
        let b3 = self.b3b.forward(&max_pool_same(x, [3; 3], [1; 3])?)?;
        Tensor::cat(&[b0, b1, b2, b3], 1)
    }
}

enum Layer {
    Unit(Unit3d),
    Pool([usize; 3], [usize; 3]),
    Mixed(Box<Inception>),
}

/// `InceptionI3d` up to its logits (400 Kinetics classes).
pub struct I3d {
    layers: Vec<Layer>,
    logits: Unit3d,
    /// Where the weights came from, for the metric's name.
    pub source: String,
}

/// The mixed blocks: name and the six branch widths (b0, b1a, b1b, b2a, b2b, b3b).
const MIXED: [(&str, [usize; 6]); 9] = [
    ("Mixed_3b", [64, 96, 128, 16, 32, 32]),
    ("Mixed_3c", [128, 128, 192, 32, 96, 64]),
    ("Mixed_4b", [192, 96, 208, 16, 48, 64]),
    ("Mixed_4c", [160, 112, 224, 24, 64, 64]),
    ("Mixed_4d", [128, 128, 256, 24, 64, 64]),
    ("Mixed_4e", [112, 144, 288, 32, 64, 64]),
    ("Mixed_4f", [256, 160, 320, 32, 128, 128]),
    ("Mixed_5b", [256, 160, 320, 32, 128, 128]),
    ("Mixed_5c", [384, 192, 384, 48, 128, 128]),
];

impl I3d {
    pub fn load_vb(vb: VarBuilder, source: String) -> Result<Self> {
        let mut layers = vec![
            Layer::Unit(Unit3d::load(vb.pp("Conv3d_1a_7x7"), 3, 64, [7; 3], [2; 3])?),
            Layer::Pool([1, 3, 3], [1, 2, 2]),
            Layer::Unit(Unit3d::load(vb.pp("Conv3d_2b_1x1"), 64, 64, [1; 3], [1; 3])?),
            Layer::Unit(Unit3d::load(vb.pp("Conv3d_2c_3x3"), 64, 192, [3; 3], [1; 3])?),
            Layer::Pool([1, 3, 3], [1, 2, 2]),
        ];
        let mut channels = 192;
        for (name, widths) in MIXED {
            // The stride-2 pools sit before Mixed_4b and Mixed_5b.
            match name {
                "Mixed_4b" => layers.push(Layer::Pool([3; 3], [2; 3])),
                "Mixed_5b" => layers.push(Layer::Pool([2; 3], [2; 3])),
                _ => {}
            }
            layers.push(Layer::Mixed(Box::new(Inception::load(vb.pp(name), channels, widths)?)));
            channels = Inception::out_channels(widths);
        }
        let logits = Unit3d::load_logits(vb.pp("logits"), channels, FEATURES)?;
        Ok(Self { layers, logits, source })
    }

    /// From a `.safetensors` or PyTorch state dict with the port's key names; every missing or
    /// misshapen tensor is named.
    pub fn load(path: &std::path::Path) -> crate::error::Result<Self> {
        let tensors = crate::weights::read_tensors(path)?;
        Self::load_from(tensors, path.display().to_string())
    }

    pub fn load_from(tensors: HashMap<String, Tensor>, source: String) -> crate::error::Result<Self> {
        if let Some(problems) = crate::weights::report(&expected_tensors()?, &tensors, &[]) {
            // Batch-norm step counters are not weights.
            let real: Vec<&str> = problems.lines().skip(1).filter(|l| !l.contains("num_batches_tracked")).collect();
            if !real.is_empty() {
                crate::bail!(
                    "{source}: not an I3D state dict (piergiaj/pytorch-i3d `InceptionI3d` key names): {} problem(s):\n{}",
                    real.len(),
                    real.join("\n")
                );
            }
        }
        let tensors = tensors.into_iter().map(|(k, v)| Ok((k, v.to_dtype(DType::F32)?))).collect::<Result<HashMap<_, _>>>()?;
        Ok(Self::load_vb(VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu), source)?)
    }

    /// Logits (B, 400) of clips (B, 3, T, 224, 224) in [-1, 1], averaged over time.
    pub fn forward(&self, clips: &Tensor) -> Result<Tensor> {
        let mut x = clips.clone();
        for layer in &self.layers {
            x = match layer {
                Layer::Unit(u) => u.forward(&x)?,
                Layer::Pool(k, s) => max_pool_same(&x, *k, *s)?,
                Layer::Mixed(m) => m.forward(&x)?,
            };
        }
        // AvgPool3d([2, 7, 7], stride 1), no padding, then the 1x1x1 classifier.
        let (_, _, t, h, w) = x.dims5()?;
        let (kt, kh, kw) = (2.min(t), 7.min(h), 7.min(w));
        let mut pooled = Vec::new();
        for i in 0..=t - kt {
            pooled.push(x.narrow(2, i, kt)?.narrow(3, 0, kh)?.narrow(4, 0, kw)?.mean_keepdim(2)?.mean_keepdim(3)?.mean_keepdim(4)?);
        }
        let logits = self.logits.forward(&Tensor::cat(&pooled, 2)?)?; // (B, 400, T', 1, 1)
        logits.mean(2)?.squeeze(3)?.squeeze(2)
    }

    /// The 400 features of one clip of RGB frames (any size; resized as the protocol says).
    pub fn features(&self, clip: &[&RgbImage]) -> Result<DVector<f64>> {
        let mut data = Vec::with_capacity(3 * clip.len() * (SIZE * SIZE) as usize);
        let resized: Vec<RgbImage> =
            clip.iter().map(|f| image::imageops::resize(*f, SIZE, SIZE, image::imageops::FilterType::Triangle)).collect();
        for c in 0..3 {
            for f in &resized {
                data.extend(f.pixels().map(|p| p.0[c] as f32 / 127.5 - 1.0));
            }
        }
        let x = Tensor::from_vec(data, (1, 3, clip.len(), SIZE as usize, SIZE as usize), &Device::Cpu)?;
        let v = self.forward(&x)?.squeeze(0)?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        Ok(DVector::from_vec(v))
    }
}

/// Every tensor the port's `InceptionI3d` (400 classes) has, except batch-norm step counters.
pub fn expected_tensors() -> Result<Vec<Expected>> {
    crate::weights::probe(|vb| I3d::load_vb(vb, String::new()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_padding_matches_tf() {
        // TF: out = ceil(len / stride), pad = max((out - 1)·stride + kernel - len, 0), less before.
        for len in 1usize..20 {
            for kernel in 1..8 {
                for stride in 1..4 {
                    let out = len.div_ceil(stride);
                    let total = ((out - 1) * stride + kernel).saturating_sub(len);
                    assert_eq!(
                        same_padding(len, kernel, stride),
                        (total / 2, total - total / 2),
                        "len {len} kernel {kernel} stride {stride}"
                    );
                }
            }
        }
    }

    #[test]
    fn conv3d_by_time_offsets_equals_a_direct_convolution() {
        let dev = Device::Cpu;
        let (b, c, t, h, w, o) = (2, 3, 5, 6, 7, 4);
        let x = Tensor::randn(0f32, 1.0, (b, c, t, h, w), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (o, c, 3, 2, 3), &dev).unwrap();
        let stride = [2, 2, 2];
        let got = conv3d_valid(&x, &k, stride).unwrap();
        let (xv, kv) = (x.flatten_all().unwrap().to_vec1::<f32>().unwrap(), k.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        let (to, ho, wo) = ((t - 3) / 2 + 1, (h - 2) / 2 + 1, (w - 3) / 2 + 1);
        assert_eq!(got.dims(), &[b, o, to, ho, wo]);
        let gv = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for bi in 0..b {
            for oi in 0..o {
                for (ti, yi, xi) in (0..to).flat_map(|ti| (0..ho).flat_map(move |yi| (0..wo).map(move |xi| (ti, yi, xi)))) {
                    let mut s = 0f32;
                    for ci in 0..c {
                        for (dt, dy, dx) in (0..3).flat_map(|dt| (0..2).flat_map(move |dy| (0..3).map(move |dx| (dt, dy, dx)))) {
                            let xin = xv[(((bi * c + ci) * t + ti * 2 + dt) * h + yi * 2 + dy) * w + xi * 2 + dx];
                            s += xin * kv[(((oi * c + ci) * 3 + dt) * 2 + dy) * 3 + dx];
                        }
                    }
                    let g = gv[(((bi * o + oi) * to + ti) * ho + yi) * wo + xi];
                    assert!((g - s).abs() < 1e-4, "({bi},{oi},{ti},{yi},{xi}): {g} vs {s}");
                }
            }
        }
    }

    #[test]
    fn the_network_has_the_ports_keys_and_gives_400_features_for_a_10_frame_clip() {
        let expected = expected_tensors().unwrap();
        let keys: std::collections::HashSet<&str> = expected.iter().map(|e| e.key.as_str()).collect();
        for k in [
            "Conv3d_1a_7x7.conv3d.weight",
            "Conv3d_1a_7x7.bn.running_var",
            "Mixed_3b.b1b.conv3d.weight",
            "Mixed_5c.b3b.bn.bias",
            "logits.conv3d.bias",
        ] {
            assert!(keys.contains(k), "missing {k}");
        }
        let first = expected.iter().find(|e| e.key == "Conv3d_1a_7x7.conv3d.weight").unwrap();
        assert_eq!(first.shape, vec![64, 3, 7, 7, 7]);
        assert_eq!(expected.iter().find(|e| e.key == "logits.conv3d.weight").unwrap().shape, vec![400, 1024, 1, 1, 1]);
        // Random weights (the real ones are not available): shapes flow through, finite output,
        // and a different clip gives different features.
        let mut t = crate::weights::random_tensors(&expected, 3).unwrap();
        // Variances must be positive for the folded batch norm.
        for (k, v) in t.iter_mut() {
            if k.ends_with("running_var") {
                *v = v.abs().unwrap();
            }
        }
        t.insert("Conv3d_1a_7x7.bn.num_batches_tracked".into(), Tensor::new(0i64, &Device::Cpu).unwrap());
        let net = I3d::load_from(t.clone(), "random".into()).unwrap();
        let frame = |v: u8| RgbImage::from_fn(224, 128, |x, y| image::Rgb([v, (x % 256) as u8, (y * 2 % 256) as u8]));
        let (a, b) = (frame(10), frame(200));
        let clip_a: Vec<&RgbImage> = vec![&a; 10];
        let clip_b: Vec<&RgbImage> = (0..10).map(|i| if i % 2 == 0 { &a } else { &b }).collect();
        let (fa, fb) = (net.features(&clip_a).unwrap(), net.features(&clip_b).unwrap());
        assert_eq!(fa.len(), FEATURES);
        assert!(fa.iter().all(|v| v.is_finite()));
        assert!((&fa - &fb).norm() > 1e-6 * fa.norm());
        // A missing tensor is named.
        t.remove("Mixed_4c.b2b.conv3d.weight");
        let err = I3d::load_from(t, "x.pt".into()).err().unwrap().to_string();
        assert!(err.contains("Mixed_4c.b2b.conv3d.weight") && err.contains("x.pt"), "{err}");
    }
}
