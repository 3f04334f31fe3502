//! Pixel conversions around the tokenizer: `image` buffers <-> [-1, 1] tensors (upstream
//! ToTensor + Normalize(0.5, 0.5)), and PyTorch's bilinear resize (align_corners=False, no
//! antialiasing) used by `detokenize`.

use candle_core::{DType, Device, Result, Tensor};
use image::RgbImage;

/// Interpolation matrix (out, in) of 1-D bilinear resampling with align_corners = False.
fn bilinear_matrix(n_in: usize, n_out: usize) -> Vec<f32> {
    let scale = n_in as f64 / n_out as f64;
    let mut m = vec![0f32; n_out * n_in];
    for o in 0..n_out {
        let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let l = (src - i0 as f64) as f32;
        m[o * n_in + i0] += 1.0 - l;
        m[o * n_in + i1] += l;
    }
    m
}

/// Resizes (N, C, H, W) to `(h, w)`; a no-op unless both sides differ, as upstream.
pub fn bilinear(x: &Tensor, (h, w): (usize, usize)) -> Result<Tensor> {
    let (n, c, hi, wi) = x.dims4()?;
    if hi == h || wi == w {
        return Ok(x.clone());
    }
    let dev = x.device();
    let ry = Tensor::from_vec(bilinear_matrix(hi, h), (h, hi), dev)?.to_dtype(x.dtype())?;
    let rx = Tensor::from_vec(bilinear_matrix(wi, w), (w, wi), dev)?.to_dtype(x.dtype())?;
    let flat = x.reshape((n * c, hi, wi))?;
    let rows = ry.broadcast_left(n * c)?.matmul(&flat)?; // (nc, h, wi)
    rows.matmul(&rx.t()?.broadcast_left(n * c)?)?.reshape((n, c, h, w))
}

/// RGB images of one size -> (N, 3, H, W) in [-1, 1]. Resizes with bicubic filtering to
/// `(h, w)` where a frame has another size, as upstream's preprocessing does.
pub fn images_to_tensor(images: &[&RgbImage], (h, w): (usize, usize), device: &Device) -> Result<Tensor> {
    let mut data = Vec::with_capacity(images.len() * 3 * h * w);
    for img in images {
        let resized;
        let img = if img.dimensions() != (w as u32, h as u32) {
            resized = image::imageops::resize(*img, w as u32, h as u32, image::imageops::FilterType::CatmullRom);
            &resized
        } else {
            *img
        };
        for ch in 0..3 {
            data.extend(img.pixels().map(|p| p.0[ch] as f32 / 127.5 - 1.0));
        }
    }
    Tensor::from_vec(data, (images.len(), 3, h, w), device)
}

/// (N, 3, H, W) in [-1, 1] -> RGB images via (x + 1) / 2 clamped to [0, 1].
pub fn tensor_to_images(x: &Tensor) -> Result<Vec<RgbImage>> {
    let (n, c, h, w) = x.dims4()?;
    if c != 3 {
        candle_core::bail!("expected 3 channels, got {c}");
    }
    let v = x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let plane = h * w;
    Ok((0..n)
        .map(|f| {
            let base = f * 3 * plane;
            RgbImage::from_fn(w as u32, h as u32, |x, y| {
                let i = y as usize * w + x as usize;
                let px = |ch: usize| (((v[base + ch * plane + i] + 1.0) / 2.0).clamp(0.0, 1.0) * 255.0).round() as u8;
                image::Rgb([px(0), px(1), px(2)])
            })
        })
        .collect())
}
