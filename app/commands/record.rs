//! `uniworld record`: roll out on a scene folder (README: scene format) and record it.

use crate::cli::SessionArgs;
use crate::record::launch::{run_session, single_branch};
use crate::record::Pace;
use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    pub scene: PathBuf,
    #[command(flatten)]
    pub session: SessionArgs,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: Args) -> Result<()> {
    let branches = single_branch(&a.session.model)?;
    run_session(&a.session, a.out, Some(a.scene), Pace::Run, branches)
}
