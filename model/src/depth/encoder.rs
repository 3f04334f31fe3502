//! CDE / DDE and their projections to the LLM width (spec §8.2; upstream
//! `DepthEncoder.prepare_depth_features`, `DepthCompressiveVQ.tokenize_depth`).

use super::common::{normalize, DepthConfig, GeluMlp};
use super::fusion::DepthCrossAttentionModule;
use super::residual::ResidualNet;
use crate::tokenizer::{CompressiveMagvit, Parts};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Debug)]
pub struct DepthEncoder {
    pub config: DepthConfig,
    pub magvit_dual_encoder: CompressiveMagvit,
    pub context_mlp: GeluMlp,
    pub dynamic_mlp: GeluMlp,
    pub depth_cross_attention_module: DepthCrossAttentionModule,
    pub residual_net: ResidualNet,
}

/// Keys of a depth checkpoint that the depth path never reads: the learnable norms
/// `norm_transform` ignores, and the depth tokenizer's decoders and codebooks.
pub const UNREAD_PREFIXES: [&str; 7] = [
    "depth_norm_layer_c.",
    "depth_norm_layer_d.",
    "magvit_dual_encoder.context_vq_model.decoder.",
    "magvit_dual_encoder.dynamic_vq_model.decoder.",
    "magvit_dual_encoder.context_vq_model.quantize.embedding",
    "magvit_dual_encoder.dynamic_vq_model.quantize.embedding",
    "magvit_dual_encoder.dy_quant_l_",
];

impl DepthEncoder {
    /// `vb` at `depth_encoder`.
    pub fn load(cfg: &DepthConfig, vb: VarBuilder) -> Result<Self> {
        let w = cfg.width;
        let c = cfg.cde_channels();
        Ok(Self {
            magvit_dual_encoder: CompressiveMagvit::load(&cfg.tokenizer, Parts::EncodersOnly, vb.pp("magvit_dual_encoder"))?,
            context_mlp: GeluMlp::load(c, w, w, vb.pp("context_mlp"))?,
            dynamic_mlp: GeluMlp::load(4 * c, w, w, vb.pp("dynamic_mlp"))?,
            depth_cross_attention_module: DepthCrossAttentionModule::load(cfg, vb.pp("depth_cross_attention_module"))?,
            residual_net: ResidualNet::load(w, vb.pp("residual_net"))?,
            config: cfg.clone(),
        })
    }

    /// Depth in metres (N, 1, H, W) -> the 3-channel normalised input the encoders see.
    fn encoder_input(depth_m: &Tensor) -> Result<Tensor> {
        let n = normalize(depth_m)?;
        Tensor::cat(&[&n, &n, &n], 1)
    }

    /// CDE features (N, C, hc, wc) and the cond features the DDE attends to.
    pub fn cde(&self, context_depth_m: &Tensor) -> Result<crate::tokenizer::encoder::EncoderOutput> {
        self.magvit_dual_encoder.context_features(&Self::encoder_input(context_depth_m)?)
    }

    /// DDE features (N, C, hd, wd) of dynamic depth frames, all conditioned on the same two
    /// context depth frames (whose `cde` cond features are passed).
    pub fn dde(&self, dynamic_depth_m: &Tensor, context_cond: &[Tensor]) -> Result<Tensor> {
        Ok(self.magvit_dual_encoder.dynamic_features(&Self::encoder_input(dynamic_depth_m)?, context_cond)?.feature)
    }

    /// CDE feature -> row-major tokens -> `context_mlp`: (N, hc*wc, W).
    pub fn context_tokens(&self, cde: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = cde.dims4()?;
        self.context_mlp.forward(&cde.reshape((n, c, h * w))?.transpose(1, 2)?.contiguous()?)
    }

    /// DDE feature reinterpreted by a raw reshape (C, h, w) -> (4C, h/2, w/2) (not a
    /// patchify, as upstream), row-major tokens, `dynamic_mlp`: (N, h*w/4, W).
    pub fn dynamic_tokens(&self, dde: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = dde.dims4()?;
        let t = dde.contiguous()?.reshape((n, 4 * c, (h / 2) * (w / 2)))?.transpose(1, 2)?.contiguous()?;
        self.dynamic_mlp.forward(&t)
    }
}
