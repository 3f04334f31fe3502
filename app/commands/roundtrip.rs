//! `uniworld roundtrip`: each tokenizer's round trip of held-out future frames (tokenised as
//! training labels them, decoded as a rollout decodes them), PSNR and SSIM per horizon, beside
//! a copy of frame t: how well any model's frames could look with that tokenizer.

use crate::cli::{preset, seed_range, ConvArgs};
use crate::output::{print, write_atomically};
use crate::progress::Bars;
use anyhow::{Context, Result};
use std::path::PathBuf;
use uniworld_model::eval::roundtrip::{copy_current, markdown, roundtrip};
use uniworld_model::pipeline::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use uniworld_model::progress::Progress;

#[derive(clap::Args)]
pub struct Args {
    /// Tokenizers, one row each, as for `demo --tokenizer` (patch, placeholder, a MagVIT-v2 file,
    /// random:PRESET); they must fit --preset's codebooks and grids.
    #[arg(long, default_value = "patch")]
    pub tokenizer: Vec<TokenizerChoice>,
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Synthetic seeds START..END (held out from training: >= 1000).
    #[arg(long, default_value = "1000..1100")]
    pub seeds: String,
    #[arg(long, default_value = "causal")]
    pub decode_context: DecodeContext,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// The rows as JSON (method, horizons_s, psnr, ssim, scenes, tokenizer_convs).
    #[arg(long)]
    pub json: Option<PathBuf>,
    #[command(flatten)]
    pub convs: ConvArgs,
}

pub fn run(a: Args) -> Result<()> {
    let cfg = preset(&a.preset)?;
    let (start, end) = seed_range(&a.seeds, "seeds")?;
    a.convs.apply()?;
    let bars = Bars::default();
    let mut rows = Vec::new();
    for choice in &a.tokenizer {
        let mut codec = FrameCodec::load(choice, &cfg, a.seed, a.decode_context).context("--tokenizer")?;
        bars.begin("eval", end - start, 0);
        rows.push(roundtrip(&mut codec, &cfg, a.decode_context, start..end, &bars)?);
        bars.finish();
    }
    bars.begin("eval", end - start, 0);
    rows.push(copy_current(start..end, &bars)?);
    bars.finish();
    let table = format!(
        "decode context: {}; tokenizer convolutions: {}\n\n{}",
        a.decode_context.describe(),
        uniworld_model::kernels::conv::precision(),
        markdown(&rows)
    );
    print(&table)?;
    if let Some(p) = &a.markdown {
        write_atomically(p, table.as_bytes())?;
    }
    if let Some(p) = &a.json {
        write_atomically(p, serde_json::to_string_pretty(&rows)?.as_bytes())?;
    }
    Ok(())
}
