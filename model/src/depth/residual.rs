//! The "residual net" (spec §8.5; upstream `DepthCrossAttentionModuleResidual` with
//! `use_residual = 1`): after Phi's final LayerNorm, rows strictly inside each interval become
//! h' = norm1(h + MLP(e)), e = the embedding fed to Phi at that row.

use super::common::{gather_rows, scatter_rows, GeluMlp, LN_EPS};
use crate::nn::{layer_norm, LayerNorm};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use std::ops::Range;

#[derive(Debug)]
pub struct ResidualMlpBlock {
    norm1: LayerNorm,
    mlp: GeluMlp,
}

impl ResidualMlpBlock {
    pub fn load(w: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { norm1: layer_norm(w, LN_EPS, vb.pp("norm1"))?, mlp: GeluMlp::load(w, w, w, vb.pp("mlp"))? })
    }
}

#[derive(Debug)]
pub struct ResidualNet {
    pub context_projector: ResidualMlpBlock,
    pub dynamic_projector: ResidualMlpBlock,
}

impl ResidualNet {
    pub fn load(w: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            context_projector: ResidualMlpBlock::load(w, vb.pp("context_projector"))?,
            dynamic_projector: ResidualMlpBlock::load(w, vb.pp("dynamic_projector"))?,
        })
    }

    /// Rewrites the interval rows of `hidden` (B, L, W) from `embeddings` (B, L, W).
    pub fn forward(&self, dynamic: bool, hidden: &Tensor, embeddings: &Tensor, intervals: &[Range<usize>]) -> Result<Tensor> {
        if intervals.is_empty() {
            return Ok(hidden.clone());
        }
        let block = if dynamic { &self.dynamic_projector } else { &self.context_projector };
        let h = gather_rows(hidden, intervals)?;
        let e = gather_rows(embeddings, intervals)?;
        let rows = block.norm1.forward(&(h + block.mlp.forward(&e)?)?)?;
        scatter_rows(hidden, intervals, &rows)
    }
}
