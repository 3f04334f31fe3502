//! `uniworld score` and `uniworld eval`: the PDM score of one trajectory, and the ablation
//! table over a scene set (PDMS and sub-scores, L2 at 1/2/3/4 s, PSNR/SSIM per horizon, a
//! Fréchet distance on the shipped extractor), sharded and mergeable.

use crate::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use crate::pipeline;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use uniworld_model::depth::DepthMode;
use uniworld_model::metrics::pdm::{self, scorer::PdmResult};
use uniworld_model::metrics::video;
use uniworld_model::vla::rollout::{scored_waypoints, FrameDecode, RolloutOptions};
use uniworld_model::vla::sequence::waypoint_tenths;
use uniworld_model::vla::{Config, UniWorldVla};
use uniworld_model::world::scene::{Scene, SceneMeta};

/// Reads a trajectory file: `{"waypoints": [[x, y, heading] × 8]}` or the bare list, in the
/// ego rear-axle frame at t (x forward, y left, heading CCW, rad), at t+0.5 … t+4.0 s.
pub fn read_trajectory(path: &Path) -> Result<Vec<[f64; 3]>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read the trajectory", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let list = v.get("waypoints").unwrap_or(&v).as_array().with_context(|| format!("{}: expected {{\"waypoints\": [[x, y, heading], ...]}} or a list of 8 [x, y, heading]", path.display()))?;
    if list.len() != 8 {
        bail!("{}: {} waypoints, expected 8 (t+0.5 … t+4.0 s at 2 Hz)", path.display(), list.len());
    }
    list.iter()
        .enumerate()
        .map(|(i, w)| {
            let xs: Vec<f64> = w.as_array().map(|a| a.iter().filter_map(|x| x.as_f64()).collect()).unwrap_or_default();
            match xs.as_slice() {
                [x, y, h] if xs.iter().all(|v| v.is_finite()) => Ok([*x, *y, *h]),
                _ => bail!("{}: waypoints[{i}] = {w}, expected [x, y, heading] of 3 finite numbers", path.display()),
            }
        })
        .collect()
}

/// The scene's own expert waypoints.
pub fn expert_waypoints(meta: &SceneMeta) -> Vec<[f64; 3]> {
    meta.waypoints.iter().map(|w| [w.x, w.y, w.heading]).collect()
}

/// Constant velocity along the current heading, from the ego speed at t.
pub fn constant_velocity_waypoints(meta: &SceneMeta) -> Vec<[f64; 3]> {
    let e = meta.current_ego();
    let v = e.vx.hypot(e.vy);
    (1..=8).map(|k| [v * 0.5 * k as f64, 0.0, 0.0]).collect()
}

/// The sub-scores by their NAVSIM names.
pub fn result_json(r: &PdmResult) -> serde_json::Value {
    serde_json::json!({ "pdms": r.score, "nc": r.nc, "dac": r.dac, "ttc": r.ttc, "ep": r.ep, "comfort": r.comfort, "ddc": r.ddc })
}

pub fn score_report(meta: &SceneMeta, waypoints: &[[f64; 3]], json: bool) -> String {
    let s = pdm::score_scene(meta, waypoints);
    let r = s.model();
    if json {
        return result_json(r).to_string() + "\n";
    }
    let m = &s.metrics[1];
    let step = |v: Option<usize>| v.map(|t| format!("step {t} (t+{:.1} s)", t as f64 * 0.1)).unwrap_or_else(|| "none".into());
    format!(
        "scene {}\n  PDMS {:.4}  = NC {} x DAC {} x (5 EP {:.4} + 5 TTC {} + 2 C {}) / 12\n  NC  (no at-fault collision)      {}  first at-fault collision: {}\n  DAC (drivable area compliance)   {}\n  EP  (ego progress)               {:.4}  raw {:.2} m vs PDM-Closed {:.2} m\n  TTC (time to collision in bound) {}  first violation: {}\n  C   (comfort)                    {}\n  DDC (driving direction, weight 0) {}\n",
        meta.name, r.score, r.nc, r.dac, r.ep, r.ttc, r.comfort, r.nc, step(m.first_at_fault_collision_step), r.dac, r.ep, m.scores.raw_progress_m, s.metrics[0].scores.raw_progress_m, r.ttc, step(m.first_ttc_violation_step), r.comfort, r.ddc
    )
}

/// One evaluated method on one scene.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SceneRow {
    pub scene: String,
    pub pdm: Option<PdmResult>,
    /// L2 (m) at 1, 2, 3, 4 s (waypoints 2, 4, 6, 8).
    pub l2: [f64; 4],
    /// Per horizon k = 1..8 (t+0.5k); empty where the method predicts no frames.
    pub psnr: Vec<f64>,
    pub ssim: Vec<f64>,
    /// Extractor features of the generated (index 0) and real (index 1) clips.
    pub features: Option<[Vec<f64>; 2]>,
}

/// All scenes of one method (a table row).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MethodResults {
    pub name: String,
    pub description: String,
    pub scenes: Vec<SceneRow>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalResults {
    pub shard: String,
    pub extractor: String,
    pub methods: Vec<MethodResults>,
}

/// What to evaluate.
pub struct EvalSpec {
    pub config: Config,
    /// (label, checkpoint) per model; `None` = random weights.
    pub checkpoints: Vec<(String, Option<PathBuf>)>,
    pub tokenizer: TokenizerChoice,
    pub decode: DecodeContext,
    /// One row per model, depth mode and frame decoding.
    pub frame_decodes: Vec<pipeline::FrameDecodeArg>,
    /// I3D weights for the FD column (then FVD); `None`: the shipped rand3d extractor.
    pub i3d: Option<PathBuf>,
    pub seed: u64,
}

fn l2_at(pred: &[[f64; 3]], meta: &SceneMeta) -> [f64; 4] {
    std::array::from_fn(|i| {
        let k = 2 * i + 1;
        (pred[k][0] - meta.waypoints[k].x).hypot(pred[k][1] - meta.waypoints[k].y)
    })
}

/// The clip feature extractor of the FD column: the shipped `rand3d`, or I3D from user weights
/// (then the column is FVD by upstream's protocol).
pub enum Extractor {
    Rand3d(video::Rand3d),
    I3d(Box<uniworld_model::metrics::i3d::I3d>),
}

impl Extractor {
    pub fn load(i3d: Option<&Path>) -> Result<Self> {
        Ok(match i3d {
            None => Extractor::Rand3d(video::Rand3d::new(10)),
            Some(p) => Extractor::I3d(Box::new(uniworld_model::metrics::i3d::I3d::load(p).with_context(|| format!("--i3d {}", p.display()))?)),
        })
    }
    pub fn name(&self) -> String {
        match self {
            Extractor::Rand3d(_) => video::RAND3D_NAME.into(),
            Extractor::I3d(m) => format!("FVD (I3D logits, piergiaj/pytorch-i3d layout, weights {}; upstream's clips and statistics)", m.source),
        }
    }
    fn features(&self, clip: &[&image::RgbImage]) -> Result<Vec<f64>> {
        Ok(match self {
            Extractor::Rand3d(r) => r.features(clip).iter().copied().collect(),
            Extractor::I3d(m) => m.features(clip)?.iter().copied().collect(),
        })
    }
}

/// PSNR and SSIM per horizon, and the generated clip's features beside the real clip's
/// (`real`: computed once per scene).
fn frame_metrics(pred: &[image::RgbImage], gt: &[image::RgbImage], fd: &Extractor, real: &[f64]) -> Result<(Vec<f64>, Vec<f64>, [Vec<f64>; 2])> {
    let psnr = pred.iter().zip(gt).map(|(p, g)| video::psnr(p, g)).collect();
    let ssim = pred.iter().zip(gt).map(|(p, g)| video::ssim(p, g)).collect();
    let (_, generated) = video::fvd_clips(gt, pred);
    Ok((psnr, ssim, [fd.features(&generated)?, real.to_vec()]))
}

/// Rolls `model` out on prepared inputs in `depth` mode: the 8 scored waypoints
/// (`scored_waypoints`) and a decoded frame at each of their times — the frame the scheme
/// predicted for that time, or, where it predicts none (scheme A at 0.5, 1.5 … s), its latest
/// frame before (the current frame before the first).
fn rollout(model: &UniWorldVla, scene: &Scene, prep: &pipeline::Prepared, codec: &mut FrameCodec, depth: DepthMode, frame_decode: FrameDecode) -> Result<(Vec<[f64; 3]>, Vec<image::RgbImage>)> {
    let cfg = &model.config;
    let mut roll = pipeline::start_rollout(model, prep, depth, RolloutOptions { frame_decode, ..Default::default() })?;
    let t = cfg.tokens();
    // Per scored time, the step whose frame stands for it; only those frames are decoded
    // (scheme B predicts 40, 8 are scored).
    let plan = cfg.plan();
    let source: Vec<Option<usize>> = waypoint_tenths(cfg.layout.actions).into_iter().map(|w| plan.iter().rposition(|p| p.frame <= w)).collect();
    let mut decoded = std::collections::HashMap::new();
    let mut steps = Vec::with_capacity(plan.len());
    while !roll.is_done() {
        let out = roll.step()?;
        let k = out.step - 1;
        if source.contains(&Some(k)) {
            let ids = &out.frame_ids[0];
            let codes: Vec<u32> = ids[1..ids.len() - 1].iter().map(|&id| t.dynamic_code(id)).collect();
            decoded.insert(k, codec.decode(scene, out.frame_tenths, &codes, cfg)?);
        }
        steps.push(out);
    }
    let frames = source.iter().map(|s| s.and_then(|k| decoded.get(&k).cloned()).unwrap_or_else(|| scene.dynamic_frame(scene.meta.current_frame).rgb)).collect();
    let wps = scored_waypoints(cfg, &steps).swap_remove(0).into_iter().map(|w| [w[0] as f64, w[1] as f64, w[2] as f64]).collect();
    Ok((wps, frames))
}

/// Evaluates every method on `scenes` (yielded lazily, e.g. rendered on demand).
pub fn evaluate(spec: &EvalSpec, scenes: impl Iterator<Item = Result<Scene>>, shard: &str, progress: &indicatif::ProgressBar) -> Result<EvalResults> {
    let fd = Extractor::load(spec.i3d.as_deref())?;
    if spec.frame_decodes.is_empty() {
        bail!("eval needs at least one frame decoding");
    }
    let mut models = Vec::new();
    for (label, ckpt) in &spec.checkpoints {
        let (m, _) = pipeline::load(&spec.config, ckpt.as_deref(), spec.seed, candle_core::DType::F32)?;
        let decodes = spec.frame_decodes.iter().map(|&d| pipeline::frame_decode(d, ckpt.as_deref())).collect::<Result<Vec<_>>>()?;
        models.push((label.clone(), m, decodes));
    }
    let mut codec = FrameCodec::load(&spec.tokenizer, &spec.config, spec.seed, spec.decode)?;
    let (codec_name, _) = codec.describe();
    let mut methods: Vec<MethodResults> = Vec::new();
    let mut add = |name: String, description: String, row: SceneRow| match methods.iter_mut().find(|m| m.name == name) {
        Some(m) => m.scenes.push(row),
        None => methods.push(MethodResults { name, description, scenes: vec![row] }),
    };
    for scene in scenes {
        let scene = scene?;
        let meta = &scene.meta;
        let now = meta.current_frame;
        // Once per scene: the GT frames every row compares with, and the PDM-Closed reference.
        let gt: Vec<image::RgbImage> = (1..=8).map(|k| scene.dynamic_frame(now + 5 * k).rgb).collect();
        let real = fd.features(&video::fvd_clips(&gt, &gt).0)?;
        let scorer = pdm::ScenePdm::new(meta);
        for (label, model, decodes) in &models {
            let modes: Vec<DepthMode> = if model.depth_encoder.is_some() { vec![DepthMode::Paper, DepthMode::Off] } else { vec![DepthMode::Off] };
            // One tokenisation serves every mode (the depth maps are ignored with depth off).
            let prep = pipeline::prepare(&scene, &model.config, &mut codec, modes[0])?;
            for (mode, &decode) in modes.iter().flat_map(|&m| decodes.iter().map(move |d| (m, d))) {
                let (wps, frames) = rollout(model, &scene, &prep, &mut codec, mode, decode)?;
                let (psnr, ssim, feats) = frame_metrics(&frames, &gt, &fd, &real)?;
                // Rows keep their old names under upstream's argmax.
                let codes = if decode == FrameDecode::Argmax { String::new() } else { format!(", codes {}", decode.name()) };
                let name = format!("{label} depth {}{codes}", mode.name());
                let description = format!("scheme {} ({}), depth {}, tokenizer {codec_name}, frame codes: {}", model.config.scheme, model.config.scheme.reading(), mode.name(), decode.describe());
                add(name, description, SceneRow { scene: meta.name.clone(), pdm: Some(*scorer.score(&wps).model()), l2: l2_at(&wps, meta), psnr, ssim, features: Some(feats) });
            }
        }
        // Baselines: constant velocity (frames: copy the last history frame), and the expert.
        let copies = vec![scene.dynamic_frame(now).rgb; 8];
        let (psnr, ssim, feats) = frame_metrics(&copies, &gt, &fd, &real)?;
        let cv = constant_velocity_waypoints(meta);
        add("constant velocity + copy last frame".into(), "baseline: current speed along the current heading; frames: the last history frame repeated".into(), SceneRow { scene: meta.name.clone(), pdm: Some(*scorer.score(&cv).model()), l2: l2_at(&cv, meta), psnr, ssim, features: Some(feats) });
        if codec.has_trained_patch_decoder() {
            // The decoder's share: the context's own codes (no change predicted), decoded.
            let unchanged = (1..=8u32).map(|k| codec.decode_unchanged(&scene, 5 * k, &spec.config)).collect::<Result<Vec<_>>>()?;
            let (psnr, ssim, feats) = frame_metrics(&unchanged, &gt, &fd, &real)?;
            add("constant velocity + unchanged codes decoded".into(), format!("baseline: constant-velocity waypoints; frames: the context frame's own codes (no change predicted) through the trained decoder of {codec_name}, {}", spec.decode.describe()), SceneRow { scene: meta.name.clone(), pdm: Some(*scorer.score(&cv).model()), l2: l2_at(&cv, meta), psnr, ssim, features: Some(feats) });
        }
        let ex = expert_waypoints(meta);
        add("expert".into(), "the scene's own expert waypoints (upper bound)".into(), SceneRow { scene: meta.name.clone(), pdm: Some(*scorer.score(&ex).model()), l2: [0.0; 4], psnr: vec![], ssim: vec![], features: None });
        progress.inc(1);
    }
    Ok(EvalResults { shard: shard.into(), extractor: fd.name(), methods })
}

/// Joins shards: methods by name, scenes appended (a scene evaluated twice is an error).
pub fn merge(parts: Vec<EvalResults>) -> Result<EvalResults> {
    let mut out = EvalResults { shard: "merged".into(), extractor: String::new(), methods: Vec::new() };
    for p in parts {
        if !out.extractor.is_empty() && out.extractor != p.extractor {
            bail!("shard {} used extractor `{}`, others `{}`", p.shard, p.extractor, out.extractor);
        }
        out.extractor = p.extractor;
        for m in p.methods {
            match out.methods.iter_mut().find(|x| x.name == m.name) {
                Some(x) => {
                    if let Some(dup) = m.scenes.iter().find(|s| x.scenes.iter().any(|y| y.scene == s.scene)) {
                        bail!("scene {} appears in two shards (method {})", dup.scene, m.name);
                    }
                    x.scenes.extend(m.scenes);
                }
                None => out.methods.push(m),
            }
        }
    }
    Ok(out)
}

/// One table row's aggregates.
pub struct Summary {
    pub name: String,
    pub scenes: usize,
    pub pdm: Option<PdmResult>,
    pub l2: [f64; 4],
    pub psnr: Vec<f64>,
    pub ssim: Vec<f64>,
    pub fd: Option<f64>,
}

pub fn summarize(m: &MethodResults) -> Summary {
    let n = m.scenes.len().max(1) as f64;
    let pdm = pdm::scorer::dataset_mean(&m.scenes.iter().map(|s| s.pdm).collect::<Vec<_>>());
    let l2 = std::array::from_fn(|i| m.scenes.iter().map(|s| s.l2[i]).sum::<f64>() / n);
    let horizons = m.scenes.iter().map(|s| s.psnr.len()).min().unwrap_or(0);
    let mean_at = |f: &dyn Fn(&SceneRow) -> &Vec<f64>, k: usize| m.scenes.iter().map(|s| f(s)[k]).sum::<f64>() / n;
    let psnr = (0..horizons).map(|k| mean_at(&|s| &s.psnr, k)).collect();
    let ssim = (0..horizons).map(|k| mean_at(&|s| &s.ssim, k)).collect();
    let feats: Vec<&[Vec<f64>; 2]> = m.scenes.iter().filter_map(|s| s.features.as_ref()).collect();
    let fd = (feats.len() >= 2).then(|| {
        let vecs = |i: usize| feats.iter().map(|f| nalgebra::DVector::from_column_slice(&f[i])).collect::<Vec<_>>();
        video::frechet_distance(&vecs(0), &vecs(1))
    });
    Summary { name: m.name.clone(), scenes: m.scenes.len(), pdm, l2, psnr, ssim, fd }
}

fn horizons(v: &[f64], picks: &[usize]) -> String {
    picks.iter().map(|&k| v.get(k - 1).map(|x| format!("{x:.2}")).unwrap_or_else(|| "–".into())).collect::<Vec<_>>().join(" / ")
}

/// The table as Markdown (also printed to the console).
pub fn markdown(r: &EvalResults) -> String {
    let mut out = String::from("| method | scenes | PDMS | NC | DAC | EP | TTC | C | L2 1s / 2s / 3s / 4s (m) | PSNR t+1/2/3/4 s (dB) | SSIM t+1/2/3/4 s | FD |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for m in &r.methods {
        let s = summarize(m);
        let p = s.pdm.map(|p| format!("{:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3}", p.score, p.nc, p.dac, p.ep, p.ttc, p.comfort)).unwrap_or_else(|| "– | – | – | – | – | –".into());
        let picks = [2, 4, 6, 8];
        let fd = s.fd.map(|v| format!("{v:.3}")).unwrap_or_else(|| "–".into());
        out.push_str(&format!("| {} | {} | {p} | {} | {} | {} | {fd} |\n", s.name, s.scenes, s.l2.map(|v| format!("{v:.2}")).join(" / "), horizons(&s.psnr, &picks), horizons(&s.ssim, &picks)));
    }
    out.push_str(&format!(
        "\nPDMS: NAVSIM v1.1 definition, mean of per-scene scores; EP against uniworld's PDM-Closed re-implementation. L2 is project-defined (not a NAVSIM metric). FD column: {}. Schemes A–D exist only as names in the paper (Table 4); their layouts here are uniworld's reading of those names (see each row's description).\n",
        r.extractor
    ));
    out
}

/// `i/n` -> (i, n), 0-based i < n.
pub fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (i, n) = s.split_once('/').with_context(|| format!("--shard {s}: expected I/N, e.g. 0/4"))?;
    let (i, n): (usize, usize) = (i.parse().with_context(|| format!("--shard {s}: bad index"))?, n.parse().with_context(|| format!("--shard {s}: bad count"))?);
    if n == 0 || i >= n {
        bail!("--shard {s}: need 0 <= I < N");
    }
    Ok((i, n))
}
