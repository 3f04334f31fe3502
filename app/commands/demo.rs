//! `uniworld demo`: roll out the model on an in-memory synthetic scene and record it.

use crate::cli::SessionArgs;
use crate::record::launch::{run_session, single_branch};
use crate::record::Pace;
use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub session: SessionArgs,
    #[arg(long, default_value = "recordings/demo.rrd")]
    pub out: PathBuf,
}

pub fn run(a: Args) -> Result<()> {
    let branches = single_branch(&a.session.model)?;
    run_session(&a.session, a.out, None, Pace::Run, branches)
}
