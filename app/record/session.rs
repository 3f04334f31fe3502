//! A recording session: the model steps on this thread and sends events over a bounded
//! channel; the recorder thread logs them. Output goes to `<out>.partial` and is renamed to
//! `<out>` only once the recording is complete and flushed. A session runs one branch, or
//! several in lockstep (`compare`), each under its own entity root.

use super::recorder::{self, Divergence, RecordMsg, Setup};
use super::signals::{finished, stopped, unfinished, wait_for_ctrl_c_after};
use super::sinks::{check_live, lower_thread_priority, open_stream, Live, FLUSH_TIMEOUT};
use crate::output::check_output;
use anyhow::{bail, Context, Result};
use std::path::PathBuf;
use std::sync::Arc;
use uniworld_model::depth::DepthMode;
use uniworld_model::pipeline::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use uniworld_model::pipeline::load::{self, FrameDecodeChoice, Provenance};
use uniworld_model::pipeline::prepare::{ground_truth_slot_codes, prepare_with, Prepared};
pub use uniworld_model::pipeline::runner::FrameSource;
use uniworld_model::pipeline::runner::{Runner, StepRecord};
use uniworld_model::vla::prompts::Prompts;
use uniworld_model::vla::rollout::{FrameDecode, RolloutOptions};
use uniworld_model::vla::{Config, UniWorldVla};
use uniworld_model::world::scene::{Command, Scene};

/// How the user steps through the rollout.
pub enum Pace {
    /// Run every pair.
    Run,
    /// Call back after each pair (first branch's record); `false` stops.
    Interactive(Box<dyn FnMut(&StepRecord) -> bool + Send>),
}

/// One rollout of the session: which weights, which depth mode, which command.
#[derive(Debug, Clone, Default)]
pub struct BranchSpec {
    /// Entity root of this branch ("" = the top level, for single rollouts).
    pub root: String,
    pub checkpoint: Option<PathBuf>,
    /// `None` = paper when the model has a depth encoder and the scene has depth, else off.
    pub depth: Option<DepthMode>,
    /// Overrides the scene's driving command in the ego feature.
    pub command: Option<Command>,
    /// What fills the frame slots after the current frame (`compare --b-frames`).
    pub frames: FrameSource,
}

pub struct SessionSpec {
    pub scene: Arc<Scene>,
    pub config: Config,
    /// Prompt ids other than the preset's own (`--text-tokenizer`).
    pub prompts: Option<Prompts>,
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
    pub frame_decode: FrameDecodeChoice,
    pub branches: Vec<BranchSpec>,
    pub live: Live,
    /// Show a progress bar on stderr.
    pub progress: bool,
}

pub struct SessionResult {
    pub steps: usize,
    pub out: Option<PathBuf>,
    pub rollout_seconds: f64,
    /// CPU time of the whole process (every thread) during the rollout.
    pub rollout_cpu_seconds: f64,
    pub bytes: u64,
    pub stopped_early: bool,
}

/// User + system CPU time of this process so far, every thread (NaN where getrusage fails).
pub fn process_cpu_seconds() -> f64 {
    // SAFETY: getrusage only writes the struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return f64::NAN;
    }
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    secs(u.ru_utime) + secs(u.ru_stime)
}

/// The depth mode a branch runs: an explicit request must be satisfiable; the default
/// follows what the model and scene offer.
pub fn resolve_depth(requested: Option<DepthMode>, model: &UniWorldVla, scene: &Scene) -> Result<DepthMode> {
    let scene_has_depth = scene.frames.iter().all(|f| !f.depth.is_empty());
    match requested {
        None => Ok(if model.depth_encoder.is_some() && scene_has_depth { DepthMode::Paper } else { DepthMode::Off }),
        Some(DepthMode::Off) => Ok(DepthMode::Off),
        Some(m) if model.depth_encoder.is_none() => bail!(
            "--depth {}: the model has no depth encoder (preset `{}` or its checkpoint lacks `depth_encoder.*`); use --depth off",
            m.name(),
            model.config.name
        ),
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

/// A branch ready to roll out.
struct Branch {
    spec: BranchSpec,
    model: Arc<UniWorldVla>,
    prov: Provenance,
    depth: DepthMode,
    frame_decode: FrameDecode,
    prepared: Prepared,
    /// The ground-truth slot codes fed instead of the imagined frames (FrameSource::GroundTruth).
    given_slots: Option<Vec<Vec<u32>>>,
}

impl Branch {
    fn properties(&self, spec: &SessionSpec, codec: &FrameCodec) -> Vec<(String, String)> {
        let (tokenizer, decoding) = codec.describe();
        let p = |k: &str| if self.spec.root.is_empty() { k.to_string() } else { format!("{}.{k}", self.spec.root) };
        let command = self
            .spec
            .command
            .map(|c| format!("{c:?} (overridden)"))
            .unwrap_or_else(|| format!("{:?} (scene)", spec.scene.meta.ego_status.driving_command));
        let mut v = vec![
            (p("checkpoint"), self.prov.checkpoint.clone()),
            (p("checkpoint_sha256"), self.prov.sha256.clone()),
            (
                p("weights"),
                if self.prov.random_init {
                    "RANDOM (untrained) weights: frames and waypoints are noise".into()
                } else {
                    "checkpoint".into()
                },
            ),
            (p("depth_mode"), depth_note(self.depth)),
            (p("frame_codes"), self.frame_decode.describe()),
            (p("frame_source"), self.spec.frames.describe().into()),
            (p("driving_command"), command),
            (p("prompt_ids"), self.prepared.prompts.clone()),
            (p("scheme"), {
                let sc = self.model.config.scheme;
                format!("{sc} ({}): {}", sc.paper_name(), sc.reading())
            }),
        ];
        if self.spec.root.is_empty() || spec.branches.first().is_some_and(|b| b.root == self.spec.root) {
            v.extend([
                ("config".into(), serde_json::to_string(&spec.config).unwrap_or_default()),
                ("seed".into(), spec.seed.to_string()),
                ("frame_decoding".into(), decoding),
                ("tokenizer".into(), tokenizer),
                ("tokenizer_convs".into(), uniworld_model::kernels::conv::precision().into()),
                ("scene".into(), spec.scene_source.clone()),
                ("scene_format_version".into(), spec.scene.meta.format_version.to_string()),
                (
                    "scene_provenance".into(),
                    spec.scene.provenance.as_ref().map(|p| p.summary()).unwrap_or_else(|| "none (no provenance.json)".into()),
                ),
                (
                    "pdm_reference".into(),
                    if spec.scene.meta.pdm_closed_trajectory.is_some() {
                        "cached pdm_closed_trajectory (scene)"
                    } else {
                        "computed PDM-Closed"
                    }
                    .into(),
                ),
                ("uniworld_version".into(), env!("CARGO_PKG_VERSION").into()),
                ("rerun_version".into(), "0.36".into()),
            ]);
        }
        v
    }
}

/// Runs the session's branches of `spec.scene`, recording them unless `spec.record` is false.
pub fn run(mut spec: SessionSpec) -> Result<SessionResult> {
    if spec.branches.is_empty() {
        bail!("a session needs at least one branch");
    }
    let partial = if spec.record { Some(check_output(&spec.out, spec.force)?) } else { None };
    if spec.record {
        spec.live = check_live(&spec.live)?;
    }
    if let Some(p) = &partial {
        unfinished(p);
    }
    let mut codec = FrameCodec::load(&spec.tokenizer, &spec.config, spec.seed, spec.decode)?;
    let mut branches: Vec<Branch> = Vec::new();
    let mut shared: Option<Prepared> = None;
    for b in &spec.branches {
        // Branches with the same checkpoint share one model.
        let loaded = branches.iter().find(|o| o.spec.checkpoint == b.checkpoint).map(|o| (o.model.clone(), o.prov.clone()));
        let (model, prov) = match loaded {
            Some(m) => m,
            None => {
                let (m, p) = load::load(&spec.config, b.checkpoint.as_deref(), spec.seed, candle_core::DType::F32)?;
                (Arc::new(m), p)
            }
        };
        let depth = resolve_depth(b.depth, &model, &spec.scene)?;
        let base = match &shared {
            Some(p) if depth.needs_depth() == p.context_depth.is_some() && p.scheme == model.config.scheme => p.clone(),
            _ => {
                let prompts = spec.prompts.clone().unwrap_or_else(|| Prompts::for_config(&model.config));
                prepare_with(&spec.scene, &model.config, &prompts, &mut codec, depth)?
            }
        };
        shared.get_or_insert_with(|| base.clone());
        let prepared = match b.command {
            Some(c) => base.with_command(c)?,
            None => base,
        };
        let frame_decode = load::frame_decode(spec.frame_decode, b.checkpoint.as_deref())?;
        let given_slots = match b.frames {
            FrameSource::Imagined | FrameSource::Blank => None,
            FrameSource::GroundTruth => Some(ground_truth_slot_codes(&spec.scene, &model.config, &mut codec, &prepared)?),
        };
        branches.push(Branch { spec: b.clone(), model, prov, depth, frame_decode, prepared, given_slots });
    }
    let roots: Vec<String> = branches.iter().map(|b| b.spec.root.clone()).collect();
    let result = (|| -> Result<(SessionResult, Option<rerun::RecordingStream>)> {
        // Room for a whole rollout's messages (setup, phases, steps, divergences: ~3 per step),
        // so the model never waits on the lower-priority recorder while it has cores to use;
        // still bounded: a step is at most a few MB (two frames and the captured attention).
        let (tx, rx) = crossbeam_channel::bounded::<RecordMsg>(32);
        // The recorder thread opens the stream itself at a lower CPU priority, so that it and
        // the SDK threads it spawns (batcher, file sink) yield the cores to the model.
        let recorder_thread = match &partial {
            Some(p) => {
                let (opened_tx, opened_rx) = crossbeam_channel::bounded::<Result<()>>(1);
                let (partial, live, blueprint) = (p.clone(), spec.live.clone(), super::blueprint::blueprint(&roots));
                let serving = live.serve.is_some();
                let (id, name) = (
                    format!("uniworld-{}-{}", spec.scene.meta.name, spec.seed),
                    format!("uniworld {} seed {}", spec.scene.meta.name, spec.seed),
                );
                let handle =
                    std::thread::Builder::new().name("recorder".into()).spawn(move || -> Result<Option<rerun::RecordingStream>> {
                        lower_thread_priority();
                        let rec =
                            match open_stream(&id, &live, &partial, blueprint).and_then(|r| Ok(r.send_recording_name(name).map(|_| r)?)) {
                                Ok(r) => {
                                    let _ = opened_tx.send(Ok(()));
                                    r
                                }
                                Err(e) => {
                                    let _ = opened_tx.send(Err(e));
                                    return Ok(None);
                                }
                            };
                        recorder::run(&rec, rx)?;
                        rec.flush_with_timeout(FLUSH_TIMEOUT)
                            .map_err(|e| anyhow::anyhow!("writing the recording {}: {e} (is its disk full?)", partial.display()))?;
                        // Closing the stream writes the file's footer (its chunk index), so the file
                        // is whole before it is renamed. A server must outlive the rollout: keep it
                        // open then (the footer comes at Ctrl-C).
                        Ok(serving.then_some(rec))
                    })?;
                opened_rx.recv().map_err(|_| anyhow::anyhow!("recorder thread ended before opening the recording"))??;
                Some(handle)
            }
            None => None,
        };
        let send = |m: RecordMsg| if spec.record { tx.send(m).map_err(|_| anyhow::anyhow!("recorder stopped")) } else { Ok(()) };
        for (i, b) in branches.iter().enumerate() {
            send(RecordMsg::Setup(Box::new(Setup {
                branch: i,
                root: b.spec.root.clone(),
                scene: spec.scene.clone(),
                segments: b.prepared.sequence.segments.clone(),
                prefix_len: b.prepared.sequence.prefix_len(),
                properties: b.properties(&spec, &codec),
                dynamic_grid: spec.config.layout.dynamic_grid,
                current_codes: b.prepared.history.current_dynamic.clone(),
                dynamic_frames: b.prepared.dynamic_frames.clone(),
            })))?;
        }
        let (t0, cpu0) = (std::time::Instant::now(), process_cpu_seconds());
        let (steps, stopped) = step_loop(&branches, &spec.scene, &mut codec, (&mut spec.pace, spec.progress, spec.record), &send)?;
        let (rollout_seconds, rollout_cpu_seconds) = (t0.elapsed().as_secs_f64(), process_cpu_seconds() - cpu0);
        let note = if stopped { format!("stopped after {steps} steps") } else { format!("rollout complete: {steps} steps") };
        send(RecordMsg::Finished { note })?;
        drop(tx);
        let rec = match recorder_thread {
            Some(h) => h.join().map_err(|_| anyhow::anyhow!("recorder thread panicked"))??,
            None => None,
        };
        Ok((SessionResult { steps, out: None, rollout_seconds, rollout_cpu_seconds, bytes: 0, stopped_early: stopped }, rec))
    })();
    match (result, partial) {
        (Ok((mut r, rec)), Some(p)) => {
            let renamed = std::fs::rename(&p, &spec.out).with_context(|| format!("renaming {} to {}", p.display(), spec.out.display()));
            if renamed.is_err() {
                let _ = std::fs::remove_file(&p);
            }
            finished(&p);
            renamed?;
            r.bytes = std::fs::metadata(&spec.out).map(|m| m.len()).unwrap_or(0);
            r.out = Some(spec.out.clone());
            if spec.live.serve.is_some() {
                // The server lives as long as the stream: keep serving until the next Ctrl-C.
                wait_for_ctrl_c_after(|| eprintln!("{} written; still serving it live, press Ctrl-C to stop", spec.out.display()));
            }
            drop(rec);
            Ok(r)
        }
        (Ok((r, _)), None) => Ok(r),
        (Err(e), p) => {
            if let Some(p) = p {
                let _ = std::fs::remove_file(&p);
                finished(&p);
            }
            Err(e)
        }
    }
}

fn step_loop(
    branches: &[Branch],
    scene: &Scene,
    codec: &mut FrameCodec,
    (pace, progress, record): (&mut Pace, bool, bool),
    send: &dyn Fn(RecordMsg) -> Result<()>,
) -> Result<(usize, bool)> {
    let total: usize = branches.iter().map(|b| b.model.config.plan().len()).sum();
    let bar = if progress { indicatif::ProgressBar::new(total as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} passes  {elapsed_precise}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message("prefill");
    // Wall-clock phase lanes (prefill / frame pass / action pass / decode) per branch.
    let clock = std::time::Instant::now();
    let mut runners: Vec<Runner> = Vec::with_capacity(branches.len());
    for (i, b) in branches.iter().enumerate() {
        let start = clock.elapsed().as_secs_f64();
        let opts = RolloutOptions {
            // Only the recording draws the attention.
            capture_attention: record,
            frame_decode: b.frame_decode,
            hide_imagined_frames: b.spec.frames == FrameSource::Blank,
            ..Default::default()
        };
        let runner = Runner::start(&b.model, &b.prepared, b.depth, opts)?;
        runners.push(match &b.given_slots {
            Some(slots) => runner.feeding(slots.clone()),
            None => runner,
        });
        send(RecordMsg::Phases {
            branch: i,
            phases: vec![("prefill + frame pass 1".into(), start), ("idle".into(), clock.elapsed().as_secs_f64())],
        })?;
    }
    let mut steps = 0;
    // Branches advance together in time: each round steps every branch whose next frame is the
    // earliest (same scheme: all of them; scheme B beside E: B's 10 Hz steps in between).
    while let Some(now) = runners.iter().filter_map(|r| r.next_frame_tenths()).min() {
        if stopped() {
            bar.abandon_with_message("stopped");
            return Ok((steps, true));
        }
        let mut records = Vec::with_capacity(branches.len());
        for (i, runner) in runners.iter_mut().enumerate() {
            if runner.next_frame_tenths() != Some(now) {
                continue;
            }
            bar.set_message(format!("t+{:.1} s", now as f64 / 10.0));
            let start = clock.elapsed().as_secs_f64();
            let r = runner.step_record(scene, codec)?;
            let end = clock.elapsed().as_secs_f64();
            // step() runs action pass k, then the frame pass of k+1; then frame k is decoded.
            let k = r.out.step;
            let (action, decode) = (r.out.action_pass.as_secs_f64(), r.decode_time.as_secs_f64());
            let mut phases = vec![(format!("action pass {k}"), start)];
            if !runner.is_done() {
                phases.push((format!("frame pass {}", k + 1), start + action));
            }
            phases.push((format!("decode frame {k}"), end - decode));
            phases.push(("idle".into(), end));
            send(RecordMsg::Phases { branch: i, phases })?;
            bar.inc(1);
            records.push((i, r));
        }
        steps += 1;
        let go_on = match pace {
            Pace::Run => true,
            Pace::Interactive(f) => f(&records[0].1),
        };
        if let [(0, a), (1, b), ..] = records.as_slice() {
            send(RecordMsg::Divergence(Divergence::between(a, b)))?;
        }
        for (i, r) in records {
            send(RecordMsg::Step { branch: i, record: Box::new(r) })?;
        }
        if !go_on {
            bar.abandon_with_message("stopped");
            return Ok((steps, runners.iter().any(|r| !r.is_done())));
        }
    }
    // The whole trajectory is known: its PDM score (NAVSIM v1.1) per branch.
    bar.set_message("PDM score");
    let scorer = uniworld_model::metrics::pdm::ScenePdm::new(&scene.meta);
    for (i, runner) in runners.iter().enumerate() {
        send(RecordMsg::Pdm { branch: i, score: Box::new(scorer.score(&runner.scored_waypoints())) })?;
    }
    bar.finish_with_message("done");
    Ok((steps, false))
}
