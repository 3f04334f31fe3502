//! uniworld: the Uni-World VLA rollout debugger. The model steps on its own thread; a
//! recorder thread writes Rerun recordings.

pub use uniworld_model as model;

pub mod bench;
pub mod bench_tokenizer;
pub mod codec;
pub mod eval;
pub mod pipeline;
pub mod recorder;
pub mod session;
pub mod train;
pub mod train_decoder;
