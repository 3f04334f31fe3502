//! `uniworld bench`: time prefill, frame and action passes (random weights), with and without
//! the KV cache, beside floors measured in the same run; or the matmul kernels, the tokenizer,
//! the recorder's overhead.

use crate::cli::{at_least_one, preset, ConvArgs, DTypeArg};
use crate::perf::{pipeline, rollout, tokenizer};
use anyhow::Result;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Frame-action pairs to time with the KV cache.
    #[arg(long, default_value_t = 8)]
    pub steps: usize,
    /// Pairs to time by full recompute (0 = skip).
    #[arg(long, default_value_t = 2)]
    pub no_cache_steps: usize,
    /// Weight dtypes to time, one after the other in this run (bf16: bf16 weights and
    /// activations, attention scores and softmax in f32).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "f32,bf16")]
    pub dtype: Vec<DTypeArg>,
    /// Time the MagVIT-v2 tokenizer of this preset (small, released) instead of the backbone.
    #[arg(long)]
    pub tokenizer: Option<String>,
    /// With --tokenizer: time one training step (forward and backward) instead of inference.
    #[arg(long, requires = "tokenizer")]
    pub train: bool,
    /// Repetitions per tokenizer or recording timing (median reported).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Time one whole rollout by phase (tokenise history, depth, prefill, steps, decode frames),
    /// with peak RSS, beside upstream's figures at real size; random weights, per --dtype.
    #[arg(long)]
    pub pipeline: bool,
    /// With --pipeline: the tokenizer's convolution precision.
    #[command(flatten)]
    pub convs: ConvArgs,
    /// Measure the recorder's overhead (rollout with vs without recording) and bytes per step.
    #[arg(long)]
    pub recording: bool,
    /// Time the backbone's linear shapes at step-loop row counts: candle's gemm vs the
    /// small-M kernel, per dtype.
    #[arg(long)]
    pub matmul: bool,
    /// Also time the rollout with the model's kernels off, one at a time and all together:
    /// AMX (bf16), the fused attention, everything (candle's gemm and ops only).
    #[arg(long)]
    pub kernel_ab: bool,
}

pub fn run(a: Args) -> Result<()> {
    let dtypes: Vec<candle_core::DType> = a.dtype.iter().map(|d| d.dtype()).collect();
    at_least_one("reps", a.reps)?;
    at_least_one("steps", a.steps)?;
    let report = if a.pipeline {
        a.convs.apply()?;
        let mut out = String::new();
        for &d in &dtypes {
            out.push_str(&pipeline::run(&preset(&a.preset)?, d)?);
        }
        out
    } else if a.recording {
        rollout::recording_overhead(&preset(&a.preset)?, a.reps)?
    } else if a.matmul {
        rollout::matmul_kernels(&preset(&a.preset)?, &dtypes, a.reps)?
    } else if let Some(t) = &a.tokenizer {
        tokenizer::run(t, a.reps, a.train)?
    } else {
        rollout::run(&preset(&a.preset)?, a.steps, a.no_cache_steps, &dtypes, a.kernel_ab)?
    };
    crate::output::print(&report)?;
    Ok(())
}
