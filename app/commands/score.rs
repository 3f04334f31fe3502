//! `uniworld score`: the PDM score (NAVSIM v1.1) of one 8-waypoint trajectory on a scene.

use anyhow::Result;
use std::path::PathBuf;
use uniworld_model::eval::{expert_waypoints, read_trajectory, score_report};
use uniworld_model::world::io;

#[derive(clap::Args)]
pub struct Args {
    /// Scene folder (see README: scene format).
    #[arg(long)]
    pub scene: PathBuf,
    /// Trajectory JSON: {"waypoints": [[x, y, heading] x 8]} in the ego rear-axle frame at t.
    #[arg(long, required_unless_present = "expert", conflicts_with = "expert")]
    pub trajectory: Option<PathBuf>,
    /// Score the scene's own expert waypoints instead.
    #[arg(long)]
    pub expert: bool,
    /// Print one JSON object: pdms and nc, dac, ttc, ep, comfort, ddc.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let meta = io::read_meta(&a.scene)?;
    let waypoints = match (&a.trajectory, a.expert) {
        (Some(t), false) => read_trajectory(t)?,
        _ => expert_waypoints(&meta),
    };
    crate::output::print(&score_report(&meta, &waypoints, a.json))?;
    Ok(())
}
