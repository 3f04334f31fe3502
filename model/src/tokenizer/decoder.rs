//! `VQGANDecoder` and `ConditionalVQGANDecoder` (spec §7.5).

use super::blocks::{conv1x1, conv3x3, norm, AttnBlock, CondTriple, ResnetBlock, Upsample};
use super::config::MagvitConfig;
use super::encoder::CONTEXT_FRAMES;
use crate::nn::{Conv2d, GroupNorm};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Debug)]
struct UpLevel {
    blocks: Vec<ResnetBlock>,
    upsample: Option<Upsample>,
}

/// Decoder output: RGB in [-1, 1] (not clamped) and, for the context decoder, its cond
/// features ([mid output] + upsample outputs with height <= `context_decoder_max_att`).
#[derive(Debug)]
pub struct DecoderOutput {
    pub image: Tensor,
    pub cond_features: Vec<Tensor>,
}

/// Shapes (c, h, w) of the context decoder's cond features.
pub fn context_cond_shapes(cfg: &MagvitConfig) -> Vec<(usize, usize, usize)> {
    let n = cfg.levels();
    let (h, w) = cfg.context_grid();
    let mut out = vec![(cfg.ch * cfg.decoder_ch_mult[n - 1], h, w)];
    for i in (1..n).rev() {
        let s = 1 << (n - i);
        if h * s <= cfg.context_decoder_max_att {
            out.push((cfg.ch * cfg.decoder_ch_mult[i], h * s, w * s));
        }
    }
    out
}

#[derive(Debug)]
pub struct Decoder {
    /// Applied inside `forward` by the context decoder; the caller applies the dynamic one.
    pub post_quant_conv: Conv2d,
    conv_in: Conv2d,
    mid_block_1: ResnetBlock,
    mid_attn_1: AttnBlock,
    mid_block_2: ResnetBlock,
    /// Indexed by level (up.0 .. up.{n-1}); run from the top level down.
    up: Vec<UpLevel>,
    norm_out: GroupNorm,
    conv_out: Conv2d,
    /// Conditional decoder: (level after whose upsample it runs, or None for mid, triple).
    triples: Vec<(Option<usize>, CondTriple)>,
    cond_feature_max_att: usize,
    /// How many cond features the context decoder gives (`context_cond_shapes`).
    cond_feature_count: usize,
}

impl Decoder {
    pub fn load_context(cfg: &MagvitConfig, vb: VarBuilder) -> Result<Self> {
        Self::load(cfg, false, vb)
    }

    pub fn load_dynamic(cfg: &MagvitConfig, vb: VarBuilder) -> Result<Self> {
        Self::load(cfg, true, vb)
    }

    fn load(cfg: &MagvitConfig, conditional: bool, vb: VarBuilder) -> Result<Self> {
        let n = cfg.levels();
        let ch = cfg.ch;
        let top = ch * cfg.decoder_ch_mult[n - 1];
        let mut up: Vec<UpLevel> = Vec::with_capacity(n);
        let mut cin = top;
        let mut levels = Vec::new();
        for i in (0..n).rev() {
            let cout = ch * cfg.decoder_ch_mult[i];
            let vbl = vb.pp("up").pp(i);
            let mut blocks = Vec::new();
            for b in 0..cfg.decoder_num_res_blocks[i] {
                blocks.push(ResnetBlock::load(if b == 0 { cin } else { cout }, cout, vbl.pp("block").pp(b))?);
            }
            cin = cout;
            let upsample = if i > 0 { Some(Upsample::load(cout, vbl.pp("upsample"))?) } else { None };
            levels.push((i, UpLevel { blocks, upsample }));
        }
        levels.sort_by_key(|(i, _)| *i);
        up.extend(levels.into_iter().map(|(_, l)| l));
        let mut triples = Vec::new();
        if conditional {
            let (h, w) = cfg.dynamic_latent_grid();
            let mut sites = vec![(None, top, h, w)];
            for i in (1..n).rev() {
                let s = 1 << (n - i);
                if h * s <= cfg.cond_decoder_max_att && sites.len() < 2 {
                    sites.push((Some(i), ch * cfg.decoder_ch_mult[i], h * s, w * s));
                }
            }
            let ctx = context_cond_shapes(cfg);
            if ctx.len() < sites.len() {
                candle_core::bail!(
                    "tokenizer `{}`: {} conditional decoder stages but only {} context cond features",
                    cfg.name,
                    sites.len(),
                    ctx.len()
                );
            }
            for (k, (level, c, hq, wq)) in sites.into_iter().enumerate() {
                let (_, hk, wk) = ctx[k];
                triples.push((level, CondTriple::load(k, c, hq * wq, CONTEXT_FRAMES * hk * wk, &vb)?));
            }
        }
        Ok(Self {
            post_quant_conv: conv1x1(cfg.z_channels, cfg.z_channels, vb.pp("post_quant_conv"))?,
            conv_in: conv3x3(cfg.z_channels, top, vb.pp("conv_in"))?,
            mid_block_1: ResnetBlock::load(top, top, vb.pp("mid").pp("block_1"))?,
            mid_attn_1: AttnBlock::load(top, vb.pp("mid").pp("attn_1"))?,
            mid_block_2: ResnetBlock::load(top, top, vb.pp("mid").pp("block_2"))?,
            up,
            norm_out: norm(ch * cfg.decoder_ch_mult[0], vb.pp("norm_out"))?,
            conv_out: conv3x3(ch * cfg.decoder_ch_mult[0], 3, vb.pp("conv_out"))?,
            triples,
            cond_feature_max_att: cfg.context_decoder_max_att,
            cond_feature_count: if conditional { 0 } else { context_cond_shapes(cfg).len() },
        })
    }

    pub fn is_conditional(&self) -> bool {
        !self.triples.is_empty()
    }

    /// Decodes latents (N, z, h, w). The context decoder applies `post_quant_conv` itself;
    /// the conditional decoder expects it applied (and the patch MLP undone) by the caller,
    /// and needs `context`: the context decoder's cond features of its two frames.
    pub fn forward(&self, z: &Tensor, context: Option<&[Tensor]>) -> Result<DecoderOutput> {
        let (image, cond_features) = self.walk(z, context, false)?;
        Ok(DecoderOutput { image: image.expect("the whole decoder ran"), cond_features })
    }

    /// The context decoder's cond features of latents `z`, bit for bit `forward`'s, without
    /// running the levels above the last of them: what conditioning a dynamic frame needs (for
    /// the released tokenizer the 16x28 and 32x56 levels, ~6 % of the decoder's FLOPs).
    pub fn cond_features(&self, z: &Tensor) -> Result<Vec<Tensor>> {
        if self.is_conditional() {
            candle_core::bail!("cond features come from the context decoder, not the conditional one");
        }
        Ok(self.walk(z, None, true)?.1)
    }

    /// The decoder from latents up: the image and the cond features, or with `cond_only` the
    /// cond features alone, stopping once the last of them is formed.
    fn walk(&self, z: &Tensor, context: Option<&[Tensor]>, cond_only: bool) -> Result<(Option<Tensor>, Vec<Tensor>)> {
        let ctx_for = |k: usize| -> Result<&Tensor> {
            let ctx = context.ok_or_else(|| candle_core::Error::Msg("the conditional decoder needs context cond features".into()))?;
            ctx.get(k).ok_or_else(|| {
                candle_core::Error::Msg(format!("conditional decoder: context cond feature {k} missing ({} given)", ctx.len()))
            })
        };
        let conditional = self.is_conditional();
        let z = if conditional { z.clone() } else { self.post_quant_conv.forward(z)? };
        let mut h = self.conv_in.forward(&z)?;
        h = self.mid_block_2.forward(&self.mid_attn_1.forward(&self.mid_block_1.forward(&h)?)?)?;
        let mut cond_features = Vec::new();
        let mut k = 0;
        let triple_at = |level: Option<usize>| self.triples.iter().find(|(l, _)| *l == level).map(|(_, t)| t);
        if let Some(t) = triple_at(None) {
            h = t.forward(&h, ctx_for(k)?)?;
            k += 1;
        }
        if !conditional {
            cond_features.push(h.clone());
        }
        let done = |c: &Vec<Tensor>| cond_only && c.len() >= self.cond_feature_count;
        if done(&cond_features) {
            return Ok((None, cond_features));
        }
        for i in (0..self.up.len()).rev() {
            let level = &self.up[i];
            for b in &level.blocks {
                h = b.forward(&h)?;
            }
            if let Some(us) = &level.upsample {
                h = us.forward(&h)?;
                if let Some(t) = triple_at(Some(i)) {
                    h = t.forward(&h, ctx_for(k)?)?;
                    k += 1;
                }
                if !conditional && h.dim(2)? <= self.cond_feature_max_att {
                    cond_features.push(h.clone());
                    if done(&cond_features) {
                        return Ok((None, cond_features));
                    }
                }
            }
        }
        let image = self.conv_out.forward(&self.norm_out.forward_silu(&h)?)?;
        Ok((Some(image), cond_features))
    }
}
