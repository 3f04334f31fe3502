//! uniworld-model: the Uni-World VLA model (backbone, tokenizer, depth fusion), its synthetic
//! driving world, the metrics that score rollouts, and everything reusable around them: the
//! rollout pipeline the debugger and the evaluation drive, and training.
//!
//! Layers, lowest first; a module names only its own folder or a layer below:
//! `profile` → `kernels` → `nn` → `files`, `weights`, `error`, `progress` → `world` → `metrics` → `tokenizer` →
//! `depth` → `vla` → `pipeline` → `eval`, `train` → `parity`.

pub mod depth;
pub mod error;
pub mod eval;
pub mod files;
pub mod kernels;
pub mod metrics;
pub mod nn;
pub mod parity;
pub mod pipeline;
pub mod profile;
pub mod progress;
pub mod tokenizer;
pub mod train;
pub mod vla;
pub mod weights;
pub mod world;
