//! `uniworld`: run, step through and record Uni-World VLA rollouts.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use std::io::BufRead;
use std::path::PathBuf;
use std::sync::Arc;
use uniworld::session::{self, Pace, SessionSpec};
use uniworld_model::depth::DepthMode;
use uniworld_model::vla::Config;
use uniworld_model::world::{self, io};

#[derive(Parser)]
#[command(name = "uniworld", version, about = "Uni-World VLA in Rust: step the interleaved frame-action rollout and record it to Rerun (.rrd)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args, Clone)]
struct ModelArgs {
    /// Model preset: uniworld_vla (the released 1.3 B model), small, tiny.
    #[arg(long, default_value = "small")]
    preset: String,
    /// Model config JSON (overrides --preset).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Checkpoint (.safetensors or PyTorch .bin, upstream key names). Without it: random weights.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Seed for random weights and the synthetic scene.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frame tokenizer: `placeholder` (no MagVIT weights), `random[:PRESET]` (MagVIT-v2 with
    /// random weights; presets small, released) or a MagVIT-v2 .safetensors file.
    #[arg(long, default_value = "placeholder")]
    tokenizer: uniworld::codec::TokenizerChoice,
    /// Which context pair decodes predicted frames: upstream-eval (ground-truth future pairs,
    /// as upstream's evaluation) or causal (only the observed pair).
    #[arg(long, value_enum, default_value = "upstream-eval")]
    decode_context: uniworld::codec::DecodeContext,
    /// Depth: auto (paper when the model has a depth encoder and the scene has depth maps),
    /// paper (fused context embeddings feed the LLM), upstream-release (fusion computed and
    /// discarded, as released), off.
    #[arg(long, value_enum, default_value = "auto")]
    depth: DepthArg,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum DepthArg {
    Auto,
    Paper,
    UpstreamRelease,
    Off,
}

impl DepthArg {
    fn mode(self) -> Option<DepthMode> {
        match self {
            DepthArg::Auto => None,
            DepthArg::Paper => Some(DepthMode::Paper),
            DepthArg::UpstreamRelease => Some(DepthMode::UpstreamRelease),
            DepthArg::Off => Some(DepthMode::Off),
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Roll out the model on an in-memory synthetic scene and record it (default: recordings/demo.rrd).
    Demo {
        #[command(flatten)]
        model: ModelArgs,
        #[arg(long, default_value = "recordings/demo.rrd")]
        out: PathBuf,
        /// Overwrite an existing output file.
        #[arg(long)]
        force: bool,
    },
    /// Roll out on a scene folder (see README: scene format) and record it.
    Record {
        #[arg(long)]
        scene: PathBuf,
        #[command(flatten)]
        model: ModelArgs,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        force: bool,
    },
    /// Step through a rollout one frame-action pair at a time: Enter = next, c = run to the end,
    /// q = stop and keep the file. Works with stdin closed (runs to the end).
    Step {
        /// Scene folder; without it, the synthetic scene of --seed.
        #[arg(long)]
        scene: Option<PathBuf>,
        #[command(flatten)]
        model: ModelArgs,
        #[arg(long, default_value = "recordings/step.rrd")]
        out: PathBuf,
        #[arg(long)]
        force: bool,
    },
    /// Write synthetic scenes to disk (and optionally a contact sheet PNG per scene).
    Synth {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 1)]
        count: u64,
        #[arg(long)]
        out: PathBuf,
        /// Also write SCENE/contact_sheet.png (frames, depth, BEV).
        #[arg(long)]
        sheet: bool,
    },
    /// Check golden fixtures from the upstream code (../shared/fixtures/parity format).
    Parity {
        dir: PathBuf,
        /// Comma-separated kinds: backbone, mask, losses, tokenizer, depth.
        #[arg(long, value_delimiter = ',')]
        only: Option<Vec<String>>,
    },
    /// Time prefill, frame and action passes (random weights), with and without the KV cache.
    Bench {
        #[arg(long, default_value = "small")]
        preset: String,
        /// Frame-action pairs to time with the KV cache.
        #[arg(long, default_value_t = 8)]
        steps: usize,
        /// Pairs to time by full recompute (0 = skip).
        #[arg(long, default_value_t = 2)]
        no_cache_steps: usize,
        /// Time the MagVIT-v2 tokenizer of this preset (small, released) instead of the backbone.
        #[arg(long)]
        tokenizer: Option<String>,
        /// Repetitions per tokenizer timing (median reported).
        #[arg(long, default_value_t = 3)]
        reps: usize,
    },
    /// Checkpoint tools.
    Checkpoint {
        #[command(subcommand)]
        action: CheckpointCmd,
    },
}

#[derive(Subcommand)]
enum CheckpointCmd {
    /// List tensors grouped by module and say which presets the file matches.
    Inspect { file: PathBuf },
}

fn config_of(m: &ModelArgs) -> Result<Config> {
    match &m.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            Config::from_json(&text).with_context(|| format!("{}: not a model config", p.display()))
        }
        None => Config::preset(&m.preset).ok_or_else(|| anyhow::anyhow!("unknown preset `{}` (known: {:?})", m.preset, Config::PRESETS)),
    }
}

fn print_step(r: &uniworld::recorder::StepRecord) {
    let w = r.out.waypoints[0];
    println!(
        "pair {}/8  t+{:.1}s  waypoint ({:6.2}, {:6.2}, {:6.3})  GT ({:6.2}, {:6.2})  L2 {:5.2} m  PSNR {:5.1} dB  codes changed {:2}/{}  frame {:6.1} ms  action {:6.1} ms",
        r.out.step,
        0.5 * r.out.step as f64,
        w[0], w[1], w[2], r.gt_waypoint.x, r.gt_waypoint.y, r.l2, r.psnr,
        r.changed.iter().filter(|&&c| c).count(), r.changed.len(),
        r.out.frame_pass.as_secs_f64() * 1e3, r.out.action_pass.as_secs_f64() * 1e3
    );
}

fn run_session(scene: world::Scene, source: String, model: &ModelArgs, out: PathBuf, force: bool, pace: Pace) -> Result<()> {
    let config = config_of(model)?;
    let spec = SessionSpec { scene: Arc::new(scene), config, checkpoint: model.checkpoint.as_deref(), seed: model.seed, out, force, pace, record: true, scene_source: source, tokenizer: model.tokenizer.clone(), decode: model.decode_context, depth: model.depth.mode() };
    let r = session::run(spec)?;
    let out = r.out.expect("recording written");
    println!(
        "wrote {} ({} pairs{}, {:.1} KiB, rollout {:.2} s)",
        out.display(), r.steps, if r.stopped_early { ", stopped early" } else { "" }, r.bytes as f64 / 1024.0, r.rollout_seconds
    );
    Ok(())
}

fn main() -> Result<()> {
    tracing_subscriber::fmt().with_env_filter(tracing_subscriber::EnvFilter::from_default_env()).with_writer(std::io::stderr).init();
    ctrlc::set_handler(|| session::STOP.store(true, std::sync::atomic::Ordering::SeqCst)).context("installing the Ctrl-C handler")?;
    let cli = Cli::parse();
    match cli.command {
        Command::Demo { model, out, force } => {
            let scene = world::generate(model.seed);
            let source = format!("synthetic seed {} (in memory)", model.seed);
            run_session(scene, source, &model, out, force, Pace::Run)
        }
        Command::Record { scene, model, out, force } => {
            let s = io::read_scene(&scene)?;
            run_session(s, scene.display().to_string(), &model, out, force, Pace::Run)
        }
        Command::Step { scene, model, out, force } => {
            let (s, source) = match &scene {
                Some(p) => (io::read_scene(p)?, p.display().to_string()),
                None => (world::generate(model.seed), format!("synthetic seed {} (in memory)", model.seed)),
            };
            let mut run_to_end = false;
            let pace = Pace::Interactive(Box::new(move |r| {
                print_step(r);
                if run_to_end || r.out.step == 8 {
                    return true;
                }
                eprint!("[Enter] next pair, [c] run to the end, [q] stop and keep the file > ");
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
            run_session(s, source, &model, out, force, pace)
        }
        Command::Synth { seed, count, out, sheet } => {
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            for s in seed..seed + count {
                let scene = world::generate(s);
                let dir = out.join(&scene.meta.name);
                io::write_scene(&scene, &dir)?;
                if sheet {
                    let p = dir.join("contact_sheet.png");
                    world::sheet::contact_sheet(&scene).save(&p).with_context(|| format!("writing {}", p.display()))?;
                }
                println!("{}  maneuver {:?}  command {}  agents {}", dir.display(), scene.meta.maneuver, scene.meta.ego_status.driving_command.name(), scene.meta.agents.len());
            }
            Ok(())
        }
        Command::Parity { dir, only } => {
            let reports = uniworld_model::parity::run_dir(&dir, only.as_deref())?;
            print!("{}", uniworld_model::parity::format_reports(&reports));
            let failed = reports.iter().filter(|r| !r.passed()).count();
            if failed > 0 {
                bail!("{failed} of {} fixtures failed", reports.len());
            }
            println!("{} fixtures passed", reports.len());
            Ok(())
        }
        Command::Bench { tokenizer: Some(t), reps, .. } => {
            print!("{}", uniworld::bench_tokenizer::run(&t, reps)?);
            Ok(())
        }
        Command::Bench { preset, steps, no_cache_steps, tokenizer: None, .. } => {
            let cfg = Config::preset(&preset).ok_or_else(|| anyhow::anyhow!("unknown preset `{preset}` (known: {:?})", Config::PRESETS))?;
            print!("{}", uniworld::bench::run(&cfg, steps, no_cache_steps)?);
            Ok(())
        }
        Command::Checkpoint { action: CheckpointCmd::Inspect { file } } => {
            print!("{}", uniworld_model::vla::checkpoint::inspect(&file)?);
            Ok(())
        }
    }
}
