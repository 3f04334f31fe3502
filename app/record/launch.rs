//! From the CLI's model arguments to a recording session (demo, record, step, compare).

use super::session::{self, BranchSpec, FrameSource, Pace, SessionSpec};
use crate::cli::{DepthArg, ModelArgs, SessionArgs};
use anyhow::Result;
use std::path::PathBuf;
use std::sync::Arc;
use uniworld_model::pipeline::runner::StepRecord;
use uniworld_model::world::{self, io};

/// A scene folder, or the synthetic scene of `seed`, and how the recording names it.
fn scene_or_synthetic(scene: &Option<PathBuf>, seed: u64) -> Result<(world::Scene, String)> {
    Ok(match scene {
        Some(p) => (io::read_scene(p)?, uniworld_model::files::shareable_name(p)),
        None => (world::generate(seed), format!("synthetic seed {seed} (in memory)")),
    })
}

/// The one branch of a single rollout, at the top level.
pub fn single_branch(model: &ModelArgs) -> Result<Vec<BranchSpec>> {
    Ok(vec![BranchSpec {
        root: String::new(),
        checkpoint: model.checkpoint(model.depth != DepthArg::Off)?,
        depth: model.depth.mode(),
        command: None,
        frames: FrameSource::Imagined,
    }])
}

/// Records the rollout of `branches` on `scene` (a folder; `None`: the synthetic scene of
/// `--seed`) to `out`, and says what it wrote.
pub fn run_session(args: &SessionArgs, out: PathBuf, scene: Option<PathBuf>, pace: Pace, branches: Vec<BranchSpec>) -> Result<()> {
    let model = &args.model;
    model.convs.apply()?;
    let (scene, source) = scene_or_synthetic(&scene, model.seed)?;
    let progress = matches!(pace, Pace::Run);
    let config = model.config()?;
    let prompts = model.prompts(&config)?;
    let spec = SessionSpec {
        scene: Arc::new(scene),
        prompts,
        config,
        seed: model.seed,
        out,
        force: args.force,
        pace,
        record: true,
        scene_source: source,
        tokenizer: model.tokenizer()?,
        decode: model.decode_context,
        frame_decode: model.frame_decode,
        branches,
        live: args.live.live(),
        progress,
    };
    let res = session::run(spec)?;
    let out = res.out.expect("a recording session writes its file");
    crate::output::print(
        &(format!(
            "wrote {} ({} steps{}, {:.1} KiB, rollout {:.2} s)",
            out.display(),
            res.steps,
            if res.stopped_early { ", stopped early" } else { "" },
            res.bytes as f64 / 1024.0,
            res.rollout_seconds
        ) + "\n"),
    )?;
    Ok(())
}

/// One line per step on stdout (`uniworld step`).
pub fn print_step(r: &StepRecord) -> Result<()> {
    let w = r.out.waypoint_at_frame(0);
    crate::output::print(&(format!(
        "step {}/{}  t+{:.1}s  waypoint ({:6.2}, {:6.2}, {:6.3})  GT ({:6.2}, {:6.2})  L2 {:5.2} m  PSNR {:5.1} dB  codes changed {:2}/{}  frame {:6.1} ms  action {:6.1} ms",
        r.out.step,
        r.out.steps_total,
        r.out.frame_tenths as f64 / 10.0,
        w[0],
        w[1],
        w[2],
        r.gt_waypoint.x,
        r.gt_waypoint.y,
        r.l2,
        r.psnr,
        r.changed.iter().filter(|&&c| c).count(),
        r.changed.len(),
        r.out.frame_pass.as_secs_f64() * 1e3,
        r.out.action_pass.as_secs_f64() * 1e3
    ) + "\n"))
}
