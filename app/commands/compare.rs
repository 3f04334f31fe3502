//! `uniworld compare`: two rollouts of one scene side by side in one recording (sibling entity
//! roots) with per-step divergence. Default: the shipped depth model (depth paper) vs the
//! shipped no-depth model (depth off), trained alike except for depth; or two checkpoints, depth
//! modes or commands.

use crate::cli::{CheckpointArg, CommandArg, DepthArg, ModelArgs, SessionArgs};
use crate::record::launch::run_session;
use crate::record::{BranchSpec, FrameSource, Pace};
use anyhow::{bail, Result};
use clap::ValueEnum;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Scene folder; without it, the synthetic scene of --seed.
    #[arg(long)]
    pub scene: Option<PathBuf>,
    #[command(flatten)]
    pub session: SessionArgs,
    /// Branch B's checkpoint.
    #[arg(long)]
    pub b_checkpoint: Option<CheckpointArg>,
    /// Branch B's depth mode.
    #[arg(long, value_enum)]
    pub b_depth: Option<DepthArg>,
    /// Override branch A's driving command.
    #[arg(long, value_enum)]
    pub a_command: Option<CommandArg>,
    /// Override branch B's driving command.
    #[arg(long, value_enum)]
    pub b_command: Option<CommandArg>,
    /// What branch B's action queries see in the frame slots: the frames it imagines, the
    /// tokenised ground truth (teacher-forced), or nothing (`blank`: the slots are hidden from
    /// them) — how much the imagined future steers the plan.
    #[arg(long, value_enum)]
    pub b_frames: Option<BFrames>,
    #[arg(long, default_value = "recordings/compare.rrd")]
    pub out: PathBuf,
}

#[derive(Clone, Copy, PartialEq, Eq, Debug, ValueEnum)]
pub enum BFrames {
    Imagined,
    GroundTruth,
    Blank,
}

impl BFrames {
    fn source(self) -> FrameSource {
        match self {
            BFrames::Imagined => FrameSource::Imagined,
            BFrames::GroundTruth => FrameSource::GroundTruth,
            BFrames::Blank => FrameSource::Blank,
        }
    }
}

pub fn run(a: Args) -> Result<()> {
    let mut branches = branches(&a.session.model, a.b_checkpoint, a.b_depth, a.a_command, a.b_command, a.b_frames)?;
    if let Some(f) = a.b_frames {
        branches[1].frames = f.source();
    }
    run_session(&a.session, a.out, a.scene, Pace::Run, branches)
}

/// Branch roots named for what differs, e.g. `depth_paper` / `depth_off`.
fn branches(
    model: &ModelArgs,
    b_checkpoint: Option<CheckpointArg>,
    b_depth: Option<DepthArg>,
    a_command: Option<CommandArg>,
    b_command: Option<CommandArg>,
    b_frames: Option<BFrames>,
) -> Result<Vec<BranchSpec>> {
    let frames_differ = b_frames.is_some_and(|f| f != BFrames::Imagined);
    let untouched = b_checkpoint.is_none() && b_depth.is_none() && a_command.is_none() && b_command.is_none() && !frames_differ;
    // Default comparison: depth (paper) vs no depth.
    let (a_depth, b_depth) = if untouched { (DepthArg::Paper, DepthArg::Off) } else { (model.depth, b_depth.unwrap_or(model.depth)) };
    let a_ckpt = model.checkpoint(a_depth != DepthArg::Off)?;
    // Branch B: its own checkpoint, else (by default) the shipped model matching its depth
    // setting (the no-depth model for depth off), else A's.
    let b_ckpt = match (&b_checkpoint, &model.checkpoint) {
        (Some(CheckpointArg::Random), _) => None,
        (Some(CheckpointArg::File(p)), _) => Some(p.clone()),
        // Default: the shipped model matching B's depth setting (no-depth model for depth off).
        (None, None) => model.checkpoint(b_depth != DepthArg::Off)?,
        (None, Some(_)) => a_ckpt.clone(),
    };
    let mut names = (Vec::new(), Vec::new());
    if a_depth != b_depth {
        let n = |d: DepthArg| format!("depth_{}", d.to_possible_value().map(|v| v.get_name().replace('-', "_")).unwrap_or_default());
        names.0.push(n(a_depth));
        names.1.push(n(b_depth));
    }
    // The default pair differs in checkpoint too, but its roots are named for depth alone (each
    // branch's checkpoint is in its properties).
    if a_ckpt != b_ckpt && !untouched {
        let n = |c: &Option<PathBuf>| {
            c.as_ref()
                .and_then(|p| p.file_stem())
                .map(|s| s.to_string_lossy().replace(|c: char| !c.is_ascii_alphanumeric(), "_"))
                .unwrap_or_else(|| "random".into())
        };
        names.0.push(format!("ckpt_{}", n(&a_ckpt)));
        names.1.push(format!("ckpt_{}", n(&b_ckpt)));
    }
    if a_command != b_command {
        let n = |c: Option<CommandArg>| {
            format!("command_{}", c.and_then(|c| c.to_possible_value()).map(|v| v.get_name().to_string()).unwrap_or_else(|| "scene".into()))
        };
        names.0.push(n(a_command));
        names.1.push(n(b_command));
    }
    if let Some(f) = b_frames.filter(|_| frames_differ) {
        names.0.push("frames_imagined".into());
        names.1.push(if f == BFrames::Blank { "frames_blank" } else { "frames_ground_truth" }.into());
    }
    let (mut a, mut b) = (names.0.join("+"), names.1.join("+"));
    if a.is_empty() {
        bail!("compare: branch B is identical to branch A; give --b-checkpoint, --b-depth, --b-frames ground-truth|blank or a --a-/--b-command that differs");
    }
    if a == b {
        (a, b) = (format!("a_{a}"), format!("b_{b}"));
    }
    Ok(vec![
        BranchSpec {
            root: a,
            checkpoint: a_ckpt,
            depth: a_depth.mode(),
            command: a_command.map(CommandArg::command),
            frames: FrameSource::Imagined,
        },
        BranchSpec {
            root: b,
            checkpoint: b_ckpt,
            depth: b_depth.mode(),
            command: b_command.map(CommandArg::command),
            frames: FrameSource::Imagined,
        },
    ])
}
