//! Depth integration (spec §8; upstream models/depth_encoder.py `DepthEncoder`): depth maps
//! are encoded by a second dual-branch MagVIT-v2 (CDE for contextual frames, DDE for dynamic
//! ones), projected to the LLM width, and fused into the visual token embeddings by
//! cross-attention; a residual net touches the same rows after Phi's final LayerNorm.
//! Module tree = the `depth_encoder.*` keys of the released Showo checkpoint.

pub mod common;
pub mod encoder;
pub mod fusion;
pub mod residual;

pub use common::{intervals, normalize, DepthConfig, DepthMode, DepthStage};
pub use encoder::DepthEncoder;
