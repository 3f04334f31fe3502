//! `uniworld step`: step through a rollout one frame-action pair at a time (Enter = next,
//! c = run to the end, q = stop and keep the file); with stdin closed it runs to the end.

use crate::cli::SessionArgs;
use crate::record::launch::{print_step, run_session, single_branch};
use crate::record::Pace;
use anyhow::Result;
use std::io::BufRead;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Scene folder; without it, the synthetic scene of --seed.
    #[arg(long)]
    pub scene: Option<PathBuf>,
    #[command(flatten)]
    pub session: SessionArgs,
    #[arg(long, default_value = "recordings/step.rrd")]
    pub out: PathBuf,
}

pub fn run(a: Args) -> Result<()> {
    let mut run_to_end = false;
    let pace = Pace::Interactive(Box::new(move |r| {
        if let Err(e) = print_step(r) {
            eprintln!("{e:#}");
            return false;
        }
        if run_to_end || r.out.step == r.out.steps_total {
            return true;
        }
        eprint!("[Enter] next step, [c] run to the end, [q] stop and keep the file > ");
        let mut line = String::new();
        match std::io::stdin().lock().read_line(&mut line) {
            Ok(0) | Err(_) => {
                run_to_end = true; // stdin closed: run to the end
                true
            }
            Ok(_) => match line.trim() {
                "q" => false,
                "c" => {
                    run_to_end = true;
                    true
                }
                _ => true,
            },
        }
    }));
    let branches = single_branch(&a.session.model)?;
    run_session(&a.session, a.out, a.scene, pace, branches)
}
