//! uniworld-model: the Uni-World VLA model (backbone, tokenizer, depth fusion), its synthetic
//! driving world, and the metrics used to score rollouts.

pub mod amx;
pub mod attention;
pub mod depth;
pub mod metrics;
pub mod nn;
pub mod parity;
pub mod simd;
pub mod small_m;
pub mod weights;
pub mod tokenizer;
pub mod train;
pub mod vla;
pub mod world;
