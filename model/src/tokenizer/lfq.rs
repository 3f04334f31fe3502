//! Lookup-free quantisation (spec §7.1): a code is the sign bits of the latent channels,
//! channel 0 the most significant; the codebook row of a code is its bits as ±1.

use crate::profile::{self, Part};
use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder};

#[derive(Debug)]
pub struct Lfq {
    /// `power_vals`: 2^(bits-1-c) per channel c, read from the checkpoint.
    power_vals: Vec<u32>,
    /// `embedding` (codes, bits) of ±1; absent where only the encoders were loaded.
    embedding: Option<Embedding>,
    bits: usize,
}

impl Lfq {
    /// `with_codebook` = false loads only `power_vals` (the encoders' path).
    pub fn load(bits: usize, with_codebook: bool, vb: VarBuilder) -> Result<Self> {
        let pv = vb.get_with_hints_dtype(bits, "power_vals", candle_nn::Init::Const(0.), DType::I64)?;
        let mut power_vals: Vec<u32> = pv.to_vec1::<i64>()?.into_iter().map(|v| v as u32).collect();
        // A random-init build has zeros here; the real buffer is fixed, so fill it in.
        if power_vals.iter().all(|&v| v == 0) {
            power_vals = (0..bits).map(|c| 1u32 << (bits - 1 - c)).collect();
        }
        let embedding = if with_codebook { Some(Embedding::new(vb.get((1usize << bits, bits), "embedding")?, bits)) } else { None };
        Ok(Self { power_vals, embedding, bits })
    }

    /// Codes of a latent (N, bits, h, w), each frame's codes row-major.
    pub fn codes(&self, latent: &Tensor) -> Result<Vec<Vec<u32>>> {
        profile::timed(Part::Quantizer, |_| Some(0), || self.signs(latent))
    }

    fn signs(&self, latent: &Tensor) -> Result<Vec<Vec<u32>>> {
        let (n, c, h, w) = latent.dims4()?;
        if c != self.bits {
            candle_core::bail!("LFQ: latent has {c} channels, expected {}", self.bits);
        }
        let v = latent.to_dtype(DType::F32)?.permute((0, 2, 3, 1))?.flatten_all()?.to_vec1::<f32>()?;
        Ok(v.chunks(h * w * c)
            .map(|frame| frame.chunks(c).map(|z| z.iter().zip(&self.power_vals).filter(|(x, _)| **x > 0.0).map(|(_, p)| p).sum()).collect())
            .take(n)
            .collect())
    }

    /// Quantised latents (N, bits, h, w) of ±1 for codes laid out row-major on an h x w grid.
    pub fn latents(&self, codes: &[Vec<u32>], hw: (usize, usize), dtype: DType, device: &Device) -> Result<Tensor> {
        profile::timed(Part::Quantizer, |_| Some(0), || self.codebook_rows(codes, hw, dtype, device))
    }

    fn codebook_rows(&self, codes: &[Vec<u32>], (h, w): (usize, usize), dtype: DType, device: &Device) -> Result<Tensor> {
        let n = codes.len();
        let limit = 1u32 << self.bits;
        let mut flat = Vec::with_capacity(n * h * w);
        for (f, frame) in codes.iter().enumerate() {
            if frame.len() != h * w {
                candle_core::bail!("frame {f}: {} codes, expected {h}x{w} = {}", frame.len(), h * w);
            }
            if let Some(bad) = frame.iter().find(|&&c| c >= limit) {
                candle_core::bail!("frame {f}: code {bad} is outside the {limit}-entry codebook");
            }
            flat.extend_from_slice(frame);
        }
        let rows = match &self.embedding {
            Some(e) => e.forward(&Tensor::from_vec(flat, n * h * w, device)?)?.to_dtype(dtype)?,
            None => {
                let bits: Vec<f32> =
                    flat.iter().flat_map(|&code| self.power_vals.iter().map(move |&p| if code & p != 0 { 1.0 } else { -1.0 })).collect();
                Tensor::from_vec(bits, (n * h * w, self.bits), device)?.to_dtype(dtype)?
            }
        };
        rows.reshape((n, h, w, self.bits))?.permute((0, 3, 1, 2))?.contiguous()
    }
}
