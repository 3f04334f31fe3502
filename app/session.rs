//! A recording session: the model steps on this thread and sends events over a bounded
//! channel; the recorder thread logs them. Output goes to `<out>.partial` and is renamed to
//! `<out>` only once the recording is complete and flushed. A session runs one branch, or
//! several in lockstep (`compare`), each under its own entity root.

use crate::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use crate::pipeline::{self, Prepared, Provenance};
use crate::recorder::{self, Divergence, RecordMsg, Setup, StepRecord};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use uniworld_model::depth::DepthMode;
use uniworld_model::vla::rollout::{scored_from_queries, FrameDecode, Rollout, RolloutOptions};
use uniworld_model::vla::{Config, UniWorldVla};
use uniworld_model::world::scene::{Command, Scene};

/// Set by Ctrl-C: finish the current pair, flush, close a valid file.
pub static STOP: AtomicBool = AtomicBool::new(false);
/// Ctrl-C presses so far. Waiting for "the next press" compares against a count read before the
/// prompt, so a press that lands between the prompt and the wait is not lost (a flag reset
/// after the prompt could swallow it and serve forever).
pub static CTRL_C_PRESSES: AtomicUsize = AtomicUsize::new(0);

/// The Ctrl-C handler: stop the rollout and count the press.
pub fn on_ctrl_c() {
    STOP.store(true, Ordering::SeqCst);
    CTRL_C_PRESSES.fetch_add(1, Ordering::SeqCst);
}

/// Runs `prompt` (which tells the user to press Ctrl-C), then blocks until a press made after
/// the prompt began, however soon after it lands.
fn wait_for_ctrl_c_after(prompt: impl FnOnce()) {
    let presses = CTRL_C_PRESSES.load(Ordering::SeqCst);
    prompt();
    while CTRL_C_PRESSES.load(Ordering::SeqCst) == presses {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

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
}

/// Live viewing in addition to the file.
#[derive(Debug, Clone, Default)]
pub struct Live {
    /// Serve gRPC on this address (`rerun --connect rerun+http://ADDR/proxy`).
    pub serve: Option<String>,
    /// Stream to a running viewer at this address or URL.
    pub connect: Option<String>,
}

pub struct SessionSpec {
    pub scene: Arc<Scene>,
    pub config: Config,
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
    pub frame_decode: pipeline::FrameDecodeArg,
    pub branches: Vec<BranchSpec>,
    pub live: Live,
    /// Show a progress bar on stderr.
    pub progress: bool,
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

/// The depth mode a branch runs: an explicit request must be satisfiable; the default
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

/// A branch ready to roll out.
struct Branch {
    spec: BranchSpec,
    model: Arc<UniWorldVla>,
    prov: Provenance,
    depth: DepthMode,
    frame_decode: FrameDecode,
    prepared: Prepared,
}

impl Branch {
    fn properties(&self, spec: &SessionSpec, codec: &FrameCodec) -> Vec<(String, String)> {
        let (tokenizer, decoding) = codec.describe();
        let p = |k: &str| if self.spec.root.is_empty() { k.to_string() } else { format!("{}.{k}", self.spec.root) };
        let command = self.spec.command.map(|c| format!("{c:?} (overridden)")).unwrap_or_else(|| format!("{:?} (scene)", spec.scene.meta.ego_status.driving_command));
        let mut v = vec![
            (p("checkpoint"), self.prov.checkpoint.clone()),
            (p("checkpoint_sha256"), self.prov.sha256.clone()),
            (p("weights"), if self.prov.random_init { "RANDOM (untrained) weights: frames and waypoints are noise".into() } else { "checkpoint".into() }),
            (p("depth_mode"), depth_note(self.depth)),
            (p("frame_codes"), self.frame_decode.describe()),
            (p("driving_command"), command),
            (p("scheme"), { let sc = self.model.config.scheme; format!("{sc} ({}): {}", sc.paper_name(), sc.reading()) }),
        ];
        if self.spec.root.is_empty() || spec.branches.first().is_some_and(|b| b.root == self.spec.root) {
            v.extend([
                ("config".into(), serde_json::to_string(&spec.config).unwrap_or_default()),
                ("seed".into(), spec.seed.to_string()),
                ("frame_decoding".into(), decoding),
                ("tokenizer".into(), tokenizer),
                ("scene".into(), spec.scene_source.clone()),
                ("uniworld_version".into(), env!("CARGO_PKG_VERSION").into()),
                ("rerun_version".into(), "0.36".into()),
            ]);
        }
        v
    }
}

/// The recording's sinks: the `.partial` file, plus a gRPC server and/or a viewer connection.
/// Nice the calling thread (Linux: per thread) so the recorder never competes with the model.
fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: setpriority on the calling thread's id only changes its scheduling priority.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, 10);
    }
}

fn open_stream(recording_id: &str, live: &Live, partial: &Path, blueprint: rerun::blueprint::Blueprint) -> Result<rerun::RecordingStream> {
    use rerun::sink::LogSink;
    let mut sinks: Vec<Box<dyn LogSink>> = vec![Box::new(rerun::sink::FileSink::new(partial).with_context(|| format!("{}: cannot create recording", partial.display()))?)];
    if let Some(addr) = &live.serve {
        let (ip, port) = addr.rsplit_once(':').with_context(|| format!("--serve {addr}: expected IP:PORT"))?;
        let port: u16 = port.parse().with_context(|| format!("--serve {addr}: bad port"))?;
        let server = rerun::grpc_server::GrpcServerSink::new(ip, port, rerun::ServerOptions { memory_limit: rerun::MemoryLimit::from_fraction_of_total(0.25), ..Default::default() })
            .with_context(|| format!("--serve {addr}: not an IP:PORT address"))?;
        eprintln!("serving the recording live: on your laptop run `rerun --connect {}` (through `ssh -L {port}:localhost:{port} HOST` if remote)", server.uri());
        sinks.push(Box::new(server));
    }
    if let Some(target) = &live.connect {
        let url = if target.contains("://") { target.clone() } else { format!("rerun+http://{target}/proxy") };
        let uri = match url.parse::<rerun::external::re_uri::RedapUri>() {
            Ok(rerun::external::re_uri::RedapUri::Proxy(u)) => u,
            _ => bail!("--connect {target}: expected HOST:PORT or rerun+http://HOST:PORT/proxy"),
        };
        sinks.push(Box::new(rerun::sink::GrpcSink::new(uri)));
    }
    Ok(rerun::RecordingStreamBuilder::new("uniworld").recording_id(recording_id).with_blueprint(blueprint).set_sinks(sinks)?)
}

/// Runs the session's branches of `spec.scene`, recording them unless `spec.record` is false.
pub fn run(mut spec: SessionSpec) -> Result<SessionResult> {
    if spec.branches.is_empty() {
        bail!("a session needs at least one branch");
    }
    let partial = if spec.record { Some(check_output(&spec.out, spec.force)?) } else { None };
    let mut codec = FrameCodec::load(&spec.tokenizer, &spec.config, spec.seed, spec.decode)?;
    let mut branches: Vec<Branch> = Vec::new();
    let mut shared: Option<Prepared> = None;
    for b in &spec.branches {
        // Branches with the same checkpoint share one model.
        let loaded = branches.iter().find(|o| o.spec.checkpoint == b.checkpoint).map(|o| (o.model.clone(), o.prov.clone()));
        let (model, prov) = match loaded {
            Some(m) => m,
            None => {
                let (m, p) = pipeline::load(&spec.config, b.checkpoint.as_deref(), spec.seed, candle_core::DType::F32)?;
                (Arc::new(m), p)
            }
        };
        let depth = resolve_depth(b.depth, &model, &spec.scene)?;
        let base = match &shared {
            Some(p) if depth.needs_depth() == p.context_depth.is_some() && p.scheme == model.config.scheme => p.clone(),
            _ => pipeline::prepare(&spec.scene, &model.config, &mut codec, depth)?,
        };
        shared.get_or_insert_with(|| base.clone());
        let prepared = match b.command {
            Some(c) => base.with_command(c)?,
            None => base,
        };
        let frame_decode = pipeline::frame_decode(spec.frame_decode, b.checkpoint.as_deref())?;
        branches.push(Branch { spec: b.clone(), model, prov, depth, frame_decode, prepared });
    }
    let roots: Vec<String> = branches.iter().map(|b| b.spec.root.clone()).collect();
    let result = (|| -> Result<(SessionResult, Option<rerun::RecordingStream>)> {
        let (tx, rx) = crossbeam_channel::bounded::<RecordMsg>(4);
        // The recorder thread opens the stream itself at a lower CPU priority, so that it and
        // the SDK threads it spawns (batcher, file sink) yield the cores to the model.
        let recorder_thread = match &partial {
            Some(p) => {
                let (opened_tx, opened_rx) = crossbeam_channel::bounded::<Result<()>>(1);
                let (partial, live, blueprint) = (p.clone(), spec.live.clone(), recorder::blueprint(&roots));
                let serving = live.serve.is_some();
                let (id, name) = (format!("uniworld-{}-{}", spec.scene.meta.name, spec.seed), format!("uniworld {} seed {}", spec.scene.meta.name, spec.seed));
                let handle = std::thread::Builder::new().name("recorder".into()).spawn(move || -> Result<Option<rerun::RecordingStream>> {
                    lower_thread_priority();
                    let rec = match open_stream(&id, &live, &partial, blueprint).and_then(|r| Ok(r.send_recording_name(name).map(|_| r)?)) {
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
                    rec.flush_blocking().map_err(|e| anyhow::anyhow!("flushing the recording: {e}"))?;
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
        let t0 = std::time::Instant::now();
        let (steps, stopped) = step_loop(&branches, &spec.scene, &mut codec, &mut spec.pace, spec.progress, &send)?;
        let rollout_seconds = t0.elapsed().as_secs_f64();
        let note = if stopped { format!("stopped after {steps} steps") } else { format!("rollout complete: {steps} steps") };
        send(RecordMsg::Finished { note })?;
        drop(tx);
        let rec = match recorder_thread {
            Some(h) => h.join().map_err(|_| anyhow::anyhow!("recorder thread panicked"))??,
            None => None,
        };
        Ok((SessionResult { steps, out: None, rollout_seconds, bytes: 0, stopped_early: stopped }, rec))
    })();
    match (result, partial) {
        (Ok((mut r, rec)), Some(p)) => {
            std::fs::rename(&p, &spec.out).with_context(|| format!("renaming {} to {}", p.display(), spec.out.display()))?;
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
            }
            Err(e)
        }
    }
}

/// One branch's next step, decoded and measured against the ground truth at its frame's time.
fn next_record(roll: &mut Rollout, b: &Branch, scene: &Scene, codec: &mut FrameCodec, prev_codes: &[u32]) -> Result<StepRecord> {
    let cfg = &b.model.config;
    let t = cfg.tokens();
    let out = roll.step()?;
    let codes: Vec<u32> = out.frame_ids[0][1..out.frame_ids[0].len() - 1].iter().map(|&id| t.dynamic_code(id)).collect();
    let changed: Vec<bool> = codes.iter().zip(prev_codes).map(|(a, b)| a != b).collect();
    let decode_start = std::time::Instant::now();
    let predicted = codec.decode(scene, out.frame_tenths, &codes, cfg)?;
    let decode_time = decode_start.elapsed();
    let ground_truth = b.prepared.dynamic_frames[scene.meta.current_frame + out.frame_tenths as usize].rgb.clone();
    let gt_waypoint = scene.meta.future_trajectory[out.frame_tenths as usize - 1];
    let wp = out.waypoint_at_frame(0);
    let l2 = ((wp[0] as f64 - gt_waypoint.x).powi(2) + (wp[1] as f64 - gt_waypoint.y).powi(2)).sqrt();
    let attention_groups = out.attention.as_ref().map(|a| recorder::attention_by_group(a, &b.prepared.sequence.segments, b.prepared.sequence.prefix_len())).unwrap_or_default();
    Ok(StepRecord { psnr: uniworld_model::metrics::video::psnr(&predicted, &ground_truth), decode_time, predicted, ground_truth, codes, changed, gt_waypoint, l2, attention_groups, out })
}

fn step_loop(branches: &[Branch], scene: &Scene, codec: &mut FrameCodec, pace: &mut Pace, progress: bool, send: &dyn Fn(RecordMsg) -> Result<()>) -> Result<(usize, bool)> {
    let total: usize = branches.iter().map(|b| b.model.config.plan().len()).sum();
    let bar = if progress { indicatif::ProgressBar::new(total as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} passes  {elapsed_precise}").expect("valid template").progress_chars("=> "));
    bar.set_message("prefill");
    // Wall-clock phase lanes (prefill / frame pass / action pass / decode) per branch.
    let clock = std::time::Instant::now();
    let mut rolls: Vec<Rollout> = Vec::with_capacity(branches.len());
    for (i, b) in branches.iter().enumerate() {
        let start = clock.elapsed().as_secs_f64();
        let opts = RolloutOptions { capture_attention: true, frame_decode: b.frame_decode, ..Default::default() };
        rolls.push(pipeline::start_rollout(&b.model, &b.prepared, b.depth, opts)?);
        send(RecordMsg::Phases { branch: i, phases: vec![("prefill + frame pass 1".into(), start), ("idle".into(), clock.elapsed().as_secs_f64())] })?;
    }
    let mut prev: Vec<Vec<u32>> = branches.iter().map(|b| b.prepared.history.current_dynamic.clone()).collect();
    // Every query's waypoint per branch, in order (the scored trajectory is picked at the end).
    let mut queries: Vec<Vec<[f32; 3]>> = vec![Vec::new(); branches.len()];
    let mut steps = 0;
    // Branches advance together in time: each round steps every branch whose next frame is the
    // earliest (same scheme: all of them; scheme B beside E: B's 10 Hz steps in between).
    while let Some(now) = rolls.iter().filter_map(|r| r.next_frame_tenths()).min() {
        if STOP.load(Ordering::SeqCst) {
            bar.abandon_with_message("stopped");
            return Ok((steps, true));
        }
        let mut records = Vec::with_capacity(branches.len());
        for (i, (roll, b)) in rolls.iter_mut().zip(branches).enumerate() {
            if roll.next_frame_tenths() != Some(now) {
                continue;
            }
            bar.set_message(format!("t+{:.1} s", now as f64 / 10.0));
            let start = clock.elapsed().as_secs_f64();
            let r = next_record(roll, b, scene, codec, &prev[i])?;
            let end = clock.elapsed().as_secs_f64();
            // step() runs action pass k, then the frame pass of k+1; then frame k is decoded.
            let k = r.out.step;
            let (action, decode) = (r.out.action_pass.as_secs_f64(), r.decode_time.as_secs_f64());
            let mut phases = vec![(format!("action pass {k}"), start)];
            if !roll.is_done() {
                phases.push((format!("frame pass {}", k + 1), start + action));
            }
            phases.push((format!("decode frame {k}"), end - decode));
            phases.push(("idle".into(), end));
            send(RecordMsg::Phases { branch: i, phases })?;
            prev[i] = r.codes.clone();
            queries[i].extend(r.out.waypoints[0].iter().copied());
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
            return Ok((steps, rolls.iter().any(|r| !r.is_done())));
        }
    }
    // The whole trajectory is known: its PDM score (NAVSIM v1.1) per branch.
    bar.set_message("PDM score");
    let scorer = uniworld_model::metrics::pdm::ScenePdm::new(&scene.meta);
    for (i, (q, b)) in queries.iter().zip(branches).enumerate() {
        let w: Vec<[f64; 3]> = scored_from_queries(&b.model.config, q).into_iter().map(|w| [w[0] as f64, w[1] as f64, w[2] as f64]).collect();
        send(RecordMsg::Pdm { branch: i, score: Box::new(scorer.score(&w)) })?;
    }
    bar.finish_with_message("done");
    Ok((steps, false))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ctrl_c_right_after_the_serving_prompt_ends_the_wait() {
        // The press lands inside the prompt, before the wait loop starts: it must still count.
        let (done_tx, done_rx) = crossbeam_channel::bounded(1);
        std::thread::spawn(move || {
            wait_for_ctrl_c_after(on_ctrl_c);
            let _ = done_tx.send(());
        });
        assert!(done_rx.recv_timeout(std::time::Duration::from_secs(10)).is_ok(), "a press during the prompt was lost: still waiting");
    }
}
