//! `uniworld`: run, step through and record Uni-World VLA rollouts. The work is in the library
//! (`uniworld_model`); this binary parses the command line, hands each subcommand to its file
//! in `commands/`, and records rollouts to Rerun (`record/`).

mod cli;
mod commands;
mod output;
mod perf;
mod progress;
mod record;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use commands::{bench, checkpoint, compare, demo, eval, layout, parity, roundtrip, score, step, synth, train};

#[derive(Parser)]
#[command(
    name = "uniworld",
    version,
    about = "Uni-World VLA in Rust: step the interleaved frame-action rollout and record it to Rerun (.rrd)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Roll out the model on an in-memory synthetic scene and record it (default: recordings/demo.rrd).
    Demo(demo::Args),
    /// Roll out on a scene folder (see README: scene format) and record it.
    Record(commands::record::Args),
    /// Step through a rollout one frame-action pair at a time: Enter = next, c = run to the end,
    /// q = stop and keep the file. Works with stdin closed (runs to the end).
    Step(step::Args),
    /// Two rollouts of one scene side by side in one recording (sibling entity roots), with
    /// per-step divergence. Default: the shipped depth model (depth paper) vs the shipped no-depth
    /// model (depth off), trained alike except for depth; or two checkpoints, depth modes or
    /// commands. Branch A takes the model options; branch B copies A except where --b-* says
    /// otherwise.
    Compare(compare::Args),
    /// Write synthetic scenes to disk (and optionally a contact sheet PNG per scene).
    Synth(synth::Args),
    /// Check golden fixtures from the upstream code (../shared/fixtures/parity) or NAVSIM's PDM
    /// score (../shared/fixtures/pdm).
    Parity(parity::Args),
    /// Time prefill, frame and action passes (random weights), with and without the KV cache.
    Bench(bench::Args),
    /// PDM score (NAVSIM v1.1) of one 8-waypoint trajectory on a scene, every sub-score.
    Score(score::Args),
    /// Evaluate over a scene set: PDMS and sub-scores, L2 at 1/2/3/4 s, PSNR/SSIM per horizon,
    /// Fréchet distance; rows per model and depth mode plus constant-velocity and expert baselines.
    #[command(args_conflicts_with_subcommands = true)]
    Eval {
        #[command(subcommand)]
        merge: Option<eval::Merge>,
        #[command(flatten)]
        args: eval::Args,
    },
    /// Each tokenizer's round trip of held-out future frames (tokenised and decoded as a rollout
    /// does), PSNR/SSIM per horizon beside a copy of frame t: the ceiling on predicted frames.
    Roundtrip(roundtrip::Args),
    /// Train a preset on synthetic scenes (teacher-forced, scheme E unless --scheme, AdamW,
    /// warm-up + cosine, clipping); writes FILE.safetensors (loader key names),
    /// FILE.optim.safetensors and FILE.card.json; --resume continues from them.
    Train(train::Args),
    /// The sequence as the model will see it: segments, positions, prompt ids, prefix and KV
    /// lengths.
    Layout(layout::Args),
    /// Checkpoint tools.
    Checkpoint {
        #[command(subcommand)]
        action: checkpoint::Action,
    },
}

/// Exit status of a run the user stopped before it was done (128 + SIGINT).
const STOPPED: i32 = 130;

/// Keeps large freed buffers in the heap for reuse (glibc): by default every allocation above
/// 32 MiB is a fresh mmap, so each tokenizer activation (58 MB at 128 x 256 x 448) faults in and
/// zeroes ~14 k new pages, and gives them back when dropped — a third of a real-size encode
/// outside the convolutions. What PyTorch's caching allocator does, at the C allocator.
fn keep_large_buffers() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes glibc's allocation thresholds; it is called before any thread.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

fn main() {
    keep_large_buffers();
    if let Err(e) = run() {
        // The whole chain on one line: what failed, then why.
        eprintln!("error: {e:#}");
        let stopped = e.chain().any(|c| matches!(c.downcast_ref(), Some(uniworld_model::error::Error::Cancelled(_))));
        std::process::exit(if stopped { STOPPED } else { 1 });
    }
}

fn run() -> Result<()> {
    // Default: our own info lines (training progress in logs without a terminal); RUST_LOG overrides.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("uniworld=info,uniworld_model=info"));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    ctrlc::set_handler(record::signals::on_ctrl_c).context("installing the Ctrl-C handler")?;
    match Cli::parse().command {
        Command::Demo(a) => demo::run(a),
        Command::Record(a) => commands::record::run(a),
        Command::Step(a) => step::run(a),
        Command::Compare(a) => compare::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Parity(a) => parity::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Score(a) => score::run(a),
        Command::Eval { merge: Some(m), .. } => eval::merge_shards(m),
        Command::Eval { merge: None, args } => eval::run(args),
        Command::Roundtrip(a) => roundtrip::run(a),
        Command::Train(a) => train::run(a),
        Command::Layout(a) => layout::run(a),
        Command::Checkpoint { action } => checkpoint::run(action),
    }
}
