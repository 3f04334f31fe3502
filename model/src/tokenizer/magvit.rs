//! `Compressive_magvit_v2`: the contextual branch, the conditional dynamic branch with its
//! patch compression, and reconstruction of dynamic frames conditioned on two context frames
//! (spec §7.3–7.6; upstream models/compressive_vq_model.py `tokenize` / `detokenize`).

use super::blocks::PatchMlp;
use super::config::MagvitConfig;
use super::decoder::Decoder;
use super::encoder::{Encoder, EncoderOutput, CONTEXT_FRAMES};
use super::lfq::{straight_through_signs, Lfq};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// Which modules to load: the depth path reads only the encoders (spec §8.2), so a depth
/// checkpoint need not carry the decoders or the LFQ codebooks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Parts {
    Full,
    EncodersOnly,
}

#[derive(Debug)]
pub struct VqBranch {
    pub encoder: Encoder,
    pub decoder: Option<Decoder>,
    pub quantize: Lfq,
}

/// Codes and side outputs of encoding contextual frames.
#[derive(Debug)]
pub struct ContextEncoding {
    /// Per frame, h*w codes row-major (no vocabulary offset).
    pub codes: Vec<Vec<u32>>,
    /// Latent handed to LFQ (after `quant_conv`), (N, z, h, w).
    pub latent: Tensor,
    /// `norm_out` output (the CDE feature for depth), (N, C, h, w).
    pub feature: Tensor,
    /// What the conditional encoder attends to.
    pub cond_features: Vec<Tensor>,
}

#[derive(Debug)]
pub struct DynamicEncoding {
    pub codes: Vec<Vec<u32>>,
    /// After `dy_quant_l_in` and `quant_conv`, before LFQ, (N, z, h/p, w/p).
    pub latent: Tensor,
    /// `norm_out` output before patchify (the DDE feature), (N, C, h, w).
    pub feature: Tensor,
}

#[derive(Debug)]
pub struct CompressiveMagvit {
    pub config: MagvitConfig,
    pub context_vq_model: VqBranch,
    pub dynamic_vq_model: VqBranch,
    pub dy_quant_l_in: Option<PatchMlp>,
    pub dy_quant_l_out: Option<PatchMlp>,
}

impl CompressiveMagvit {
    pub fn load(cfg: &MagvitConfig, parts: Parts, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::Msg)?;
        let full = parts == Parts::Full;
        let z = cfg.z_channels;
        let patch = z * cfg.patch_size * cfg.patch_size;
        let branch = |name: &str, dynamic: bool| -> Result<VqBranch> {
            let vb = vb.pp(name);
            let encoder =
                if dynamic { Encoder::load_dynamic(cfg, vb.pp("encoder"))? } else { Encoder::load_context(cfg, vb.pp("encoder"))? };
            let decoder = match (full, dynamic) {
                (false, _) => None,
                (true, false) => Some(Decoder::load_context(cfg, vb.pp("decoder"))?),
                (true, true) => Some(Decoder::load_dynamic(cfg, vb.pp("decoder"))?),
            };
            Ok(VqBranch { encoder, decoder, quantize: Lfq::load(z, full, vb.pp("quantize"))? })
        };
        Ok(Self {
            context_vq_model: branch("context_vq_model", false)?,
            dynamic_vq_model: branch("dynamic_vq_model", true)?,
            dy_quant_l_in: if full { Some(PatchMlp::load(patch, cfg.dy_quant_hidden, z, vb.pp("dy_quant_l_in"))?) } else { None },
            dy_quant_l_out: if full { Some(PatchMlp::load(z, cfg.dy_quant_hidden, patch, vb.pp("dy_quant_l_out"))?) } else { None },
            config: cfg.clone(),
        })
    }

    fn check_frames(&self, x: &Tensor, (h, w): (usize, usize), what: &str) -> Result<()> {
        let dims = x.dims();
        if dims.len() != 4 || dims[1] != 3 || dims[2] != h || dims[3] != w {
            candle_core::bail!("{what} frames: expected (N, 3, {h}, {w}), got {dims:?}");
        }
        Ok(())
    }

    /// Runs the context encoder only (CDE): no quantisation.
    pub fn context_features(&self, pixels: &Tensor) -> Result<EncoderOutput> {
        self.check_frames(pixels, self.config.context_hw, "context")?;
        self.context_vq_model.encoder.forward(pixels, None)
    }

    /// Context frames (N, 3, Hc, Wc) in [-1, 1] -> codes.
    pub fn encode_context(&self, pixels: &Tensor) -> Result<ContextEncoding> {
        let out = self.context_features(pixels)?;
        let latent = self.context_vq_model.encoder.quant_conv.forward(&out.latent)?;
        Ok(ContextEncoding {
            codes: self.context_vq_model.quantize.codes(&latent)?,
            latent,
            feature: out.feature,
            cond_features: out.cond_features,
        })
    }

    /// Runs the conditional encoder only (DDE): `context_cond` are the cond features of the
    /// two context frames (each (2, c, h, w)).
    pub fn dynamic_features(&self, pixels: &Tensor, context_cond: &[Tensor]) -> Result<EncoderOutput> {
        self.check_frames(pixels, self.config.dynamic_hw, "dynamic")?;
        if let Some(f) = context_cond.first() {
            if f.dim(0)? != CONTEXT_FRAMES {
                candle_core::bail!("dynamic frames are conditioned on {CONTEXT_FRAMES} context frames, got {}", f.dim(0)?);
            }
        }
        self.dynamic_vq_model.encoder.forward(pixels, Some(context_cond))
    }

    /// Patch compression of a dynamic latent (N, z, h, w) -> (N, z, h/p, w/p): 2x2 patches
    /// flattened (row in patch, col in patch, channel), `dy_quant_l_in`, `quant_conv`.
    fn compress(&self, latent: &Tensor) -> Result<Tensor> {
        let l_in = self
            .dy_quant_l_in
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg("tokenizer loaded without dy_quant_l_in (encoders only)".into()))?;
        let p = self.config.patch_size;
        let (n, z, h, w) = latent.dims4()?;
        let (gh, gw) = (h / p, w / p);
        let patches = latent.reshape((n, z, gh, p, gw, p))?.permute((0, 2, 4, 3, 5, 1))?.reshape((n, gh, gw, p * p * z))?;
        let compressed = l_in.forward(&patches)?.permute((0, 3, 1, 2))?.contiguous()?;
        self.dynamic_vq_model.encoder.quant_conv.forward(&compressed)
    }

    /// The inverse on quantised latents (N, z, h/p, w/p): `post_quant_conv`, `dy_quant_l_out`,
    /// value [r, c, ch] of cell (i, j) -> pixel (p*i + r, p*j + c).
    fn decompress(&self, dec: &Decoder, zq: &Tensor) -> Result<Tensor> {
        let l_out =
            self.dy_quant_l_out.as_ref().ok_or_else(|| candle_core::Error::Msg("tokenizer loaded without dy_quant_l_out".into()))?;
        let p = self.config.patch_size;
        let zc = self.config.z_channels;
        let (n, _, gh, gw) = zq.dims4()?;
        let z = dec.post_quant_conv.forward(zq)?.permute((0, 2, 3, 1))?.contiguous()?;
        l_out.forward(&z)?.reshape((n, gh, gw, p, p, zc))?.permute((0, 5, 1, 3, 2, 4))?.reshape((n, zc, gh * p, gw * p))
    }

    /// Dynamic frames (N, 3, Hd, Wd) -> codes, each conditioned on the same two context frames.
    pub fn encode_dynamic(&self, pixels: &Tensor, context_cond: &[Tensor]) -> Result<DynamicEncoding> {
        let out = self.dynamic_features(pixels, context_cond)?;
        let latent = self.compress(&out.latent)?;
        Ok(DynamicEncoding { codes: self.dynamic_vq_model.quantize.codes(&latent)?, latent, feature: out.feature })
    }

    fn decoder<'a>(&self, branch: &'a VqBranch) -> Result<&'a Decoder> {
        branch.decoder.as_ref().ok_or_else(|| candle_core::Error::Msg("tokenizer loaded without decoders (encoders only)".into()))
    }

    /// Context codes -> images (N, 3, Hc, Wc), unclamped, plus the cond features the dynamic
    /// decoder attends to.
    pub fn decode_context(&self, codes: &[Vec<u32>]) -> Result<super::decoder::DecoderOutput> {
        self.decoder(&self.context_vq_model)?.forward(&self.context_latents(codes)?, None)
    }

    /// `decode_context(codes).cond_features` without decoding the images: the context decoder
    /// run only as far as its last cond feature (what decoding dynamic frames against a pair
    /// needs; for the released tokenizer ~30 of the 526 GFLOP per frame).
    pub fn context_cond_features(&self, codes: &[Vec<u32>]) -> Result<Vec<Tensor>> {
        self.decoder(&self.context_vq_model)?.cond_features(&self.context_latents(codes)?)
    }

    /// Context codes -> the LFQ latents the context decoder starts from.
    fn context_latents(&self, codes: &[Vec<u32>]) -> Result<Tensor> {
        let dev = self.context_vq_model.encoder.quant_conv.weight().device();
        let dtype = self.context_vq_model.encoder.quant_conv.weight().dtype();
        self.context_vq_model.quantize.latents(codes, self.config.context_grid(), dtype, dev)
    }

    /// Dynamic codes -> images (N, 3, Hd, Wd), unclamped, conditioned on the context decoder's
    /// cond features of two context frames.
    pub fn decode_dynamic(&self, codes: &[Vec<u32>], context_cond: &[Tensor]) -> Result<Tensor> {
        let dec = self.decoder(&self.dynamic_vq_model)?;
        let dev = self.context_vq_model.encoder.quant_conv.weight().device();
        let dtype = self.context_vq_model.encoder.quant_conv.weight().dtype();
        let z = self.dynamic_vq_model.quantize.latents(codes, self.config.dynamic_grid(), dtype, dev)?;
        Ok(dec.forward(&self.decompress(dec, &z)?, Some(context_cond))?.image)
    }

    /// Differentiable round trip for training: both branches encoded, quantised with a
    /// straight-through LFQ (sign forward, identity gradient) and decoded; the latents before
    /// quantisation come back too, for the commitment and entropy terms.
    pub fn autoencode(&self, context: &Tensor, dynamic: &Tensor) -> Result<Autoencoded> {
        let enc = self.context_features(context)?;
        let context_latent = self.context_vq_model.encoder.quant_conv.forward(&enc.latent)?;
        let dyn_enc = self.dynamic_features(dynamic, &enc.cond_features)?;
        let dynamic_latent = self.compress(&dyn_enc.latent)?;
        let ctx_dec = self.decoder(&self.context_vq_model)?.forward(&straight_through_signs(&context_latent)?, None)?;
        let dyn_dec = self.decoder(&self.dynamic_vq_model)?;
        let qd = self.decompress(dyn_dec, &straight_through_signs(&dynamic_latent)?)?;
        let dynamic_image = dyn_dec.forward(&qd, Some(&ctx_dec.cond_features))?.image;
        Ok(Autoencoded { context_image: ctx_dec.image, dynamic_image, context_latent, dynamic_latent })
    }

    /// `detokenize`: the two context frames resized to the dynamic size (bilinear), then the
    /// dynamic frames decoded against them, (2 + N, 3, Hd, Wd), unclamped.
    pub fn reconstruct(&self, context_codes: &[Vec<u32>], dynamic_codes: &[Vec<u32>]) -> Result<Tensor> {
        let ctx = self.decode_context(context_codes)?;
        let dynamic = self.decode_dynamic(dynamic_codes, &ctx.cond_features)?;
        let resized = super::resize::bilinear(&ctx.image, self.config.dynamic_hw)?;
        Tensor::cat(&[&resized, &dynamic], 0)
    }
}

/// `CompressiveMagvit::autoencode`'s result: the reconstructions and the latents LFQ quantised.
pub struct Autoencoded {
    pub context_image: Tensor,
    pub dynamic_image: Tensor,
    /// (N, bits, h, w) before the sign, context and dynamic branch.
    pub context_latent: Tensor,
    pub dynamic_latent: Tensor,
}
