//! From a scene and a model to rollout inputs: tokenised history, the scheme-E sequence,
//! the ego feature; and deterministic random-weight models for running without a checkpoint.

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use crate::codec::FrameCodec;
use std::sync::Arc;
use uniworld_model::depth::DepthMode;
use uniworld_model::tokenizer::history::HistoryCodes;
use uniworld_model::vla::checkpoint::{expected_depth_tensors, expected_tensors, load_model, load_model_from};
use uniworld_model::vla::sequence::{Scheme, Sequence, SequenceBuilder, SequenceInputs};
use uniworld_model::vla::rollout::{FrameDecode, Rollout, RolloutOptions};
use uniworld_model::vla::{Config, UniWorldVla};
use uniworld_model::weights::{self, Expected};
use uniworld_model::world::render::RenderedFrame;
use uniworld_model::world::scene::{Command, Scene};

/// How frame logits become codes (`--frame-decode`), before the checkpoint's loss weights
/// are known.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FrameDecodeArg {
    /// Upstream: the argmax of the frame logits.
    Argmax,
    /// The argmax with the training loss's dynamic weighting (α changed / β unchanged) undone.
    Unweighted,
}

/// `arg` for a checkpoint: `unweighted` takes α and β from the checkpoint's card (the stage
/// that trained the frame loss), else the training defaults (upstream's 1.0 / 0.4).
pub fn frame_decode(arg: FrameDecodeArg, checkpoint: Option<&Path>) -> Result<FrameDecode> {
    if arg == FrameDecodeArg::Argmax {
        return Ok(FrameDecode::Argmax);
    }
    let defaults = uniworld_model::train::TrainConfig::default();
    let (mut alpha, mut beta) = (defaults.alpha, defaults.beta);
    if let Some(card_file) = checkpoint.map(crate::train::card_path).filter(|c| c.exists()) {
        let text = std::fs::read_to_string(&card_file).with_context(|| format!("{}: cannot read the card", card_file.display()))?;
        let card: crate::train::Card = serde_json::from_str(&text).with_context(|| format!("{}: not a training card", card_file.display()))?;
        // A refit-only stage (0 steps) did not train the frame loss: use the stage that did.
        let mut stage = &card;
        while stage.steps_done == 0 {
            match &stage.init_card {
                Some(c) => stage = c,
                None => break,
            }
        }
        (alpha, beta) = (stage.config.alpha, stage.config.beta);
    }
    if !(alpha > 0.0 && beta > 0.0) {
        bail!("--frame-decode unweighted needs positive loss weights, the card says alpha {alpha}, beta {beta}");
    }
    Ok(FrameDecode::Unweighted { alpha, beta })
}

/// Where the weights came from, for the recording's properties.
#[derive(Debug, Clone)]
pub struct Provenance {
    pub checkpoint: String,
    pub sha256: String,
    pub random_init: bool,
}

/// Deterministic random weights for a preset, depth encoder included when the preset has one
/// (see `weights::random_tensors` for the distributions).
pub fn random_tensors(cfg: &Config, seed: u64) -> Result<HashMap<String, Tensor>> {
    let mut expected: Vec<Expected> = expected_tensors(cfg).into_iter().map(|(key, shape)| Expected { key, shape, dtype: DType::F32 }).collect();
    if let Some(d) = &cfg.depth {
        expected.extend(expected_depth_tensors(d)?);
    }
    Ok(weights::random_tensors(&expected, seed)?)
}

/// Loads `checkpoint`, or builds random weights when `None`. A checkpoint laid out in another
/// scheme than `cfg`'s (recorded in its config) loads as `cfg` in that scheme.
pub fn load(cfg: &Config, checkpoint: Option<&Path>, seed: u64, dtype: DType) -> Result<(UniWorldVla, Provenance)> {
    match checkpoint {
        Some(p) => {
            let cfg = &match uniworld_model::vla::checkpoint::recorded_scheme(p)? {
                Some(s) if s != cfg.scheme => cfg.clone().with_scheme(s),
                _ => cfg.clone(),
            };
            let model = load_model(p, cfg, dtype, &Device::Cpu)?;
            let sha = sha256_file(p)?;
            Ok((model, Provenance { checkpoint: p.display().to_string(), sha256: sha, random_init: false }))
        }
        None => {
            let t = random_tensors(cfg, seed)?;
            let name = PathBuf::from(format!("random-init:{}:seed{seed}", cfg.name));
            let model = load_model_from(t, &name, cfg, dtype, &Device::Cpu)?;
            Ok((model, Provenance { checkpoint: name.display().to_string(), sha256: "none (random weights)".into(), random_init: true }))
        }
    }
}

pub fn sha256_file(p: &Path) -> Result<String> {
    let mut f = std::fs::File::open(p).with_context(|| format!("opening {}", p.display()))?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(format!("{:x}", h.finalize()))
}

/// Fixed prompt ids for presets without a text tokenizer: the right counts, values in range.
pub fn placeholder_prompts(cfg: &Config) -> (Vec<u32>, Vec<u32>) {
    let v = cfg.vocab.text_vocab;
    let sys = (0..cfg.layout.system_prompt_len as u32).map(|i| (i * 7 + 3) % v).collect();
    let usr = (0..cfg.layout.user_prompt_len as u32).map(|i| (i * 11 + 5) % v).collect();
    (sys, usr)
}

/// Everything a rollout of one scene needs.
#[derive(Clone)]
pub struct Prepared {
    /// The layout `sequence` follows.
    pub scheme: Scheme,
    pub sequence: Sequence,
    pub ids: Tensor,
    pub ego: Tensor,
    pub ego_feature: [f32; 8],
    /// Every frame of the scene at the dynamic size (RGB + depth), resized once.
    pub dynamic_frames: Arc<Vec<RenderedFrame>>,
    pub history: HistoryCodes,
    /// Metric depth (F, 1, H, W) of the sequence's context frames, when depth is on.
    pub context_depth: Option<Tensor>,
}

impl Prepared {
    /// The same inputs with another driving command in the ego feature (a `compare` branch).
    pub fn with_command(&self, command: Command) -> Result<Prepared> {
        let mut p = self.clone();
        let c = command.one_hot();
        p.ego_feature[4..].copy_from_slice(&c);
        p.ego = Tensor::new(&p.ego_feature, &Device::Cpu)?.unsqueeze(0)?;
        Ok(p)
    }
}

/// Depth beyond this is clamped (sky included): it normalises to +1, the top of upstream's
/// `norm_transform` range.
pub const MAX_DEPTH_M: f32 = 200.0;

/// The depth maps of `frames` as (F, 1, H, W) metres; a missing map or a NaN is an error.
pub fn depth_tensor(scene: &Scene, frames: &[usize]) -> Result<Tensor> {
    let (w, h) = (scene.meta.camera.width as usize, scene.meta.camera.height as usize);
    let mut data = Vec::with_capacity(frames.len() * w * h);
    for &i in frames {
        let d = &scene.frames[i].depth;
        if d.is_empty() {
            bail!("scene `{}`: frame {i} has no depth map (frames/depth_{i:02}.png); add one (e.g. computed offline with Depth Anything 3) or run with --depth off", scene.meta.name);
        }
        if d.len() != w * h {
            bail!("scene `{}`: frame {i} depth has {} values, expected {w}x{h}", scene.meta.name, d.len());
        }
        if let Some(p) = d.iter().position(|v| v.is_nan()) {
            bail!("scene `{}`: frame {i} depth is NaN at pixel ({}, {})", scene.meta.name, p % w, p / w);
        }
        data.extend(d.iter().map(|v| v.clamp(0.0, MAX_DEPTH_M)));
    }
    Ok(Tensor::from_vec(data, (frames.len(), 1, h, w), &Device::Cpu)?)
}

pub fn prepare(scene: &Scene, cfg: &Config, codec: &mut FrameCodec, depth: DepthMode) -> Result<Prepared> {
    let l = &cfg.layout;
    let now = scene.meta.current_frame;
    let plan = cfg.plan();
    let horizon = plan.iter().map(|p| p.frame).max().unwrap_or(0) as usize;
    if now < 19 || scene.frames.len() <= now + horizon {
        bail!("scene `{}`: needs 20 history frames and {horizon} future frames (current frame {now}, {} frames)", scene.meta.name, scene.frames.len());
    }
    let dynamic_frames: Vec<RenderedFrame> = (0..scene.frames.len()).map(|i| scene.dynamic_frame(i)).collect();
    let rgb: Vec<image::RgbImage> = dynamic_frames.iter().map(|f| f.rgb.clone()).collect();
    let history = codec.tokenize(scene, &rgb, cfg)?;
    let (sys, usr) = placeholder_prompts(cfg);
    let mut slots = vec![vec![0u32; l.dynamic_tokens]; plan.len()];
    slots[0] = history.current_dynamic.clone();
    let seq = SequenceBuilder::new(cfg.tokens(), l)
        .build(cfg.scheme, &SequenceInputs {
            system_prompt: &sys,
            user_prompt: &usr,
            prev_1s_dynamic: &history.prev_1s_dynamic,
            prev_2s_context: &history.prev_2s_context,
            prev_2s_dynamic: &history.prev_2s_dynamic,
            current_context: &history.current_context,
            frame_slots: &slots,
        })
        .map_err(|e| anyhow::anyhow!("building the sequence: {e}"))?;
    let ids = Tensor::new(seq.ids.as_slice(), &Device::Cpu)?.unsqueeze(0)?;
    let ego_feature = scene.meta.ego_status.feature();
    let ego = Tensor::new(&ego_feature, &Device::Cpu)?.unsqueeze(0)?;
    // The sequence's two context intervals hold frames now-8 and now (spec §8.3).
    let context_depth = if depth.needs_depth() { Some(depth_tensor(scene, &[now - 8, now])?) } else { None };
    Ok(Prepared { scheme: cfg.scheme, sequence: seq, ids, ego, ego_feature, dynamic_frames: Arc::new(dynamic_frames), history, context_depth })
}

/// Starts the rollout: prefix embeddings, depth fused in as `depth` says, then the prefill.
pub fn start_rollout<'m>(model: &'m UniWorldVla, prep: &Prepared, depth: DepthMode, opts: RolloutOptions) -> Result<Rollout<'m>> {
    let embeds = model.prefix_embeddings(&prep.sequence, &prep.ids, &prep.ego)?;
    let embeds = match (depth, &prep.context_depth) {
        (DepthMode::Off, _) => embeds,
        (_, None) => bail!("depth mode {} needs the context depth maps", depth.name()),
        (mode, Some(d)) => {
            let fused = model.fuse_context_depth(&embeds, &prep.sequence, &model.context_depth_tokens(d)?)?;
            // upstream-release computes the fusion and feeds the raw embeddings (spec §8.6).
            if mode == DepthMode::Paper { fused } else { embeds }
        }
    };
    Ok(Rollout::prefill_embeddings(model, &prep.sequence, embeds, &prep.ids, &prep.ego, opts)?)
}

/// The repository's `checkpoints/` folder (of the checkout this binary was built from).
pub fn checkpoints_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints")
}

/// The trained checkpoints in the repository's `checkpoints/` (preset `small` only): the depth
/// model and the no-depth model trained with the same data, steps and seed.
pub fn shipped_checkpoint(preset: &str, depth: bool) -> Result<Option<PathBuf>> {
    if preset != "small" {
        return Ok(None);
    }
    let p = checkpoints_dir().join(if depth { SHIPPED_DEPTH } else { SHIPPED_NO_DEPTH });
    if !p.exists() {
        anyhow::bail!("{}: the shipped checkpoint is not there (this binary was built from that checkout); give --checkpoint FILE, or --checkpoint random for random weights", p.display());
    }
    Ok(Some(p))
}

/// The shipped scheme ablation (preset `small`, no depth): `checkpoints/schemes/small-nodepth-X`
/// for X in A–E, each fine-tuned from the no-depth model with one recipe (README, Training).
pub fn shipped_scheme_checkpoints(preset: &str) -> Result<Vec<PathBuf>> {
    if preset != "small" {
        return Ok(Vec::new());
    }
    let dir = checkpoints_dir().join("schemes");
    let files: Vec<PathBuf> = Scheme::ALL.iter().map(|s| dir.join(format!("small-nodepth-{s}.safetensors"))).collect();
    match files.iter().filter(|p| !p.exists()).count() {
        0 => Ok(files),
        n if n == files.len() => Ok(Vec::new()),
        _ => anyhow::bail!("{}: some of the scheme checkpoints A–E are missing ({}); restore them or pass --checkpoint", dir.display(), files.iter().filter(|p| !p.exists()).map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")),
    }
}

pub const SHIPPED_DEPTH: &str = "small-depth.safetensors";
pub const SHIPPED_NO_DEPTH: &str = "small-nodepth.safetensors";
