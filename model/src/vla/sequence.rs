//! Interleaved sequence layout (upstream models/prompting_utils.py `navsim_alt_prompt`) and
//! the named segments the attention mask and the debugger are built from.

use super::scheme::{seconds, Scheme};
use super::tokens::{Special, TokenSpace};
use serde::{Deserialize, Serialize};

/// Sequence layout of scheme E (`navsim_alt`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayoutConfig {
    pub system_prompt_len: usize,
    pub user_prompt_len: usize,
    pub prev_1s_dynamic_frames: usize,
    pub prev_2s_dynamic_frames: usize,
    pub context_tokens: usize,
    pub dynamic_tokens: usize,
    /// 2 Hz waypoints of the rollout (8 = 4 s); scheme E has one frame-action pair per waypoint.
    pub actions: usize,
    /// Contextual latent grid (rows, cols) and dynamic grid after patch compression.
    pub context_grid: (usize, usize),
    pub dynamic_grid: (usize, usize),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SegmentKind {
    TaskTokens,
    SystemPrompt,
    /// A 128x224 history frame `<|sod|> 28 codes <|eod|>` (bidirectional inside).
    DynamicFrame,
    /// A 256x448 history frame `<|soi|> 448 codes <|eoi|>` (bidirectional inside).
    ContextFrame,
    /// The `<|act|>` whose embedding is replaced by the ego MLP.
    EgoPlaceholder,
    Sot,
    UserPrompt,
    /// Frame slot k of the rollout: its input frame (scheme E: t+0.5k), whose logits predict
    /// the step's frame (E: t+0.5(k+1)).
    FrameSlot,
    /// `<|act|> query… <|act|>`: one query per waypoint of the step (E: a triple, one query).
    ActionGroup,
}

impl SegmentKind {
    /// Image blocks attend bidirectionally inside themselves.
    pub fn is_image_block(self) -> bool {
        matches!(self, SegmentKind::DynamicFrame | SegmentKind::ContextFrame | SegmentKind::FrameSlot)
    }
}

/// A named run of positions `[start, start + len)`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Segment {
    pub kind: SegmentKind,
    pub label: String,
    /// Time of the frame/action relative to t (s), where meaningful.
    pub time: Option<f64>,
    pub start: usize,
    pub len: usize,
}

impl Segment {
    pub fn end(&self) -> usize {
        self.start + self.len
    }
}

/// Token inputs of one sample for the sequence builder.
#[derive(Debug, Clone)]
pub struct SequenceInputs<'a> {
    pub system_prompt: &'a [u32],
    pub user_prompt: &'a [u32],
    /// Dynamic codes (raw, 0..dynamic_size) of the prev-1s frames t-1.9 .. t-1.1.
    pub prev_1s_dynamic: &'a [Vec<u32>],
    /// Contextual codes of the prev-2s context frame #1 (t-0.8).
    pub prev_2s_context: &'a [u32],
    /// Dynamic codes of the prev-2s frames t-0.9 .. t-0.1.
    pub prev_2s_dynamic: &'a [Vec<u32>],
    /// Contextual codes of the current context frame (t).
    pub current_context: &'a [u32],
    /// Dynamic codes of frame slots: slot 0 is the current frame t; later slots hold ground
    /// truth (training) or are placeholders to be overwritten (inference).
    pub frame_slots: &'a [Vec<u32>],
}

/// Ids plus segments.
#[derive(Debug, Clone)]
pub struct Sequence {
    pub ids: Vec<u32>,
    pub segments: Vec<Segment>,
}

impl Sequence {
    pub fn len(&self) -> usize {
        self.ids.len()
    }
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
    pub fn find(&self, kind: SegmentKind) -> impl Iterator<Item = &Segment> {
        self.segments.iter().filter(move |s| s.kind == kind)
    }
    /// Position of the ego placeholder (first `<|sot|>` − 1).
    pub fn ego_position(&self) -> usize {
        self.find(SegmentKind::EgoPlaceholder).next().map(|s| s.start).expect("layout has an ego placeholder")
    }
    /// Positions of the action queries (inside each group's outer `<|act|>`s), in order.
    pub fn action_query_positions(&self) -> Vec<usize> {
        self.find(SegmentKind::ActionGroup).flat_map(|s| s.start + 1..s.end() - 1).collect()
    }
    /// Inference prefix length: up to and including frame slot 0 (second `<|sot|>` + 31).
    pub fn prefix_len(&self) -> usize {
        self.find(SegmentKind::FrameSlot).next().map(|s| s.end()).expect("layout has frame slot 0")
    }
    /// Frame-slot positions (sod..eod) of all slots, in order: the frame-loss positions.
    pub fn frame_positions(&self) -> Vec<usize> {
        self.find(SegmentKind::FrameSlot).flat_map(|s| s.start..s.end()).collect()
    }
}

/// Builds the sequence of a scheme.
pub struct SequenceBuilder<'a> {
    tokens: TokenSpace,
    layout: &'a LayoutConfig,
    ids: Vec<u32>,
    segments: Vec<Segment>,
}

impl<'a> SequenceBuilder<'a> {
    pub fn new(tokens: TokenSpace, layout: &'a LayoutConfig) -> Self {
        Self { tokens, layout, ids: Vec::new(), segments: Vec::new() }
    }

    fn push(&mut self, kind: SegmentKind, label: String, time: Option<f64>, ids: impl IntoIterator<Item = u32>) {
        let start = self.ids.len();
        self.ids.extend(ids);
        self.segments.push(Segment { kind, label, time, start, len: self.ids.len() - start });
    }

    fn dynamic_frame(&self, codes: &[u32]) -> Vec<u32> {
        self.tokens.dynamic_frame_ids(codes)
    }

    fn context_frame(&self, codes: &[u32]) -> Vec<u32> {
        let t = &self.tokens;
        std::iter::once(t.special(Special::Soi))
            .chain(codes.iter().map(|&c| t.context_id(c)))
            .chain(std::iter::once(t.special(Special::Eoi)))
            .collect()
    }

    /// Lays out the full scheme-E sequence (training form; inference uses its prefix).
    pub fn scheme_e(self, inp: &SequenceInputs) -> Result<Sequence, String> {
        self.build(Scheme::E, inp)
    }

    /// Lays out the full sequence of `scheme` (training form; inference uses its prefix): the
    /// shared prompt and history, then per step its frame slot and action group.
    pub fn build(mut self, scheme: Scheme, inp: &SequenceInputs) -> Result<Sequence, String> {
        let l = self.layout;
        let plan = scheme.plan(l.actions);
        let check = |what: &str, got: usize, want: usize| {
            if got != want {
                Err(format!("{what}: got {got}, expected {want}"))
            } else {
                Ok(())
            }
        };
        check("system prompt tokens", inp.system_prompt.len(), l.system_prompt_len)?;
        check("user prompt tokens", inp.user_prompt.len(), l.user_prompt_len)?;
        check("prev-1s dynamic frames", inp.prev_1s_dynamic.len(), l.prev_1s_dynamic_frames)?;
        check("prev-2s dynamic frames", inp.prev_2s_dynamic.len(), l.prev_2s_dynamic_frames)?;
        check("prev-2s context codes", inp.prev_2s_context.len(), l.context_tokens)?;
        check("current context codes", inp.current_context.len(), l.context_tokens)?;
        check(&format!("frame slots of scheme {scheme}"), inp.frame_slots.len(), plan.len())?;
        for f in inp.prev_1s_dynamic.iter().chain(inp.prev_2s_dynamic).chain(inp.frame_slots) {
            check("dynamic codes per frame", f.len(), l.dynamic_tokens)?;
        }
        let t = self.tokens;
        self.push(SegmentKind::TaskTokens, "task <|mmu|><|t2d|>".into(), None, [t.special(Special::Mmu), t.special(Special::T2d)]);
        self.push(SegmentKind::SystemPrompt, "system prompt".into(), None, inp.system_prompt.iter().copied());
        for (i, f) in inp.prev_1s_dynamic.iter().enumerate() {
            let time = -1.9 + 0.1 * i as f64;
            let ids = self.dynamic_frame(f);
            self.push(SegmentKind::DynamicFrame, format!("history dyn {}", fmt_time(time)), Some(round1(time)), ids);
        }
        let ids = self.context_frame(inp.prev_2s_context);
        self.push(SegmentKind::ContextFrame, "history ctx t-0.8".into(), Some(-0.8), ids);
        let n2 = inp.prev_2s_dynamic.len();
        for (i, f) in inp.prev_2s_dynamic.iter().enumerate() {
            let time = -0.1 * (n2 - i) as f64;
            let ids = self.dynamic_frame(f);
            self.push(SegmentKind::DynamicFrame, format!("history dyn {}", fmt_time(time)), Some(round1(time)), ids);
        }
        let ids = self.context_frame(inp.current_context);
        self.push(SegmentKind::ContextFrame, "current ctx t".into(), Some(0.0), ids);
        self.push(SegmentKind::EgoPlaceholder, "ego status".into(), Some(0.0), [t.special(Special::Act)]);
        self.push(SegmentKind::Sot, "<|sot|>".into(), None, [t.sot()]);
        self.push(SegmentKind::UserPrompt, "user prompt".into(), None, inp.user_prompt.iter().copied());
        self.push(SegmentKind::Sot, "<|sot|>".into(), None, [t.sot()]);
        let act = t.special(Special::Act);
        for (k, (f, step)) in inp.frame_slots.iter().zip(&plan).enumerate() {
            let ids = self.dynamic_frame(f);
            let time = seconds(step.input);
            self.push(SegmentKind::FrameSlot, format!("frame {k} (t+{time:.1})"), Some(time), ids);
            let last = seconds(*step.waypoints.last().expect("a step predicts a waypoint"));
            let times: Vec<String> = step.waypoints.iter().map(|&w| format!("t+{:.1}", seconds(w))).collect();
            self.push(
                SegmentKind::ActionGroup,
                format!("action {k} ({})", times.join(", ")),
                Some(last),
                std::iter::repeat_n(act, step.waypoints.len() + 2),
            );
        }
        Ok(Sequence { ids: self.ids, segments: self.segments })
    }
}

fn round1(v: f64) -> f64 {
    (v * 10.0).round() / 10.0
}

fn fmt_time(t: f64) -> String {
    if t.abs() < 1e-9 {
        "t".into()
    } else {
        format!("t{:+.1}", t)
    }
}
