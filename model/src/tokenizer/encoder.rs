//! `VQGANEncoder` and `ConditionalVQGANEncoder` (spec §7.2, §7.4).

use super::blocks::{conv1x1, conv3x3, norm, AttnBlock, CondTriple, Downsample, ResnetBlock};
use super::config::MagvitConfig;
use crate::nn::{Conv2d, GroupNorm};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// Frames of context each dynamic frame is conditioned on (`context_length`).
pub const CONTEXT_FRAMES: usize = 2;

#[derive(Debug)]
struct DownLevel {
    blocks: Vec<ResnetBlock>,
    downsample: Option<Downsample>,
}

/// What an encoder pass returns besides the latent.
#[derive(Debug)]
pub struct EncoderOutput {
    /// `conv_out` output (z channels), before `quant_conv`.
    pub latent: Tensor,
    /// `norm_out` output, before swish: the "continuous feature" (CDE/DDE).
    pub feature: Tensor,
    /// Cond features for the conditional branch (context encoder only): every downsample
    /// output with height <= `context_encoder_max_att`, then the mid output.
    pub cond_features: Vec<Tensor>,
}

/// Shapes (c, h, w) of the context encoder's cond features for a context frame.
pub fn context_cond_shapes(cfg: &MagvitConfig) -> Vec<(usize, usize, usize)> {
    let (h, w) = cfg.context_hw;
    let n = cfg.levels();
    let mut out: Vec<_> = (0..n - 1)
        .map(|i| (cfg.ch * cfg.encoder_ch_mult[i], h >> (i + 1), w >> (i + 1)))
        .filter(|s| s.1 <= cfg.context_encoder_max_att)
        .collect();
    out.push((cfg.ch * cfg.encoder_ch_mult[n - 1], h >> (n - 1), w >> (n - 1)));
    out
}

#[derive(Debug)]
pub struct Encoder {
    conv_in: Conv2d,
    down: Vec<DownLevel>,
    mid_block_1: ResnetBlock,
    mid_attn_1: AttnBlock,
    mid_block_2: ResnetBlock,
    norm_out: GroupNorm,
    conv_out: Conv2d,
    pub quant_conv: Conv2d,
    /// Conditional encoder only: (level after whose downsample it runs, or None for mid, triple).
    triples: Vec<(Option<usize>, CondTriple)>,
    /// Height threshold for the cond features this encoder hands out.
    cond_feature_max_att: usize,
}

impl Encoder {
    /// The unconditional context encoder.
    pub fn load_context(cfg: &MagvitConfig, vb: VarBuilder) -> Result<Self> {
        Self::load(cfg, false, vb)
    }

    /// The conditional dynamic encoder.
    pub fn load_dynamic(cfg: &MagvitConfig, vb: VarBuilder) -> Result<Self> {
        Self::load(cfg, true, vb)
    }

    fn load(cfg: &MagvitConfig, conditional: bool, vb: VarBuilder) -> Result<Self> {
        let n = cfg.levels();
        let ch = cfg.ch;
        let conv_in = conv3x3(3, ch, vb.pp("conv_in"))?;
        let mut down = Vec::with_capacity(n);
        let mut cin = ch;
        for i in 0..n {
            let cout = ch * cfg.encoder_ch_mult[i];
            let vbl = vb.pp("down").pp(i);
            let mut blocks = Vec::new();
            for b in 0..cfg.encoder_num_res_blocks[i] {
                blocks.push(ResnetBlock::load(if b == 0 { cin } else { cout }, cout, vbl.pp("block").pp(b))?);
            }
            cin = cout;
            let downsample = if i + 1 < n { Some(Downsample::load(cout, vbl.pp("downsample"))?) } else { None };
            down.push(DownLevel { blocks, downsample });
        }
        let c = cin;
        let mut triples = Vec::new();
        if conditional {
            let (h, w) = cfg.dynamic_hw;
            let mut sites: Vec<(Option<usize>, usize, usize, usize)> = (0..n - 1)
                .map(|i| (Some(i), ch * cfg.encoder_ch_mult[i], h >> (i + 1), w >> (i + 1)))
                .filter(|s| s.2 <= cfg.cond_encoder_max_att)
                .collect();
            sites.push((None, c, h >> (n - 1), w >> (n - 1)));
            let ctx = context_cond_shapes(cfg);
            if ctx.len() < sites.len() {
                candle_core::bail!(
                    "tokenizer `{}`: {} conditional encoder stages but only {} context cond features",
                    cfg.name,
                    sites.len(),
                    ctx.len()
                );
            }
            let first = ctx.len() - sites.len();
            for (k, (level, cq, hq, wq)) in sites.into_iter().enumerate() {
                let (_, hk, wk) = ctx[first + k];
                triples.push((level, CondTriple::load(k, cq, hq * wq, CONTEXT_FRAMES * hk * wk, &vb)?));
            }
        }
        Ok(Self {
            conv_in,
            down,
            mid_block_1: ResnetBlock::load(c, c, vb.pp("mid").pp("block_1"))?,
            mid_attn_1: AttnBlock::load(c, vb.pp("mid").pp("attn_1"))?,
            mid_block_2: ResnetBlock::load(c, c, vb.pp("mid").pp("block_2"))?,
            norm_out: norm(c, vb.pp("norm_out"))?,
            conv_out: conv3x3(c, cfg.z_channels, vb.pp("conv_out"))?,
            quant_conv: conv1x1(cfg.z_channels, cfg.z_channels, vb.pp("quant_conv"))?,
            triples,
            cond_feature_max_att: cfg.context_encoder_max_att,
        })
    }

    pub fn is_conditional(&self) -> bool {
        !self.triples.is_empty()
    }

    fn triple_at(&self, level: Option<usize>) -> Option<(usize, &CondTriple)> {
        self.triples.iter().enumerate().find(|(_, (l, _))| *l == level).map(|(k, (_, t))| (k, t))
    }

    /// Encodes frames (N, 3, H, W) in [-1, 1]. The conditional encoder needs `context`: the
    /// cond features of its two context frames, each (2, c, h, w), as the context encoder
    /// returned them; block k reads entry `len - triples + k`.
    pub fn forward(&self, x: &Tensor, context: Option<&[Tensor]>) -> Result<EncoderOutput> {
        let ctx_for = |k: usize| -> Result<&Tensor> {
            let ctx = context.ok_or_else(|| candle_core::Error::Msg("the conditional encoder needs context cond features".into()))?;
            if ctx.len() < self.triples.len() {
                candle_core::bail!("conditional encoder: {} context cond features, expected at least {}", ctx.len(), self.triples.len());
            }
            Ok(&ctx[ctx.len() - self.triples.len() + k])
        };
        let mut h = self.conv_in.forward(x)?;
        let mut cond_features = Vec::new();
        for (i, level) in self.down.iter().enumerate() {
            for b in &level.blocks {
                h = b.forward(&h)?;
            }
            if let Some(ds) = &level.downsample {
                h = ds.forward(&h)?;
                if let Some((k, t)) = self.triple_at(Some(i)) {
                    h = t.forward(&h, ctx_for(k)?)?;
                }
                if !self.is_conditional() && h.dim(2)? <= self.cond_feature_max_att {
                    cond_features.push(h.clone());
                }
            }
        }
        h = self.mid_block_2.forward(&self.mid_attn_1.forward(&self.mid_block_1.forward(&h)?)?)?;
        if let Some((k, t)) = self.triple_at(None) {
            h = t.forward(&h, ctx_for(k)?)?;
        }
        if !self.is_conditional() {
            cond_features.push(h.clone());
        }
        let feature = self.norm_out.forward(&h)?;
        let latent = self.conv_out.forward(&feature.silu()?)?;
        Ok(EncoderOutput { latent, feature, cond_features })
    }
}
