//! Cross-attention fusion of depth tokens into visual token embeddings (spec §8.4; upstream
//! `DepthCrossAttentionModule`, `DepthImageCrossAttention`).

use super::common::{gather_rows, scatter_rows, DepthConfig, GeluMlp, LN_EPS};
use crate::nn::{layer_norm, LayerNorm};
use candle_core::{Module, Result, Tensor};
use candle_nn::{linear, linear_no_bias, Linear, VarBuilder};
use std::ops::Range;

/// x1 = Q + out_proj(MHA(LN_q(Q) Wq, LN_k(D) Wk, LN_v(D) Wv));
/// x2 = LN_2(x1 + FFN(LN_1(x1))), FFN = Linear(W, 4W) -> GELU -> Linear(4W, W).
#[derive(Debug)]
pub struct DepthImageCrossAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    norm_q: LayerNorm,
    norm_k: LayerNorm,
    norm_v: LayerNorm,
    norm1: LayerNorm,
    norm2: LayerNorm,
    ffn0: Linear,
    ffn3: Linear,
    heads: usize,
}

impl DepthImageCrossAttention {
    pub fn load(w: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        let ln = |name: &str| layer_norm(w, LN_EPS, vb.pp(name));
        Ok(Self {
            q_proj: linear_no_bias(w, w, vb.pp("q_proj"))?,
            k_proj: linear_no_bias(w, w, vb.pp("k_proj"))?,
            v_proj: linear_no_bias(w, w, vb.pp("v_proj"))?,
            out_proj: linear(w, w, vb.pp("out_proj"))?,
            norm_q: ln("norm_q")?,
            norm_k: ln("norm_k")?,
            norm_v: ln("norm_v")?,
            norm1: ln("norm1")?,
            norm2: ln("norm2")?,
            ffn0: linear(w, 4 * w, vb.pp("ffn").pp("0"))?,
            ffn3: linear(4 * w, w, vb.pp("ffn").pp("3"))?,
            heads,
        })
    }

    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, w) = x.dims3()?;
        x.reshape((b, n, self.heads, w / self.heads))?.transpose(1, 2)?.contiguous()
    }

    /// `q` (G, n, W) attends only to its own depth frame `d` (G, m, W): the block-diagonal
    /// mask of upstream, computed per interval.
    pub fn forward(&self, q: &Tensor, d: &Tensor) -> Result<Tensor> {
        let (g, n, w) = q.dims3()?;
        let hd = w / self.heads;
        let qh = self.split_heads(&self.q_proj.forward(&self.norm_q.forward(q)?)?)?;
        let kh = self.split_heads(&self.k_proj.forward(&self.norm_k.forward(d)?)?)?;
        let vh = self.split_heads(&self.v_proj.forward(&self.norm_v.forward(d)?)?)?;
        let scores = (qh.matmul(&kh.t()?)? / (hd as f64).sqrt())?;
        let att = crate::nn::softmax_last_dim(&scores)?.matmul(&vh)?;
        let att = att.transpose(1, 2)?.reshape((g, n, w))?;
        let x1 = (q + self.out_proj.forward(&att)?)?;
        let ffn = self.ffn3.forward(&self.ffn0.forward(&self.norm1.forward(&x1)?)?.gelu_erf()?)?;
        self.norm2.forward(&(x1 + ffn)?)
    }
}

/// `context_*` and `dynamic_*` cross-attention + projector pairs.
#[derive(Debug)]
pub struct DepthCrossAttentionModule {
    pub context_cross_attention: DepthImageCrossAttention,
    pub dynamic_cross_attention: DepthImageCrossAttention,
    pub context_projector: GeluMlp,
    pub dynamic_projector: GeluMlp,
}

/// One interval kind's fusion result.
#[derive(Debug)]
pub struct Fused {
    /// The embeddings with the interval rows replaced.
    pub embeddings: Tensor,
    /// The cross-attention output x2 of the interval rows, (B, rows, W), before the projector.
    pub cross_attention_output: Tensor,
}

/// Upstream asserts the intervals match the depth frames one to one; we say what differs.
pub fn check_intervals(intervals: &[Range<usize>], frames: usize, per_frame: usize, what: &str) -> Result<()> {
    if intervals.len() != frames {
        candle_core::bail!("{what} depth fusion: {} intervals in the sequence but {frames} depth frames", intervals.len());
    }
    if let Some(r) = intervals.iter().find(|r| r.len() != per_frame) {
        candle_core::bail!(
            "{what} depth fusion: interval at {}..{} holds {} tokens, depth frames have {per_frame}",
            r.start,
            r.end,
            r.len()
        );
    }
    Ok(())
}

impl DepthCrossAttentionModule {
    pub fn load(cfg: &DepthConfig, vb: VarBuilder) -> Result<Self> {
        let w = cfg.width;
        Ok(Self {
            context_cross_attention: DepthImageCrossAttention::load(w, cfg.heads, vb.pp("context_cross_attention"))?,
            dynamic_cross_attention: DepthImageCrossAttention::load(w, cfg.heads, vb.pp("dynamic_cross_attention"))?,
            context_projector: GeluMlp::load(w, w, w, vb.pp("context_projector"))?,
            dynamic_projector: GeluMlp::load(w, w, w, vb.pp("dynamic_projector"))?,
        })
    }

    /// Fuses depth tokens (B, F, n, W) into the F intervals of `embeddings` (B, L, W).
    pub fn fuse(&self, dynamic: bool, embeddings: &Tensor, intervals: &[Range<usize>], depth_tokens: &Tensor) -> Result<Fused> {
        let (b, f, n, w) = depth_tokens.dims4()?;
        check_intervals(intervals, f, n, if dynamic { "dynamic" } else { "context" })?;
        let (att, proj) = if dynamic {
            (&self.dynamic_cross_attention, &self.dynamic_projector)
        } else {
            (&self.context_cross_attention, &self.context_projector)
        };
        let q = gather_rows(embeddings, intervals)?.reshape((b * f, n, w))?;
        let d = depth_tokens.reshape((b * f, n, w))?;
        let x2 = att.forward(&q, &d)?;
        let new_rows = proj.forward(&x2)?.reshape((b, f * n, w))?;
        Ok(Fused { embeddings: scatter_rows(embeddings, intervals, &new_rows)?, cross_attention_output: x2.reshape((b, f * n, w))? })
    }
}
