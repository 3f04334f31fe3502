//! A stand-in frame tokenizer for running without a trained MagVIT-v2: each latent-grid cell
//! of a frame is summarised (2x2 mean colours) and quantised LFQ-style by the signs of a fixed
//! random projection. It is deterministic and image-dependent, and "decodes" a code to the mean
//! colour of the patches that produced it, painted over a context frame. Recordings name it; it
//! is not the paper's tokenizer.

use image::RgbImage;
use rand::{Rng, SeedableRng};

pub const NAME: &str = "patch-sign-projection (placeholder, not MagVIT-v2)";

#[derive(Debug, Clone)]
pub struct PatchCodes {
    bits: usize,
    projection: Vec<[f32; 12]>,
}

/// Codes of one frame and the mean colour of each cell.
#[derive(Debug, Clone)]
pub struct EncodedFrame {
    pub codes: Vec<u32>,
    pub colors: Vec<[f32; 3]>,
}

impl PatchCodes {
    /// `codebook` must be a power of two.
    pub fn new(codebook: u32) -> Self {
        let bits = codebook.trailing_zeros() as usize;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed);
        let projection = (0..bits).map(|_| std::array::from_fn(|_| rng.random_range(-1.0f32..1.0))).collect();
        Self { bits, projection }
    }

    /// Encodes `img` on a `rows x cols` grid.
    pub fn encode(&self, img: &RgbImage, rows: usize, cols: usize) -> EncodedFrame {
        let (w, h) = img.dimensions();
        let (cw, ch) = (w as usize / cols, h as usize / rows);
        let mut codes = Vec::with_capacity(rows * cols);
        let mut colors = Vec::with_capacity(rows * cols);
        for r in 0..rows {
            for c in 0..cols {
                let mut feat = [0f32; 12];
                let mut mean = [0f32; 3];
                for (q, (dy, dx)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
                    let (x0, y0) = (c * cw + dx * cw / 2, r * ch + dy * ch / 2);
                    let mut acc = [0f32; 3];
                    let mut n = 0f32;
                    for y in (y0..y0 + ch / 2).step_by(2) {
                        for x in (x0..x0 + cw / 2).step_by(2) {
                            let p = img.get_pixel(x as u32, y as u32).0;
                            for k in 0..3 {
                                acc[k] += p[k] as f32;
                            }
                            n += 1.0;
                        }
                    }
                    for k in 0..3 {
                        feat[q * 3 + k] = acc[k] / n.max(1.0) / 127.5 - 1.0;
                        mean[k] += acc[k] / n.max(1.0) / 4.0;
                    }
                }
                let avg = feat.iter().sum::<f32>() / 12.0;
                let code = self.projection.iter().enumerate().fold(0u32, |code, (i, p)| {
                    let z: f32 = p.iter().zip(&feat).map(|(a, b)| a * (b - avg * 0.5)).sum();
                    code | (((z > 0.0) as u32) << (self.bits - 1 - i))
                });
                codes.push(code);
                colors.push(mean);
            }
        }
        EncodedFrame { codes, colors }
    }
}

/// code -> mean colour of the cells that produced it, learnt from encoded frames.
#[derive(Debug, Clone, Default)]
pub struct CodeColors {
    sums: std::collections::HashMap<u32, ([f32; 3], f32)>,
}

impl CodeColors {
    pub fn add(&mut self, f: &EncodedFrame) {
        for (c, col) in f.codes.iter().zip(&f.colors) {
            let e = self.sums.entry(*c).or_insert(([0.0; 3], 0.0));
            for (sum, v) in e.0.iter_mut().zip(col) {
                *sum += v;
            }
            e.1 += 1.0;
        }
    }

    /// Decodes a code grid conditioned on a context frame (the role MagVIT-v2's context branch
    /// plays for its dynamic tokens): a cell whose code is the context's keeps the context's
    /// pixels; another code shifts the cell by (mean colour of that code − the context cell's
    /// mean colour); an unknown code leaves the cell as it was.
    pub fn decode_over(&self, codes: &[u32], base: &RgbImage, base_enc: &EncodedFrame, rows: usize, cols: usize) -> RgbImage {
        let (w, h) = base.dimensions();
        let shift: Vec<[f32; 3]> = codes
            .iter()
            .zip(base_enc.codes.iter().zip(&base_enc.colors))
            .map(|(c, (bc, bcol))| match self.sums.get(c) {
                Some((s, n)) if c != bc => std::array::from_fn(|k| s[k] / n - bcol[k]),
                _ => [0.0; 3],
            })
            .collect();
        RgbImage::from_fn(w, h, |x, y| {
            let cell = ((y as usize * rows) / h as usize) * cols + (x as usize * cols) / w as usize;
            let p = base.get_pixel(x, y).0;
            image::Rgb(std::array::from_fn(|k| (p[k] as f32 + shift[cell][k]).round().clamp(0.0, 255.0) as u8))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seed: u8) -> RgbImage {
        RgbImage::from_fn(224, 128, |x, y| image::Rgb([(x as u8).wrapping_mul(seed), (y as u8).wrapping_add(seed), ((x + y) as u8) ^ seed]))
    }

    #[test]
    fn decoding_over_the_context_keeps_unchanged_cells_and_shifts_changed_ones() {
        let pc = PatchCodes::new(512);
        let (base, other) = (frame(3), frame(101));
        let (be, oe) = (pc.encode(&base, 4, 7), pc.encode(&other, 4, 7));
        let mut colors = CodeColors::default();
        colors.add(&be);
        colors.add(&oe);
        // The context's own codes give back the context frame, pixel for pixel.
        assert_eq!(colors.decode_over(&be.codes, &base, &be, 4, 7), base);
        // Cell 0 takes a code the context does not have there: only that cell moves.
        let mut codes = be.codes.clone();
        let new = *oe.codes.iter().find(|&&c| c != be.codes[0]).expect("another code");
        codes[0] = new;
        let out = colors.decode_over(&codes, &base, &be, 4, 7);
        let (cw, ch) = (224 / 7, 128 / 4);
        let changed = |x0: u32, y0: u32| (0..ch).any(|y| (0..cw).any(|x| out.get_pixel(x0 + x, y0 + y) != base.get_pixel(x0 + x, y0 + y)));
        assert!(changed(0, 0), "cell 0 shifted");
        assert!(!changed(cw, 0) && !changed(0, ch), "the neighbours are untouched");
        // An unknown code leaves its cell as the context had it.
        codes[0] = (0..512).find(|c| !colors.sums.contains_key(c)).expect("at most 56 codes seen");
        assert_eq!(colors.decode_over(&codes, &base, &be, 4, 7), base);
    }
}
