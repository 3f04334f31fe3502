//! The Uni-World VLA backbone and its interleaved rollout: `tokens` (the unified vocabulary),
//! `scheme` (paper Table 4's plans), `sequence` (layout and segments), `mask`, `config`, `prompts` (the text prompt ids),
//! `phi` (the Phi-1.5 decoder), `model` (embeddings, heads, depth hooks), `losses`, `rollout`
//! (the KV-cached frame-action loop), `captured` (the attention it captures for the debugger) and `checkpoint` (files under upstream's key names).

pub mod captured;
pub mod checkpoint;
pub mod config;
pub mod losses;
pub mod mask;
pub mod model;
pub mod phi;
pub mod prompts;
pub mod rollout;
pub mod scheme;
pub mod sequence;
pub mod tokens;

pub use config::Config;
pub use model::UniWorldVla;
pub use rollout::{Rollout, RolloutOptions, StepOutput};
