//! One branch's rollout, stepped one frame-action pair at a time: `Runner::step` yields the
//! model's output and the frame codes it predicted; `Runner::step_record` also decodes the frame
//! and measures it and the waypoint against the ground truth. The debugger (demo, record, step,
//! compare) and the evaluation both drive it.

use super::codec::FrameCodec;
use super::prepare::{start_rollout, Prepared};
use crate::depth::DepthMode;
use crate::error::Result;
use crate::vla::rollout::{scored_from_queries, Rollout, RolloutOptions, StepOutput};
use crate::vla::sequence::{Segment, SegmentKind};
use crate::vla::UniWorldVla;
use crate::world::geometry::Pose2;
use crate::world::scene::Scene;
use image::RgbImage;
use std::time::{Duration, Instant};

/// A step's output and the dynamic codes (0..dynamic_size) of the frame it predicted.
pub struct Step {
    pub out: StepOutput,
    pub codes: Vec<u32>,
}

/// One frame-action pair, decoded and measured against the ground truth at its frame's time.
pub struct StepRecord {
    pub out: StepOutput,
    pub predicted: RgbImage,
    pub ground_truth: RgbImage,
    pub codes: Vec<u32>,
    /// Per code cell, whether it differs from the previous frame's.
    pub changed: Vec<bool>,
    pub gt_waypoint: Pose2,
    pub psnr: f64,
    pub l2: f64,
    /// Time to decode the predicted frame to RGB.
    pub decode_time: Duration,
    /// (segment group, share of the action query's attention mass), layer- and head-averaged.
    pub attention_groups: Vec<(&'static str, f32)>,
    /// The same attention inside each visible image block, on its token grid.
    pub image_attention: Vec<super::attention_maps::ImageAttention>,
    /// Where the predicted frame looked: its frame pass's attention in each image block.
    pub frame_image_attention: Vec<super::attention_maps::ImageAttention>,
}

pub struct Runner<'m> {
    model: &'m UniWorldVla,
    prepared: &'m Prepared,
    roll: Rollout<'m>,
    /// The codes of the latest frame (the current frame's before the first step).
    prev_codes: Vec<u32>,
    /// Every action query's waypoint (batch row 0), in order of prediction.
    queries: Vec<[f32; 3]>,
    /// Codes fed into frame slots 1.. instead of the imagined frames (teacher forcing).
    given_slots: Option<Vec<Vec<u32>>>,
}

/// What fills the frame slots after the current frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FrameSource {
    /// The frames the model imagines (the rollout as it is).
    #[default]
    Imagined,
    /// The ground-truth frames, tokenised: teacher-forced, so the plan sees the real future.
    GroundTruth,
    /// Imagined as usual, but hidden from the action queries (`RolloutOptions::hide_imagined_frames`).
    Blank,
}

impl FrameSource {
    pub fn describe(self) -> &'static str {
        match self {
            FrameSource::Imagined => "imagined: each frame slot holds the frame the model predicted",
            FrameSource::GroundTruth => "ground truth: each frame slot holds the tokenised ground-truth frame (teacher-forced)",
            FrameSource::Blank => "blank: the action queries do not see the imagined frame slots (the frames are still imagined and shown)",
        }
    }
}

impl<'m> Runner<'m> {
    /// The prefill over `prepared` with depth fused in as `depth` says.
    pub fn start(model: &'m UniWorldVla, prepared: &'m Prepared, depth: DepthMode, opts: RolloutOptions) -> Result<Self> {
        let roll = start_rollout(model, prepared, depth, opts)?;
        Ok(Self { model, prepared, roll, prev_codes: prepared.history.current_dynamic.clone(), queries: Vec::new(), given_slots: None })
    }

    /// Feeds these codes into frame slots 1.. (one per step but the last) instead of the
    /// imagined frames: `ground_truth_slot_codes` for `FrameSource::GroundTruth`.
    pub fn feeding(mut self, slots: Vec<Vec<u32>>) -> Self {
        self.given_slots = Some(slots);
        self
    }

    pub fn is_done(&self) -> bool {
        self.roll.is_done()
    }

    /// Time (tenths after t) of the frame the next step predicts.
    pub fn next_frame_tenths(&self) -> Option<u32> {
        self.roll.next_frame_tenths()
    }

    /// The next frame-action pair and its frame's codes.
    pub fn step(&mut self) -> Result<Step> {
        let tokens = self.model.config.tokens();
        let given =
            self.given_slots.as_ref().and_then(|g| g.get(self.roll.steps_done())).map(|codes| vec![tokens.dynamic_frame_ids(codes)]);
        let out = self.roll.step_feeding(given.as_deref())?;
        let ids = &out.frame_ids[0];
        // `<|sod|> codes <|eod|>`
        let codes: Vec<u32> = ids[1..ids.len() - 1].iter().map(|&id| tokens.dynamic_code(id)).collect();
        self.queries.extend(out.waypoints[0].iter().copied());
        Ok(Step { out, codes })
    }

    /// The next pair with its frame decoded by `codec` and measured against the ground truth.
    pub fn step_record(&mut self, scene: &Scene, codec: &mut FrameCodec) -> Result<StepRecord> {
        let Step { out, codes } = self.step()?;
        let changed: Vec<bool> = codes.iter().zip(&self.prev_codes).map(|(a, b)| a != b).collect();
        let decode_start = Instant::now();
        let predicted = codec.decode(scene, out.frame_tenths, &codes, &self.model.config)?;
        let decode_time = decode_start.elapsed();
        let ground_truth = self.prepared.dynamic_frames[scene.meta.current_frame + out.frame_tenths as usize].rgb.clone();
        let gt_waypoint = scene.meta.future_trajectory[out.frame_tenths as usize - 1];
        let wp = out.waypoint_at_frame(0);
        let l2 = ((wp[0] as f64 - gt_waypoint.x).powi(2) + (wp[1] as f64 - gt_waypoint.y).powi(2)).sqrt();
        let sequence = &self.prepared.sequence;
        let layout = &self.model.config.layout;
        let action = out.attention.as_ref().map(|a| a.averaged());
        let attention_groups =
            action.as_ref().map(|a| attention_by_group(a, &sequence.segments, sequence.prefix_len())).unwrap_or_default();
        let image_attention =
            action.as_ref().map(|a| super::attention_maps::image_attention(a, &sequence.segments, layout)).unwrap_or_default();
        let frame_image_attention = out
            .frame_attention
            .as_ref()
            .map(|a| super::attention_maps::image_attention(&a.averaged(), &sequence.segments, layout))
            .unwrap_or_default();
        self.prev_codes = codes.clone();
        Ok(StepRecord {
            psnr: crate::metrics::video::psnr(&predicted, &ground_truth),
            decode_time,
            predicted,
            ground_truth,
            codes,
            changed,
            gt_waypoint,
            l2,
            attention_groups,
            image_attention,
            frame_image_attention,
            out,
        })
    }

    /// The trajectory scored at the 2 Hz waypoint times so far (each time's latest prediction).
    pub fn scored_waypoints(&self) -> Vec<[f64; 3]> {
        scored_from_queries(&self.model.config, &self.queries).into_iter().map(|w| [w[0] as f64, w[1] as f64, w[2] as f64]).collect()
    }
}

/// The segment group a segment's attention share is counted in.
pub fn segment_group(s: &Segment, prefix_len: usize) -> &'static str {
    match s.kind {
        SegmentKind::TaskTokens | SegmentKind::SystemPrompt => "system prompt",
        SegmentKind::DynamicFrame => "history dynamic frames",
        SegmentKind::ContextFrame => "history context frames",
        SegmentKind::EgoPlaceholder => "ego status",
        SegmentKind::Sot | SegmentKind::UserPrompt => "user prompt",
        SegmentKind::FrameSlot if s.end() <= prefix_len => "current frame",
        SegmentKind::FrameSlot => "imagined frames",
        SegmentKind::ActionGroup => "actions",
    }
}

pub const GROUPS: [&str; 8] = [
    "system prompt",
    "history dynamic frames",
    "history context frames",
    "ego status",
    "user prompt",
    "current frame",
    "imagined frames",
    "actions",
];

/// Attention mass per segment group of one averaged attention row (`QueryAttention::averaged`).
pub fn attention_by_group(averaged: &[f32], segments: &[Segment], prefix_len: usize) -> Vec<(&'static str, f32)> {
    let mut shares = vec![0f32; GROUPS.len()];
    for s in segments {
        let g = GROUPS.iter().position(|&n| n == segment_group(s, prefix_len)).expect("known group");
        shares[g] += averaged.get(s.start..s.end().min(averaged.len())).map_or(0.0, |r| r.iter().sum::<f32>());
    }
    GROUPS.iter().copied().zip(shares).collect()
}
