//! A recording session: the model steps on its own thread and sends events over a bounded
//! channel; the recorder thread logs them. Output goes to `<out>.partial` and is renamed to
//! `<out>` only once the recording is complete and flushed.

use crate::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use crate::pipeline::{self, Prepared, Provenance};
use uniworld_model::depth::DepthMode;
use crate::recorder::{self, RecordMsg, Setup, StepRecord};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use uniworld_model::vla::rollout::RolloutOptions;
use uniworld_model::vla::{Config, UniWorldVla};
use uniworld_model::world::scene::Scene;

/// Set by Ctrl-C: finish the current pair, flush, close a valid file.
pub static STOP: AtomicBool = AtomicBool::new(false);

/// How the user steps through the rollout.
pub enum Pace {
    /// Run every pair.
    Run,
    /// Call back after each pair; `false` stops.
    Interactive(Box<dyn FnMut(&StepRecord) -> bool + Send>),
}

pub struct SessionSpec<'a> {
    pub scene: Arc<Scene>,
    pub config: Config,
    pub checkpoint: Option<&'a Path>,
    pub seed: u64,
    pub out: PathBuf,
    pub force: bool,
    pub pace: Pace,
    /// Skip recording (benchmarks measure the rollout alone).
    pub record: bool,
    /// Where the scene came from, for the properties.
    pub scene_source: String,
    pub tokenizer: TokenizerChoice,
    pub decode: DecodeContext,
    /// `None` = paper mode when the model has a depth encoder and the scene has depth, else off.
    pub depth: Option<DepthMode>,
}

pub struct SessionResult {
    pub steps: usize,
    pub out: Option<PathBuf>,
    pub rollout_seconds: f64,
    pub bytes: u64,
    pub stopped_early: bool,
}

/// Checks that `out` may be written, before any work is done.
pub fn check_output(out: &Path, force: bool) -> Result<PathBuf> {
    if out.extension().is_none_or(|e| e != "rrd") {
        bail!("{}: the output must end in .rrd", out.display());
    }
    let dir = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if !dir.is_dir() {
        bail!("{}: output folder does not exist", dir.display());
    }
    let probe = dir.join(format!(".uniworld-write-test-{}", std::process::id()));
    std::fs::write(&probe, b"").with_context(|| format!("{}: output folder is not writable", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    if out.exists() && !force {
        bail!("{}: already exists (use --force to overwrite)", out.display());
    }
    Ok(partial_path(out))
}

pub fn partial_path(out: &Path) -> PathBuf {
    let mut p = out.as_os_str().to_owned();
    p.push(".partial");
    PathBuf::from(p)
}

/// The depth mode a session runs: an explicit request must be satisfiable; the default
/// follows what the model and scene offer.
pub fn resolve_depth(requested: Option<DepthMode>, model: &UniWorldVla, scene: &Scene) -> Result<DepthMode> {
    let scene_has_depth = scene.frames.iter().all(|f| !f.depth.is_empty());
    match requested {
        None => Ok(if model.depth_encoder.is_some() && scene_has_depth { DepthMode::Paper } else { DepthMode::Off }),
        Some(DepthMode::Off) => Ok(DepthMode::Off),
        Some(m) if model.depth_encoder.is_none() => bail!("--depth {}: the model has no depth encoder (preset `{}` or its checkpoint lacks `depth_encoder.*`); use --depth off", m.name(), model.config.name),
        Some(m) => Ok(m),
    }
}

fn depth_note(mode: DepthMode) -> String {
    match mode {
        DepthMode::Off => "off: no depth input".into(),
        DepthMode::Paper => "paper: CDE depth tokens of the two context frames fused by cross-attention into the context embeddings fed to the LLM (context stage)".into(),
        DepthMode::UpstreamRelease => "upstream-release: fusion computed and discarded as the released inference does; tokens and waypoints equal depth off".into(),
    }
}

fn properties(spec: &SessionSpec, prov: &Provenance, codec: &FrameCodec, depth: DepthMode) -> Vec<(String, String)> {
    let (tokenizer, decoding) = codec.describe();
    vec![
        ("checkpoint".into(), prov.checkpoint.clone()),
        ("checkpoint_sha256".into(), prov.sha256.clone()),
        ("weights".into(), if prov.random_init { "RANDOM (untrained) weights: frames and waypoints are noise".into() } else { "checkpoint".into() }),
        ("config".into(), serde_json::to_string(&spec.config).unwrap_or_default()),
        ("seed".into(), spec.seed.to_string()),
        ("scheme".into(), "E (2 Hz aligned interleaving)".into()),
        ("depth_mode".into(), depth_note(depth)),
        ("frame_decoding".into(), decoding),
        ("tokenizer".into(), tokenizer),
        ("scene".into(), spec.scene_source.clone()),
        ("uniworld_version".into(), env!("CARGO_PKG_VERSION").into()),
        ("rerun_version".into(), "0.36".into()),
    ]
}

/// Runs one rollout of `spec.scene`, recording it unless `spec.record` is false.
pub fn run(mut spec: SessionSpec) -> Result<SessionResult> {
    let partial = if spec.record { Some(check_output(&spec.out, spec.force)?) } else { None };
    let (model, prov) = pipeline::load(&spec.config, spec.checkpoint, spec.seed, candle_core::DType::F32)?;
    let depth = resolve_depth(spec.depth, &model, &spec.scene)?;
    let mut codec = FrameCodec::load(&spec.tokenizer, &spec.config, spec.seed, spec.decode)?;
    let prepared = pipeline::prepare(&spec.scene, &spec.config, &mut codec, depth)?;
    let result = (|| -> Result<SessionResult> {
        let rec = match &partial {
            Some(p) => Some(
                rerun::RecordingStreamBuilder::new("uniworld")
                    .recording_id(format!("uniworld-{}-{}", spec.scene.meta.name, spec.seed))
                    .with_blueprint(recorder::blueprint())
                    .save(p)
                    .with_context(|| format!("{}: cannot create recording", p.display()))?,
            ),
            None => None,
        };
        let (tx, rx) = crossbeam_channel::bounded::<RecordMsg>(4);
        let recorder_thread = rec.clone().map(|rec| std::thread::spawn(move || recorder::run(&rec, rx)));
        if let Some(rec) = &rec {
            rec.send_recording_name(format!("uniworld {} seed {}", spec.scene.meta.name, spec.seed))?;
        }
        let setup = Setup {
            scene: spec.scene.clone(),
            segments: prepared.sequence.segments.clone(),
            prefix_len: prepared.sequence.prefix_len(),
            properties: properties(&spec, &prov, &codec, depth),
            dynamic_grid: spec.config.layout.dynamic_grid,
            current_codes: prepared.history.current_dynamic.clone(),
            dynamic_frames: prepared.dynamic_frames.clone(),
        };
        let send = |m: RecordMsg| if spec.record { tx.send(m).map_err(|_| anyhow::anyhow!("recorder stopped")) } else { Ok(()) };
        send(RecordMsg::Setup(Box::new(setup)))?;
        let t0 = std::time::Instant::now();
        let (steps, stopped) = step_loop(&model, &spec.scene, &prepared, &mut codec, depth, &mut spec.pace, &send)?;
        let rollout_seconds = t0.elapsed().as_secs_f64();
        let note = if stopped { format!("stopped after {steps} of {} pairs", spec.config.layout.actions) } else { format!("rollout complete: {steps} pairs") };
        send(RecordMsg::Finished { note })?;
        drop(tx);
        if let Some(h) = recorder_thread {
            h.join().map_err(|_| anyhow::anyhow!("recorder thread panicked"))??;
        }
        if let Some(rec) = rec {
            rec.flush_blocking().map_err(|e| anyhow::anyhow!("flushing the recording: {e}"))?;
            drop(rec);
        }
        Ok(SessionResult { steps, out: None, rollout_seconds, bytes: 0, stopped_early: stopped })
    })();
    match (result, partial) {
        (Ok(mut r), Some(p)) => {
            std::fs::rename(&p, &spec.out).with_context(|| format!("renaming {} to {}", p.display(), spec.out.display()))?;
            r.bytes = std::fs::metadata(&spec.out).map(|m| m.len()).unwrap_or(0);
            r.out = Some(spec.out.clone());
            Ok(r)
        }
        (Ok(r), None) => Ok(r),
        (Err(e), p) => {
            if let Some(p) = p {
                let _ = std::fs::remove_file(&p);
            }
            Err(e)
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn step_loop(model: &UniWorldVla, scene: &Scene, prep: &Prepared, codec: &mut FrameCodec, depth: DepthMode, pace: &mut Pace, send: &dyn Fn(RecordMsg) -> Result<()>) -> Result<(usize, bool)> {
    let cfg = &model.config;
    let opts = RolloutOptions { capture_attention: true, ..Default::default() };
    let mut roll = pipeline::start_rollout(model, prep, depth, opts)?;
    let t = cfg.tokens();
    let now = scene.meta.current_frame;
    let mut prev_codes = prep.history.current_dynamic.clone();
    let mut steps = 0;
    while !roll.is_done() {
        if STOP.load(Ordering::SeqCst) {
            return Ok((steps, true));
        }
        let out = roll.step()?;
        let k = out.step;
        let codes: Vec<u32> = out.frame_ids[0][1..out.frame_ids[0].len() - 1].iter().map(|&id| t.dynamic_code(id)).collect();
        let changed: Vec<bool> = codes.iter().zip(&prev_codes).map(|(a, b)| a != b).collect();
        let decode_start = std::time::Instant::now();
        let predicted = codec.decode(scene, k, &codes, cfg)?;
        let decode_time = decode_start.elapsed();
        let ground_truth = prep.dynamic_frames[now + 5 * k].rgb.clone();
        let gt_w = scene.meta.waypoints[k - 1];
        let wp = out.waypoints[0];
        let l2 = ((wp[0] as f64 - gt_w.x).powi(2) + (wp[1] as f64 - gt_w.y).powi(2)).sqrt();
        let attention_groups = out.attention.as_ref().map(|a| recorder::attention_by_group(a, &prep.sequence.segments, prep.sequence.prefix_len())).unwrap_or_default();
        let rec = StepRecord { psnr: recorder::psnr(&predicted, &ground_truth), decode_time, predicted, ground_truth, codes: codes.clone(), changed, gt_waypoint: gt_w, l2, attention_groups, out };
        prev_codes = codes;
        steps += 1;
        let go_on = match pace {
            Pace::Run => true,
            Pace::Interactive(f) => f(&rec),
        };
        send(RecordMsg::Step(Box::new(rec)))?;
        if !go_on {
            return Ok((steps, steps < cfg.layout.actions));
        }
    }
    Ok((steps, false))
}
