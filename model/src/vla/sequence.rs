//! Interleaved sequence layout (upstream models/prompting_utils.py `navsim_alt_prompt`) and
//! the named segments the attention mask and the debugger are built from.

use super::config::LayoutConfig;
use super::tokens::{Special, TokenSpace};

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

/// Generation scheme: the order of future frames and actions after the prompt (paper Table 4).
/// Only E exists in upstream's code; A–D have nothing but their one-line names in the paper,
/// so their layouts here are uniworld's reading of those names (`Scheme::reading`), built on
/// the same token vocabulary, mask rule and heads as E. Times are in tenths of a second after t;
/// the doc lines below describe the 4 s (8-waypoint) rollout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Scheme {
    /// Cross-frequency alternation: frames at 1 Hz, actions at 2 Hz (two waypoints per frame).
    A,
    /// High-frequency actions–frames: [frame, action] pairs at 10 Hz (40 pairs over 4 s).
    B,
    /// Hybrid dense-then-coarse: 10 Hz pairs over the first second, then 2 Hz pairs.
    C,
    /// Sliding 1 s action windows: a 2 Hz frame, then the two waypoints of the next second.
    D,
    /// 2 Hz aligned interleaving (upstream `navsim_alt`): [frame k, action k] x 8.
    #[default]
    E,
}

/// One step of a scheme's rollout: a frame slot holding the frame at `input` (tenths of a
/// second after t; 0 = the current frame) whose logits predict the frame at `frame`, then one
/// action group `<|act|> q… <|act|>` predicting the waypoints at `waypoints`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StepPlan {
    pub input: u32,
    pub frame: u32,
    pub waypoints: Vec<u32>,
}

/// The 2 Hz waypoint times t+0.5 … t+0.5n s, in tenths (NAVSIM: n = 8, up to 4 s).
pub fn waypoint_tenths(n: usize) -> Vec<u32> {
    (1..=n as u32).map(|k| 5 * k).collect()
}

impl Scheme {
    pub const ALL: [Scheme; 5] = [Scheme::A, Scheme::B, Scheme::C, Scheme::D, Scheme::E];

    pub fn letter(self) -> &'static str {
        match self {
            Scheme::A => "A",
            Scheme::B => "B",
            Scheme::C => "C",
            Scheme::D => "D",
            Scheme::E => "E",
        }
    }

    /// The paper's name (Table 4).
    pub fn paper_name(self) -> &'static str {
        match self {
            Scheme::A => "cross-frequency alternation",
            Scheme::B => "high-frequency actions-frames (10 Hz)",
            Scheme::C => "hybrid dense-then-coarse",
            Scheme::D => "sliding 1 s action windows",
            Scheme::E => "2 Hz aligned interleaving",
        }
    }

    /// How the layout reads the name (E: upstream's code; A–D: uniworld's reading), for 4 s.
    pub fn reading(self) -> &'static str {
        match self {
            Scheme::A => "uniworld's reading: 4 x [frame at 1 Hz, action group of the 2 waypoints up to that frame]",
            Scheme::B => "uniworld's reading: 40 x [frame, waypoint] at 10 Hz; scored on the 2 Hz waypoints",
            Scheme::C => "uniworld's reading: 10 x [frame, waypoint] at 10 Hz over 0-1 s, then 6 x [frame, waypoint] at 2 Hz",
            Scheme::D => "uniworld's reading: 8 x [frame at 2 Hz, action group of the next 1 s (2 waypoints, the last clipped at 4 s)]; each time's latest prediction is scored",
            Scheme::E => "upstream navsim_alt: 8 x [frame, waypoint] at 2 Hz",
        }
    }

    /// The steps of a rollout over `waypoints` 2 Hz waypoints (horizon 0.5 · waypoints s).
    pub fn plan(self, waypoints: usize) -> Vec<StepPlan> {
        let horizon = 5 * waypoints as u32;
        let pair = |input: u32, frame: u32| StepPlan { input, frame, waypoints: vec![frame] };
        let within = |times: [u32; 2]| times.into_iter().filter(|&w| w <= horizon).collect::<Vec<_>>();
        match self {
            Scheme::A => (0..horizon.div_ceil(10)).map(|k| StepPlan { input: 10 * k, frame: (10 * (k + 1)).min(horizon), waypoints: within([10 * k + 5, 10 * k + 10]) }).collect(),
            Scheme::B => (0..horizon).map(|k| pair(k, k + 1)).collect(),
            Scheme::C => {
                let dense = horizon.min(10);
                (0..dense).map(|k| pair(k, k + 1)).chain((dense..horizon).step_by(5).map(|t| pair(t, t + 5))).collect()
            }
            Scheme::D => (0..waypoints as u32).map(|k| StepPlan { input: 5 * k, frame: 5 * (k + 1), waypoints: within([5 * (k + 1), 5 * (k + 2)]) }).collect(),
            Scheme::E => (0..waypoints as u32).map(|k| pair(5 * k, 5 * (k + 1))).collect(),
        }
    }

    /// The waypoint time (tenths) of each action query a rollout uses, in order of prediction.
    pub fn query_tenths(self, waypoints: usize) -> Vec<u32> {
        self.plan(waypoints).into_iter().flat_map(|s| s.waypoints).collect()
    }

    /// Action queries a rollout uses: one per predicted waypoint.
    pub fn queries(self, waypoints: usize) -> usize {
        self.query_tenths(waypoints).len()
    }

    /// For each 2 Hz waypoint, the query whose prediction is scored: the latest one made for
    /// that time (it has seen the most frames).
    pub fn scored_queries(self, waypoints: usize) -> Vec<usize> {
        let times = self.query_tenths(waypoints);
        waypoint_tenths(waypoints).into_iter().map(|t| times.iter().rposition(|&w| w == t).expect("every scheme predicts each 2 Hz waypoint")).collect()
    }
}

impl std::str::FromStr for Scheme {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Scheme::ALL.into_iter().find(|x| x.letter().eq_ignore_ascii_case(s.trim())).ok_or_else(|| format!("unknown scheme `{s}` (known: A, B, C, D, E)"))
    }
}

impl std::fmt::Display for Scheme {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.letter())
    }
}

/// Seconds of a time in tenths.
pub fn seconds(tenths: u32) -> f64 {
    tenths as f64 / 10.0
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
        let t = &self.tokens;
        std::iter::once(t.special(Special::Sod)).chain(codes.iter().map(|&c| t.dynamic_id(c))).chain(std::iter::once(t.special(Special::Eod))).collect()
    }

    fn context_frame(&self, codes: &[u32]) -> Vec<u32> {
        let t = &self.tokens;
        std::iter::once(t.special(Special::Soi)).chain(codes.iter().map(|&c| t.context_id(c))).chain(std::iter::once(t.special(Special::Eoi))).collect()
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
            self.push(SegmentKind::ActionGroup, format!("action {k} ({})", times.join(", ")), Some(last), std::iter::repeat_n(act, step.waypoints.len() + 2));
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
