//! What the depth encoder, the fusion and the residual net share: the config, the GELU MLP,
//! the interval rows they read and write, the depth normalisation and the modes.

use crate::tokenizer::MagvitConfig;
use candle_core::{Module, Result, Tensor};
use candle_nn::{linear, Linear, VarBuilder};
use serde::{Deserialize, Serialize};
use std::ops::Range;

pub const LN_EPS: f64 = 1e-5;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthConfig {
    /// LLM width W (2048 released; upstream hard-codes it).
    pub width: usize,
    /// Fusion attention heads (8 upstream).
    pub heads: usize,
    /// The depth tokenizer (`magvit_dual_encoder`), same class as the image tokenizer.
    pub tokenizer: MagvitConfig,
}

impl DepthConfig {
    pub fn released() -> Self {
        Self { width: 2048, heads: 8, tokenizer: MagvitConfig::released() }
    }
    /// CDE channels C = the encoder's last level width (512 released).
    pub fn cde_channels(&self) -> usize {
        self.tokenizer.ch * self.tokenizer.encoder_ch_mult.last().copied().unwrap_or(1)
    }
    pub fn context_tokens(&self) -> usize {
        self.tokenizer.context_tokens()
    }
    /// DDE tokens per frame: the (C, h, w) feature read as (4C, h/2, w/2).
    pub fn dynamic_tokens(&self) -> usize {
        let (h, w) = self.tokenizer.dynamic_latent_grid();
        (h / 2) * (w / 2)
    }
}

/// Linear -> exact GELU -> Linear, keys `0` and `2`.
#[derive(Debug)]
pub struct GeluMlp {
    l0: Linear,
    l2: Linear,
}

impl GeluMlp {
    pub fn load(cin: usize, hidden: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { l0: linear(cin, hidden, vb.pp("0"))?, l2: linear(hidden, cout, vb.pp("2"))? })
    }
}

impl Module for GeluMlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.l2.forward(&self.l0.forward(x)?.gelu_erf()?)
    }
}

/// Gathers the rows of `intervals` from x (B, L, W) into (B, rows, W).
pub fn gather_rows(x: &Tensor, intervals: &[Range<usize>]) -> Result<Tensor> {
    let parts: Vec<Tensor> = intervals.iter().map(|r| x.narrow(1, r.start, r.len())).collect::<Result<_>>()?;
    Tensor::cat(&parts, 1)
}

/// Writes (B, rows, W) back into the rows of `intervals` of x (B, L, W).
pub fn scatter_rows(x: &Tensor, intervals: &[Range<usize>], rows: &Tensor) -> Result<Tensor> {
    let (b, _, w) = x.dims3()?;
    let mut out = x.clone();
    let mut at = 0;
    for r in intervals {
        out = out.slice_assign(&[0..b, r.clone(), 0..w], &rows.narrow(1, at, r.len())?)?;
        at += r.len();
    }
    Ok(out)
}

/// Which interval kinds depth acts on (upstream training stages: `context` is stage 1/4, the
/// released configuration; `both` is stage 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthStage {
    Context,
    Both,
}

impl DepthStage {
    pub fn dynamic(self) -> bool {
        self == DepthStage::Both
    }
}

/// Where the fused embeddings go at inference (spec §8.6, §12).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthMode {
    /// No depth input at all.
    Off,
    /// As the paper describes: the fused context embeddings feed the LLM at the prefill.
    Paper,
    /// As the released inference code runs: fusion is computed and discarded, so tokens and
    /// waypoints equal `Off`; the residual net only rewrites rows nothing reads.
    UpstreamRelease,
}

impl DepthMode {
    pub fn name(self) -> &'static str {
        match self {
            DepthMode::Off => "off",
            DepthMode::Paper => "paper",
            DepthMode::UpstreamRelease => "upstream-release",
        }
    }
    pub fn needs_depth(self) -> bool {
        self != DepthMode::Off
    }
}

/// Rows strictly inside each `open`..`close` pair of `ids`, in sequence order.
pub fn intervals(ids: &[i64], open: i64, close: i64) -> Vec<Range<usize>> {
    let mut out = Vec::new();
    let mut start = None;
    for (p, &id) in ids.iter().enumerate() {
        if id == open {
            start = Some(p + 1);
        } else if id == close {
            if let Some(s) = start.take() {
                out.push(s..p);
            }
        }
    }
    out
}

/// `batch_depth_processing(submode="norm_transform")`: (d/200 - 0.5)/0.5, in that order.
pub fn normalize(depth_m: &candle_core::Tensor) -> candle_core::Result<candle_core::Tensor> {
    ((depth_m / 200.0)? - 0.5)? / 0.5
}
