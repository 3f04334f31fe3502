//! `uniworld layout`: the sequence as the model will see it — every segment (name, first
//! position, length, the ids of text segments), the prefix length and the final KV length.

use crate::cli::preset;
use anyhow::Result;
use std::path::PathBuf;
use uniworld_model::pipeline::layout::layout;
use uniworld_model::pipeline::text::prompts_from_tokenizer;
use uniworld_model::vla::prompts::Prompts;
use uniworld_model::vla::scheme::Scheme;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value = "uniworld_vla")]
    pub preset: String,
    /// Generation scheme A–E (paper Table 4; E = upstream's).
    #[arg(long)]
    pub scheme: Option<Scheme>,
    /// Tokenise the prompts with this Hugging Face tokenizer.json instead of the preset's ids.
    #[arg(long)]
    pub text_tokenizer: Option<PathBuf>,
    /// Use the ids --text-tokenizer gives even where they differ from the preset's.
    #[arg(long)]
    pub prompt_ids_from_tokenizer: bool,
    /// One JSON object: `segments` ({name, kind, start, len, ids for text}), `prefix_len`,
    /// `total_len`.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let cfg = preset(&a.preset)?;
    let cfg = match a.scheme {
        Some(s) => cfg.with_scheme(s),
        None => cfg,
    };
    let prompts = match &a.text_tokenizer {
        Some(f) => prompts_from_tokenizer(f, &cfg, a.prompt_ids_from_tokenizer)?,
        None => Prompts::for_config(&cfg),
    };
    let l = layout(&cfg, &prompts)?;
    let text = if a.json { serde_json::to_string_pretty(&l)? + "\n" } else { l.table() };
    crate::output::print(&text)
}
