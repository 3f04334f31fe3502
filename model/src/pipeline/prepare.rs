//! From a scene and a model to rollout inputs (spec §3, §8.3): the tokenised history, the
//! scheme's sequence, the ego feature and the context depth maps; then the prefill.

use super::codec::FrameCodec;
use crate::bail;
use crate::depth::DepthMode;
use crate::error::{Context, Result};
use crate::tokenizer::history::HistoryCodes;
use crate::vla::prompts::Prompts;
use crate::vla::rollout::{Rollout, RolloutOptions};
use crate::vla::scheme::Scheme;
use crate::vla::sequence::{Sequence, SequenceBuilder, SequenceInputs};
use crate::vla::{Config, UniWorldVla};
use crate::world::render::RenderedFrame;
use crate::world::scene::{Command, EgoStatus, Scene};
use candle_core::{Device, Tensor};
use std::sync::Arc;

/// The sequence of `cfg`'s scheme over a scene's tokenised history, with `frame_slots` in its
/// frame slots (slot 0 = the current frame; the rest ground truth when training, placeholders
/// to be overwritten at inference).
pub fn build_sequence(cfg: &Config, history: &HistoryCodes, frame_slots: &[Vec<u32>]) -> Result<Sequence> {
    build_sequence_with(cfg, &Prompts::for_config(cfg), history, frame_slots)
}

/// `build_sequence` with these prompt ids (e.g. from a user's `tokenizer.json`).
pub fn build_sequence_with(cfg: &Config, prompts: &Prompts, history: &HistoryCodes, frame_slots: &[Vec<u32>]) -> Result<Sequence> {
    let (sys, usr) = (&prompts.system, &prompts.user);
    SequenceBuilder::new(cfg.tokens(), &cfg.layout)
        .build(
            cfg.scheme,
            &SequenceInputs {
                system_prompt: sys,
                user_prompt: usr,
                prev_1s_dynamic: &history.prev_1s_dynamic,
                prev_2s_context: &history.prev_2s_context,
                prev_2s_dynamic: &history.prev_2s_dynamic,
                current_context: &history.current_context,
                frame_slots,
            },
        )
        .context("building the sequence")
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
    /// Where the prompt ids came from (`Prompts::source`).
    pub prompts: String,
    /// The model reads the ego status with its velocity and acceleration as 0 (the
    /// `no-kinematics` counterfactual); the waypoint prior still reads `ego`.
    pub kinematics_hidden: bool,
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

    /// The ego status (1, 8) the model's embeddings read: `ego`, or without its kinematics.
    pub fn model_ego(&self) -> Result<Tensor> {
        if !self.kinematics_hidden {
            return Ok(self.ego.clone());
        }
        Ok(Tensor::new(&EgoStatus::without_kinematics(self.ego_feature), &Device::Cpu)?.unsqueeze(0)?)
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
    prepare_with(scene, cfg, &Prompts::for_config(cfg), codec, depth)
}

/// `prepare` with these prompt ids.
pub fn prepare_with(scene: &Scene, cfg: &Config, prompts: &Prompts, codec: &mut FrameCodec, depth: DepthMode) -> Result<Prepared> {
    let now = scene.meta.current_frame;
    let plan = cfg.plan();
    let horizon = plan.iter().map(|p| p.frame).max().unwrap_or(0) as usize;
    if now < 19 || scene.frames.len() <= now + horizon {
        bail!(
            "scene `{}`: needs 20 history frames and {horizon} future frames (current frame {now}, {} frames)",
            scene.meta.name,
            scene.frames.len()
        );
    }
    let dynamic_frames: Vec<RenderedFrame> = (0..scene.frames.len()).map(|i| scene.dynamic_frame(i)).collect();
    let rgb: Vec<image::RgbImage> = dynamic_frames.iter().map(|f| f.rgb.clone()).collect();
    let history = codec.tokenize(scene, &rgb, cfg)?;
    let mut slots = vec![vec![0u32; cfg.layout.dynamic_tokens]; plan.len()];
    slots[0] = history.current_dynamic.clone();
    let sequence = build_sequence_with(cfg, prompts, &history, &slots)?;
    let ids = Tensor::new(sequence.ids.as_slice(), &Device::Cpu)?.unsqueeze(0)?;
    let ego_feature = scene.meta.ego_status.feature();
    let ego = Tensor::new(&ego_feature, &Device::Cpu)?.unsqueeze(0)?;
    // The sequence's two context intervals hold frames now-8 and now (spec §8.3).
    let context_depth = if depth.needs_depth() { Some(depth_tensor(scene, &[now - 8, now])?) } else { None };
    Ok(Prepared {
        scheme: cfg.scheme,
        sequence,
        ids,
        ego,
        ego_feature,
        dynamic_frames: Arc::new(dynamic_frames),
        history,
        context_depth,
        prompts: prompts.source.clone(),
        kinematics_hidden: false,
    })
}

/// The ground-truth codes of the frame slots after the first (slot k holds the frame at its
/// step's input time), tokenised with the context pair of that input's second (spec §3.1,
/// scheme E: pair floor(k/2)) — what training teacher-forces and `--b-frames ground-truth`
/// feeds.
pub fn ground_truth_slot_codes(scene: &Scene, cfg: &Config, codec: &mut FrameCodec, prep: &Prepared) -> Result<Vec<Vec<u32>>> {
    let rgb: Vec<image::RgbImage> = prep.dynamic_frames.iter().map(|f| f.rgb.clone()).collect();
    let plan = cfg.plan();
    let frames: Vec<(u32, usize)> = plan.iter().skip(1).map(|p| (p.input, (p.input / 10) as usize)).collect();
    codec.future_codes(scene, &rgb, cfg, &frames)
}

/// Starts the rollout: prefix embeddings, depth fused in as `depth` says, then the prefill.
pub fn start_rollout<'m>(model: &'m UniWorldVla, prep: &Prepared, depth: DepthMode, opts: RolloutOptions) -> Result<Rollout<'m>> {
    let seen_ego = prep.model_ego()?;
    let embeds = model.prefix_embeddings(&prep.sequence, &prep.ids, &seen_ego)?;
    let embeds = match (depth, &prep.context_depth) {
        (DepthMode::Off, _) => embeds,
        (_, None) => bail!("depth mode {} needs the context depth maps", depth.name()),
        (mode, Some(d)) => {
            let fused = model.fuse_context_depth(&embeds, &prep.sequence, &model.context_depth_tokens(d)?)?;
            // upstream-release computes the fusion and feeds the raw embeddings (spec §8.6).
            if mode == DepthMode::Paper {
                fused
            } else {
                embeds
            }
        }
    };
    Ok(Rollout::prefill_embeddings(model, &prep.sequence, embeds, &prep.ids, &seen_ego, &prep.ego, opts)?)
}
