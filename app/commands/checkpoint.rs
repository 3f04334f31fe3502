//! `uniworld checkpoint`: checkpoint tools.

use crate::cli::preset;
use anyhow::Result;
use std::path::PathBuf;
use uniworld_model::pipeline::load::expected_keys;

#[derive(clap::Subcommand)]
pub enum Action {
    /// List tensors grouped by module and say which presets the file matches (reads the file's
    /// index only: names, shapes, dtypes).
    Inspect { file: PathBuf },
    /// Every tensor a preset's checkpoint holds (upstream key names), with its shape.
    Expected {
        #[arg(long, default_value = "uniworld_vla")]
        preset: String,
        /// A JSON list of {key, shape} (what `scripts/torch_bin.py random` reads).
        #[arg(long)]
        json: bool,
    },
}

pub fn run(action: Action) -> Result<()> {
    match action {
        Action::Inspect { file } => crate::output::print(&uniworld_model::vla::checkpoint::inspect(&file)?),
        Action::Expected { preset: name, json } => {
            let keys = expected_keys(&preset(&name)?)?;
            let text = if json {
                serde_json::to_string(&keys.iter().map(|(k, s)| serde_json::json!({"key": k, "shape": s})).collect::<Vec<_>>())? + "\n"
            } else {
                keys.iter().map(|(k, s)| format!("{k} {s:?}\n")).collect()
            };
            crate::output::print(&text)
        }
    }
}
