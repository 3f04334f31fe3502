//! The CPU kernels behind the model's hot paths, on candle's storage with half and rayon only:
//! `small_m` (the step loop's few-row matmuls, AVX-512 / AVX2), `amx` (bf16 on the tile unit),
//! `attention` (fused softmax attention), `ops` (threaded gelu and dtype conversion), `conv` (the tokenizer's
//! convolutions as im2col bands over gemm), `norm` (its GroupNorm + SiLU in one pass), `simd`
//! (the vector ISAs they are written over), `epilogue` (bias + gelu on each output) and
//! `switch` (which of them run).
//!
//! Every `unsafe fn` here has one precondition, that the CPU has the instruction set its
//! `#[target_feature]` names (`simd::vector_isas` decides that once), so none repeats it in a
//! `# Safety` section; register-block loops index their accumulators by position on purpose.
#![allow(clippy::missing_safety_doc, clippy::needless_range_loop)]

pub mod amx;
pub mod attention;
pub mod conv;
pub mod epilogue;
pub mod norm;
pub mod ops;
pub mod simd;
pub mod small_m;
pub mod switch;

pub use switch::Kernels;
