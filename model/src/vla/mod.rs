//! The Uni-World VLA backbone and its interleaved rollout.

pub mod checkpoint;
pub mod config;
pub mod losses;
pub mod mask;
pub mod model;
pub mod patch_codes;
pub mod patch_decoder;
pub mod phi;
pub mod rollout;
pub mod sequence;
pub mod tokens;

pub use config::Config;
pub use model::UniWorldVla;
pub use rollout::{Rollout, RolloutOptions, StepOutput};
