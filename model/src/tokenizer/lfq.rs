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

/// sign(z) as ±1 (the hard quantiser's latents; 0 goes to −1, as `Lfq::codes` reads it).
fn signs(z: &Tensor) -> Result<Tensor> {
    (z.gt(&z.zeros_like()?)?.to_dtype(z.dtype())? * 2.0)? - 1.0
}

/// The straight-through estimator: sign(z) forward, the identity backward.
pub fn straight_through_signs(z: &Tensor) -> Result<Tensor> {
    z + (signs(z)? - z)?.detach()
}

/// Commitment mean((z − sign(z))²): pulls the latents onto the codebook's corners.
pub fn commitment(z: &Tensor) -> Result<Tensor> {
    (z - signs(z)?)?.sqr()?.mean_all()
}

/// MagVIT-v2's entropy penalty on LFQ latents (paper §3.1, "lookup-free quantisation"):
/// E[H(q(c | z))] − H(E[q(c | z)]), low when each position picks one code with confidence
/// and the positions together spread over the whole codebook. q(c | z) = softmax_c(2 z·c / τ)
/// over the ±1 codebook, which factorises per channel into q(bit i = +1) = σ(4 z_i / τ), so
/// the per-position entropy is a sum over channels and the codebook distribution is one
/// (positions × bits) · (bits × codes) product of log-probabilities. Returns (per-position
/// entropy, codebook entropy), both in nats and differentiable; `z` is (N, bits, h, w).
pub fn entropy_terms(z: &Tensor, temperature: f64) -> Result<(Tensor, Tensor)> {
    let (n, bits, h, w) = z.dims4()?;
    if !(temperature.is_finite() && temperature > 0.0) {
        candle_core::bail!("LFQ entropy: temperature {temperature} must be finite and > 0");
    }
    if bits > 16 {
        candle_core::bail!("LFQ entropy: {bits} channels would need a {}-entry codebook table (at most 16 bits)", 1u64 << bits);
    }
    let a = (z.permute((0, 2, 3, 1))?.reshape((n * h * w, bits))? * (4.0 / temperature))?;
    let (log_p, log_q) = (log_sigmoid(&a)?, log_sigmoid(&a.neg()?)?);
    let p = log_p.exp()?;
    let per_position = (((&p * &log_p)? + ((1.0 - &p)? * &log_q)?)?.sum(1)?.neg()?).mean_all()?;
    // Bit i of code k (channel 0 the most significant), as the codebook lays them out.
    let codes = 1usize << bits;
    let on: Vec<f32> = (0..bits).flat_map(|i| (0..codes).map(move |k| ((k >> (bits - 1 - i)) & 1) as f32)).collect();
    let on = Tensor::from_vec(on, (bits, codes), z.device())?.to_dtype(z.dtype())?;
    let log_code = (log_p.matmul(&on)? + log_q.matmul(&(1.0 - &on)?)?)?;
    let mean = log_code.exp()?.mean(0)?;
    let codebook = ((&mean * (&mean + 1e-12)?.log()?)?.sum_all()?.neg())?;
    Ok((per_position, codebook))
}

/// log σ(x) = −softplus(−x), computed without overflow: min(x, 0) − log(1 + e^{−|x|}).
fn log_sigmoid(x: &Tensor) -> Result<Tensor> {
    x.minimum(0.0)? - (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The factorised form against the definition: softmax over all 2^bits codes of 2 z·c / τ.
    #[test]
    fn entropy_terms_equal_the_softmax_over_the_whole_codebook() -> Result<()> {
        let dev = Device::Cpu;
        let bits = 4;
        let z = (Tensor::randn(0f32, 1.0, (2, bits, 3, 2), &dev)? * 0.05)?;
        let tau = 0.1;
        let (per, book) = entropy_terms(&z, tau)?;
        let zs = z.permute((0, 2, 3, 1))?.reshape((12, bits))?.to_vec2::<f32>()?;
        let codebook: Vec<Vec<f64>> =
            (0..1usize << bits).map(|k| (0..bits).map(|i| if (k >> (bits - 1 - i)) & 1 == 1 { 1.0 } else { -1.0 }).collect()).collect();
        let mut mean = vec![0.0f64; codebook.len()];
        let mut per_sum = 0.0;
        for zp in &zs {
            let logits: Vec<f64> = codebook.iter().map(|c| c.iter().zip(zp).map(|(c, z)| 2.0 * c * *z as f64).sum::<f64>() / tau).collect();
            let m = logits.iter().cloned().fold(f64::MIN, f64::max);
            let s: f64 = logits.iter().map(|l| (l - m).exp()).sum();
            let q: Vec<f64> = logits.iter().map(|l| (l - m).exp() / s).collect();
            per_sum -= q.iter().map(|q| q * q.ln()).sum::<f64>();
            mean.iter_mut().zip(&q).for_each(|(a, q)| *a += q / zs.len() as f64);
        }
        let book_ref = -mean.iter().map(|q| q * q.ln()).sum::<f64>();
        assert!((per.to_scalar::<f32>()? as f64 - per_sum / zs.len() as f64).abs() < 1e-4);
        assert!((book.to_scalar::<f32>()? as f64 - book_ref).abs() < 1e-4);
        Ok(())
    }

    /// Confident, identical positions: no per-position entropy and no spread; confident
    /// positions on distinct codes: the spread is log(positions).
    #[test]
    fn entropy_terms_read_confidence_and_spread() -> Result<()> {
        let dev = Device::Cpu;
        let same = Tensor::from_vec(vec![1f32, -1., 1., 1., -1., 1.], (2, 3, 1, 1), &dev)?;
        let (per, book) = entropy_terms(&same, 0.01)?;
        assert!(per.to_scalar::<f32>()? < 1e-6 && book.to_scalar::<f32>()?.abs() < 1e-6);
        // Four positions on four different codes of 2 bits.
        let spread = Tensor::from_vec(vec![1f32, 1., -1., -1., 1., -1., 1., -1.], (1, 2, 2, 2), &dev)?;
        let (_, book) = entropy_terms(&spread, 0.01)?;
        assert!((book.to_scalar::<f32>()? - 4f32.ln()).abs() < 1e-5);
        assert!(entropy_terms(&same, 0.0).is_err() && entropy_terms(&same, f64::NAN).is_err());
        Ok(())
    }
}
