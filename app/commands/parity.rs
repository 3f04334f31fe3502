//! `uniworld parity`: check golden fixtures from the upstream code (../shared/fixtures/parity) and
//! from NAVSIM's PDM score (../shared/fixtures/pdm).

use anyhow::{bail, Result};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    pub dir: PathBuf,
    /// Comma-separated kinds: backbone, mask, losses, tokenizer, depth (upstream parity), simulation,
    /// comfort, aggregate, scorer (NAVSIM's PDM score).
    #[arg(long, value_delimiter = ',')]
    pub only: Option<Vec<String>>,
}

pub fn run(a: Args) -> Result<()> {
    let reports = uniworld_model::parity::run_dir(&a.dir, a.only.as_deref())?;
    crate::output::print(&uniworld_model::parity::format_reports(&reports))?;
    let failed = reports.iter().filter(|r| !r.passed()).count();
    if failed > 0 {
        bail!("{failed} of {} fixtures failed", reports.len());
    }
    crate::output::print(&(format!("{} fixtures passed", reports.len()) + "\n"))?;
    Ok(())
}
