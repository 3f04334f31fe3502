//! Video metrics (metrics reference §4): PSNR and SSIM as piqa computes them on [0, 1] images,
//! and a Fréchet distance between feature Gaussians. The shipped feature extractor is not I3D
//! (whose weights are not available here), so its distance is named `FD-uniworld-rand3d`,
//! never FVD; clips are built as upstream builds them for FVD.

use image::RgbImage;
use nalgebra::{DMatrix, DVector, SymmetricEigen};

fn unit(img: &RgbImage) -> Vec<f64> {
    img.as_raw().iter().map(|&v| v as f64 / 255.0).collect()
}

/// piqa PSNR: 10·log10(1 / (MSE + 1e-8)), values in [0, 1].
pub fn psnr(a: &RgbImage, b: &RgbImage) -> f64 {
    let (x, y) = (unit(a), unit(b));
    let mse = x.iter().zip(&y).map(|(p, q)| (p - q).powi(2)).sum::<f64>() / x.len().max(1) as f64;
    10.0 * (1.0 / (mse + 1e-8)).log10()
}

/// Normalised 1-D Gaussian kernel (piqa `gaussian_kernel`).
fn gaussian(size: usize, sigma: f64) -> Vec<f64> {
    let c = (size as f64 - 1.0) / 2.0;
    let k: Vec<f64> = (0..size).map(|i| (-((i as f64 - c).powi(2)) / (2.0 * sigma * sigma)).exp()).collect();
    let s: f64 = k.iter().sum();
    k.into_iter().map(|v| v / s).collect()
}

/// Separable 'valid' filtering of one channel (w x h) with `k`.
fn filter_valid(x: &[f64], w: usize, h: usize, k: &[f64]) -> (Vec<f64>, usize, usize) {
    let n = k.len();
    let (wo, ho) = (w + 1 - n, h + 1 - n);
    let mut rows = vec![0.0; wo * h];
    for y in 0..h {
        for xo in 0..wo {
            rows[y * wo + xo] = (0..n).map(|i| k[i] * x[y * w + xo + i]).sum();
        }
    }
    let mut out = vec![0.0; wo * ho];
    for yo in 0..ho {
        for xo in 0..wo {
            out[yo * wo + xo] = (0..n).map(|i| k[i] * rows[(yo + i) * wo + xo]).sum();
        }
    }
    (out, wo, ho)
}

/// piqa SSIM: Gaussian window 11, σ 1.5, K1 0.01, K2 0.03, value range 1, 'valid' filtering,
/// averaged over the SSIM map and the channels.
pub fn ssim(a: &RgbImage, b: &RgbImage) -> f64 {
    let (w, h) = (a.width() as usize, a.height() as usize);
    let k = gaussian(11, 1.5);
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let (x, y) = (unit(a), unit(b));
    let mut total = 0.0;
    for ch in 0..3 {
        let xc: Vec<f64> = x.iter().skip(ch).step_by(3).copied().collect();
        let yc: Vec<f64> = y.iter().skip(ch).step_by(3).copied().collect();
        let f = |v: &[f64]| filter_valid(v, w, h, &k).0;
        let (mx, my) = (f(&xc), f(&yc));
        let sxx = f(&xc.iter().map(|v| v * v).collect::<Vec<_>>());
        let syy = f(&yc.iter().map(|v| v * v).collect::<Vec<_>>());
        let sxy = f(&xc.iter().zip(&yc).map(|(p, q)| p * q).collect::<Vec<_>>());
        let n = mx.len();
        let mut acc = 0.0;
        for i in 0..n {
            let (vx, vy, cxy) = (sxx[i] - mx[i] * mx[i], syy[i] - my[i] * my[i], sxy[i] - mx[i] * my[i]);
            acc += (2.0 * mx[i] * my[i] + c1) * (2.0 * cxy + c2) / ((mx[i] * mx[i] + my[i] * my[i] + c1) * (vx + vy + c2));
        }
        total += acc / n as f64;
    }
    total / 3.0
}

/// Upstream's FVD clips of 10 frames: real = [gt1, gt1..gt8, gt8], generated = [gt1, p1..p8, gt8].
pub fn fvd_clips<'a>(gt: &'a [RgbImage], pred: &'a [RgbImage]) -> (Vec<&'a RgbImage>, Vec<&'a RgbImage>) {
    let (first, last) = (&gt[0], &gt[gt.len() - 1]);
    let real = std::iter::once(first).chain(gt.iter()).chain(std::iter::once(last)).collect();
    let generated = std::iter::once(first).chain(pred.iter()).chain(std::iter::once(last)).collect();
    (real, generated)
}

/// The shipped extractor `uniworld-rand3d-v1`: a fixed random spatio-temporal projection.
/// Each clip is pooled to 8x14 cells per frame (RGB means), cells are differenced over time
/// (motion) and kept as is (appearance), and 64 fixed random projections (seed 0x5eed) of that
/// vector, passed through tanh, are the features. Deterministic, weight-free, not I3D.
pub struct Rand3d {
    projection: DMatrix<f64>,
}

pub const RAND3D_NAME: &str = "FD-uniworld-rand3d-v1 (Fréchet distance on a fixed random 3-D projection; not FVD, I3D weights unavailable)";
const CELLS: (usize, usize) = (8, 14);
const FEATURES: usize = 64;

impl Rand3d {
    pub fn new(frames: usize) -> Self {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let dim = CELLS.0 * CELLS.1 * 3 * (2 * frames - 1);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed);
        let n = Normal::new(0.0, 1.0 / (dim as f64).sqrt()).expect("valid normal");
        Self { projection: DMatrix::from_fn(FEATURES, dim, |_, _| n.sample(&mut rng)) }
    }

    fn pooled(img: &RgbImage) -> Vec<f64> {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let (ch, cw) = (h / CELLS.0, w / CELLS.1);
        let mut out = vec![0.0; CELLS.0 * CELLS.1 * 3];
        for (i, o) in out.iter_mut().enumerate() {
            let (cell, c) = (i / 3, i % 3);
            let (r, q) = (cell / CELLS.1, cell % CELLS.1);
            let mut s = 0.0;
            for y in r * ch..(r + 1) * ch {
                for x in q * cw..(q + 1) * cw {
                    s += img.get_pixel(x as u32, y as u32).0[c] as f64 / 255.0;
                }
            }
            *o = s / (ch * cw) as f64;
        }
        out
    }

    pub fn features(&self, clip: &[&RgbImage]) -> DVector<f64> {
        let pooled: Vec<Vec<f64>> = clip.iter().map(|f| Self::pooled(f)).collect();
        let mut v: Vec<f64> = pooled.concat();
        for w in pooled.windows(2) {
            v.extend(w[1].iter().zip(&w[0]).map(|(b, a)| 4.0 * (b - a)));
        }
        (&self.projection * DVector::from_vec(v)).map(|x| x.tanh())
    }
}

/// Fréchet distance between Gaussians fitted to two feature sets (biased covariance, 1e-6 ridge,
/// as upstream): ‖μa − μb‖² + tr(Σa + Σb − 2 (Σa^{1/2} Σb Σa^{1/2})^{1/2}).
pub fn frechet_distance(a: &[DVector<f64>], b: &[DVector<f64>]) -> f64 {
    let stats = |x: &[DVector<f64>]| {
        let n = x.len() as f64;
        let d = x[0].len();
        let mu = x.iter().fold(DVector::zeros(d), |acc, v| acc + v) / n;
        let cov = x.iter().fold(DMatrix::zeros(d, d), |acc, v| acc + v * v.transpose()) / n - &mu * mu.transpose();
        (mu, cov + DMatrix::identity(d, d) * 1e-6)
    };
    let (ma, sa) = stats(a);
    let (mb, sb) = stats(b);
    let sqrt_psd = |m: DMatrix<f64>| {
        let e = SymmetricEigen::new(m);
        let d = e.eigenvalues.map(|l| l.max(0.0).sqrt());
        &e.eigenvectors * DMatrix::from_diagonal(&d) * e.eigenvectors.transpose()
    };
    let ra = sqrt_psd(sa.clone());
    let inner = &ra * &sb * &ra;
    let tr_sqrt: f64 = SymmetricEigen::new((&inner + inner.transpose()) / 2.0).eigenvalues.iter().map(|l| l.max(0.0).sqrt()).sum();
    (ma - mb).norm_squared() + sa.trace() + sb.trace() - 2.0 * tr_sqrt
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frechet_distance_properties() {
        let v = |x: &[f64]| DVector::from_column_slice(x);
        let a = vec![v(&[0.0, 0.0]), v(&[1.0, 0.0]), v(&[0.0, 1.0]), v(&[1.0, 1.0])];
        assert!(frechet_distance(&a, &a).abs() < 1e-9, "FD(X, X) = 0");
        // Shifted by (3, 4): same covariance, distance = |shift|² = 25.
        let b: Vec<_> = a.iter().map(|x| x + v(&[3.0, 4.0])).collect();
        assert!((frechet_distance(&a, &b) - 25.0).abs() < 1e-6);
        // Scaled by 2: 1-D per axis, var 0.25 vs 1: (0.5 - 1)^2 per axis + mean shift 0.5^2 each.
        let c: Vec<_> = a.iter().map(|x| x * 2.0).collect();
        let want = 2.0 * 0.25 + 2.0 * (0.5f64 - 1.0).powi(2);
        assert!((frechet_distance(&a, &c) - want).abs() < 1e-5, "{}", frechet_distance(&a, &c));
    }

    #[test]
    fn psnr_and_ssim_of_identical_and_different_images() {
        let a = RgbImage::from_fn(32, 24, |x, y| image::Rgb([(x * 8) as u8, (y * 10) as u8, 128]));
        assert!((psnr(&a, &a) - 80.0).abs() < 1e-9, "identical: 10·log10(1e8)");
        assert!((ssim(&a, &a) - 1.0).abs() < 1e-12);
        let b = RgbImage::from_fn(32, 24, |x, y| image::Rgb([(x * 8) as u8 / 2, 255 - (y * 10) as u8, 0]));
        assert!(psnr(&a, &b) < 15.0 && ssim(&a, &b) < 0.5);
        // Uniform error of 0.1: MSE 0.01 -> 20 dB.
        let c = RgbImage::from_fn(32, 24, |_, _| image::Rgb([100, 100, 100]));
        let d = RgbImage::from_fn(32, 24, |_, _| image::Rgb([100 + 26, 100 + 26, 100 + 26]));
        assert!((psnr(&c, &d) - 10.0 * (1.0 / ((26.0f64 / 255.0).powi(2) + 1e-8)).log10()).abs() < 1e-9);
    }
}
