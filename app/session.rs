//! A recording session: the model steps on its own thread and sends events over a bounded
//! channel; the recorder thread logs them. Output goes to `<out>.partial` and is renamed to
//! `<out>` only once the recording is complete and flushed.

use crate::pipeline::{self, Prepared, Provenance};
use crate::recorder::{self, RecordMsg, Setup, StepRecord};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use uniworld_model::vla::rollout::{Rollout, RolloutOptions};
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

fn properties(spec: &SessionSpec, prov: &Provenance, prepared: &Prepared) -> Vec<(String, String)> {
    vec![
        ("checkpoint".into(), prov.checkpoint.clone()),
        ("checkpoint_sha256".into(), prov.sha256.clone()),
        ("weights".into(), if prov.random_init { "RANDOM (untrained) weights: frames and waypoints are noise".into() } else { "checkpoint".into() }),
        ("config".into(), serde_json::to_string(&spec.config).unwrap_or_default()),
        ("seed".into(), spec.seed.to_string()),
        ("scheme".into(), "E (2 Hz aligned interleaving)".into()),
        ("depth_mode".into(), "off (depth fusion not yet implemented)".into()),
        ("frame_decoding".into(), "predicted codes painted with the mean colour of history patches with that code".into()),
        ("tokenizer".into(), prepared.tokenizer.into()),
        ("scene".into(), spec.scene_source.clone()),
        ("uniworld_version".into(), env!("CARGO_PKG_VERSION").into()),
        ("rerun_version".into(), "0.36".into()),
    ]
}

/// Runs one rollout of `spec.scene`, recording it unless `spec.record` is false.
pub fn run(mut spec: SessionSpec) -> Result<SessionResult> {
    let partial = if spec.record { Some(check_output(&spec.out, spec.force)?) } else { None };
    let (model, prov) = pipeline::load(&spec.config, spec.checkpoint, spec.seed, candle_core::DType::F32)?;
    let prepared = pipeline::prepare(&spec.scene, &spec.config)?;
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
            properties: properties(&spec, &prov, &prepared),
            dynamic_grid: spec.config.layout.dynamic_grid,
            current_codes: prepared.history_codes[spec.scene.meta.current_frame].codes.clone(),
        };
        let send = |m: RecordMsg| if spec.record { tx.send(m).map_err(|_| anyhow::anyhow!("recorder stopped")) } else { Ok(()) };
        send(RecordMsg::Setup(Box::new(setup)))?;
        let t0 = std::time::Instant::now();
        let (steps, stopped) = step_loop(&model, &spec.scene, &prepared, &mut spec.pace, &send)?;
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

fn step_loop(model: &UniWorldVla, scene: &Scene, prep: &Prepared, pace: &mut Pace, send: &dyn Fn(RecordMsg) -> Result<()>) -> Result<(usize, bool)> {
    let cfg = &model.config;
    let opts = RolloutOptions { capture_attention: true, ..Default::default() };
    let mut roll = Rollout::prefill(model, &prep.sequence, &prep.ids, &prep.ego, opts)?;
    let t = cfg.tokens();
    let (rows, cols) = cfg.layout.dynamic_grid;
    let (w, h) = uniworld_model::world::scene::DYNAMIC_SIZE;
    let now = scene.meta.current_frame;
    let mut prev_codes = prep.history_codes[now].codes.clone();
    let mut steps = 0;
    while !roll.is_done() {
        if STOP.load(Ordering::SeqCst) {
            return Ok((steps, true));
        }
        let out = roll.step()?;
        let k = out.step;
        let codes: Vec<u32> = out.frame_ids[0][1..out.frame_ids[0].len() - 1].iter().map(|&id| t.dynamic_code(id)).collect();
        let changed: Vec<bool> = codes.iter().zip(&prev_codes).map(|(a, b)| a != b).collect();
        let predicted = prep.code_colors.decode(&codes, rows, cols, w, h);
        let ground_truth = scene.dynamic_frame(now + 5 * k).rgb;
        let gt_w = scene.meta.waypoints[k - 1];
        let wp = out.waypoints[0];
        let l2 = ((wp[0] as f64 - gt_w.x).powi(2) + (wp[1] as f64 - gt_w.y).powi(2)).sqrt();
        let attention_groups = out.attention.as_ref().map(|a| recorder::attention_by_group(a, &prep.sequence.segments, prep.sequence.prefix_len())).unwrap_or_default();
        let rec = StepRecord { psnr: recorder::psnr(&predicted, &ground_truth), predicted, ground_truth, codes: codes.clone(), changed, gt_waypoint: gt_w, l2, attention_groups, out };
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
