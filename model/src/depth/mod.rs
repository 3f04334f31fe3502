//! Depth integration (spec §8; upstream models/depth_encoder.py `DepthEncoder`): depth maps
//! are encoded by a second dual-branch MagVIT-v2 (CDE for contextual frames, DDE for dynamic
//! ones), projected to the LLM width, and fused into the visual token embeddings by
//! cross-attention; a residual net touches the same rows after Phi's final LayerNorm.
//! Module tree = the `depth_encoder.*` keys of the released Showo checkpoint.

pub mod encoder;
pub mod fusion;
pub mod residual;

pub use encoder::{DepthConfig, DepthEncoder};

use std::ops::Range;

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
