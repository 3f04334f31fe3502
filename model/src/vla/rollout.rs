//! The interleaved rollout (upstream models/modeling_showo.py `navsim_alt_gen`): a prefill over
//! the prompt and the current frame, then per step one frame pass (28 greedy codes in one
//! pass) and one action pass (scheme E: one waypoint; other schemes: the step's group of
//! waypoints, `Config::plan`), over a KV cache.

use super::captured::{CapturedRows, QueryAttention};
use super::mask::{AllowedMask, MaskVariant};
use super::model::UniWorldVla;
use super::phi::{Cache, Capture};
use super::sequence::Sequence;
use candle_core::{DType, IndexOp, Result, Tensor, D};
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Copy)]
pub struct RolloutOptions {
    /// Capture, per layer and head, the attention of each step's action query and of the
    /// frame pass that predicted its frame (`StepOutput::attention`, `frame_attention`).
    pub capture_attention: bool,
    /// Keep every pass's embeddings, hidden states and logits (parity checks).
    pub trace: bool,
    /// Recompute every pass over the whole sequence instead of using the KV cache.
    pub no_cache: bool,
    /// Top-k entries kept per generated position.
    pub top_k: usize,
    /// How a frame pass's logits become codes.
    pub frame_decode: FrameDecode,
    /// Frame passes compute the lm_head over the whole vocabulary, as upstream does, instead
    /// of over the image codes the decoding reads (for benchmarking; a trace always does).
    pub full_logits: bool,
    /// The action queries do not see the imagined frame slots (slots after the prefix): the
    /// counterfactual of `compare --b-frames blank`. Frames are still imagined and decoded.
    pub hide_imagined_frames: bool,
}

impl Default for RolloutOptions {
    fn default() -> Self {
        Self {
            capture_attention: false,
            trace: false,
            no_cache: false,
            top_k: 5,
            frame_decode: FrameDecode::Argmax,
            full_logits: false,
            hide_imagined_frames: false,
        }
    }
}

/// How the frame pass's logits become the next frame's codes.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameDecode {
    /// Upstream: the argmax of every position's logits.
    Argmax,
    /// The argmax of the distribution the weighted loss was fitted to, reweighted back: the
    /// dynamic-weighted CE (α where the code changes, β where it stays) is minimised by
    /// q ∝ w·p, so p ∝ q / w, i.e. the code a position holds now gets + ln(α/β) on its logit
    /// relative to every other code (§8.7's loss; a decode-time correction, not upstream's).
    Unweighted { alpha: f32, beta: f32 },
}

impl FrameDecode {
    /// Logit bonus of the code each position holds now.
    pub fn copy_bonus(self) -> f32 {
        match self {
            FrameDecode::Argmax => 0.0,
            FrameDecode::Unweighted { alpha, beta } => (alpha / beta).ln(),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            FrameDecode::Argmax => "argmax",
            FrameDecode::Unweighted { .. } => "unweighted",
        }
    }
    pub fn describe(self) -> String {
        match self {
            FrameDecode::Argmax => "argmax of the frame logits (upstream)".into(),
            FrameDecode::Unweighted { alpha, beta } => {
                format!("argmax with the loss's dynamic weighting undone (alpha {alpha}, beta {beta}): + ln(alpha/beta) = {:.3} on the logit of the code a position holds now", self.copy_bonus())
            }
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PassKind {
    Prefill,
    Frame,
    Action,
}

/// Tensors of one pass, kept when tracing.
#[derive(Debug, Clone)]
pub struct PassTrace {
    pub kind: PassKind,
    pub embeds: Tensor,
    pub hidden: Tensor,
    pub logits: Tensor,
}

/// What the logits said about each generated position (batch row 0).
#[derive(Debug, Clone, Default)]
pub struct LogitSummary {
    /// Per generated position: the top-k (id, probability) over the generation range.
    pub top_k: Vec<Vec<(u32, f32)>>,
    /// Per generated position: entropy (nats) of the softmax over the generation range.
    pub entropy: Vec<f32>,
}

/// One frame-action step.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// 1..=steps (scheme E: frame t+0.5k and waypoint k).
    pub step: usize,
    /// Steps of the whole rollout (scheme E: 8).
    pub steps_total: usize,
    /// Time of the predicted frame, tenths of a second after t.
    pub frame_tenths: u32,
    /// Per batch row, the 30 ids `<|sod|> 28 <|eod|>` of the predicted frame.
    pub frame_ids: Vec<Vec<u32>>,
    /// Times of the step's waypoints (tenths; scheme E: one, t+0.5k).
    pub waypoint_tenths: Vec<u32>,
    /// Index of the step's first action query (its waypoints are queries first.. in order).
    pub first_query: usize,
    /// Per batch row, (x, y, heading) of each of the step's waypoints.
    pub waypoints: Vec<Vec<[f32; 3]>>,
    pub logits: LogitSummary,
    /// Time of the frame pass (for step 1 this was the prefill).
    pub frame_pass: Duration,
    pub action_pass: Duration,
    /// KV length after this step.
    pub kv_len: usize,
    /// The attention of the step's last action query over every key it sees.
    pub attention: Option<QueryAttention>,
    /// The attention of the pass that predicted the step's frame (the prefill for step 1),
    /// averaged over its code queries: what the predicted frame attends to.
    pub frame_attention: Option<QueryAttention>,
    /// The ids fed into the next frame slot (the predicted frame unless the caller gave
    /// another); None after the last step.
    pub fed_frame_ids: Option<Vec<Vec<u32>>>,
}

pub struct Rollout<'m> {
    model: &'m UniWorldVla,
    opts: RolloutOptions,
    cache: Cache,
    /// Logits of the last frame pass, to be turned into the next frame.
    pending: Option<Tensor>,
    pending_duration: Duration,
    /// The attention of the pass that left `pending`, when captured.
    pending_attention: Option<QueryAttention>,
    steps_done: usize,
    /// For `no_cache`: every embedding so far, and the inference mask of the full sequence.
    all_embeds: Option<Tensor>,
    full_mask: AllowedMask,
    pub traces: Vec<PassTrace>,
    pub prefill_duration: Duration,
    pub prefix_len: usize,
    /// `waypoint_prior` of the ego status, (B, queries, 3), added to the head's output.
    prior: Option<Tensor>,
    /// The scheme's steps (`Config::plan`).
    plan: Vec<super::scheme::StepPlan>,
    /// Action queries used by the steps done.
    queries_done: usize,
    /// `action_query_embeddings` of the ego status, (B, action_queries, H), built once.
    queries: Tensor,
    /// Per batch row, the 30 ids the pending frame pass ran over (`<|sod|>` 28 `<|eod|>`).
    frame_input: Vec<Vec<u32>>,
    /// Key ranges of the imagined frame slots (the slots after the prefix).
    imagined_slots: Vec<std::ops::Range<usize>>,
}

impl<'m> Rollout<'m> {
    /// Runs the prefill over `seq`'s prefix (prompt + the current frame slot).
    /// `ids` is (B, L) (only the prefix is read), `ego` (B, 8).
    pub fn prefill(model: &'m UniWorldVla, seq: &Sequence, ids: &Tensor, ego: &Tensor, opts: RolloutOptions) -> Result<Self> {
        Self::prefill_embeddings(model, seq, model.prefix_embeddings(seq, ids, ego)?, ids, ego, ego, opts)
    }

    /// Runs the prefill over given prefix embeddings (B, prefix, H), e.g. with depth fused in;
    /// `ids` (B, L) and `ego` (B, 8) are what those embeddings were built from (the current
    /// frame's ids for `FrameDecode`, the ego status for the action queries); the waypoint
    /// prior reads `prior_ego` (B, 8), the true ego status where the model's was masked.
    pub fn prefill_embeddings(
        model: &'m UniWorldVla,
        seq: &Sequence,
        embeds: Tensor,
        ids: &Tensor,
        ego: &Tensor,
        prior_ego: &Tensor,
        opts: RolloutOptions,
    ) -> Result<Self> {
        let prefix_len = seq.prefix_len();
        if embeds.dim(1)? != prefix_len {
            candle_core::bail!("prefill embeddings have {} rows, the prefix has {prefix_len}", embeds.dim(1)?);
        }
        if ids.dim(1)? < prefix_len || ids.dim(0)? != embeds.dim(0)? {
            candle_core::bail!("prefill ids are {:?}, expected ({}, >= {prefix_len})", ids.dims(), embeds.dim(0)?);
        }
        if opts.hide_imagined_frames && opts.no_cache {
            candle_core::bail!("hiding the imagined frames needs the KV cache (no_cache is for parity checks)");
        }
        let imagined_slots = seq
            .segments
            .iter()
            .filter(|s| s.kind == super::sequence::SegmentKind::FrameSlot && s.start >= prefix_len)
            .map(|s| s.start..s.end())
            .collect();
        let frame_input = ids.narrow(1, prefix_len - 30, 30)?.to_dtype(DType::U32)?.to_vec2::<u32>()?;
        let device = model.device();
        let full_mask = AllowedMask::build(&seq.segments, MaskVariant::Inference { prefix_len });
        let mask = full_mask.additive(prefix_len, prefix_len, device)?.to_dtype(DType::F32)?;
        let mut cache = model.phi.new_cache(seq.len());
        let start = Instant::now();
        // The current frame slot's code queries predict the first frame.
        let code_rows: Vec<usize> = (prefix_len - 29..prefix_len - 1).collect();
        let capture = if opts.capture_attention { Capture::Rows(&code_rows) } else { Capture::None };
        let out = model.forward(&embeds, Some(&mask), Some(&mut cache), capture)?;
        let pending_attention = QueryAttention::from_layers(&out.attention, CapturedRows::Mean)?;
        let last30 = out.hidden.narrow(1, prefix_len - 30, 30)?;
        let logits = frame_logits(model, &last30, opts.trace || opts.full_logits)?;
        let prefill_duration = start.elapsed();
        let mut traces = Vec::new();
        if opts.trace {
            traces.push(PassTrace { kind: PassKind::Prefill, embeds: embeds.clone(), hidden: last30.clone(), logits: logits.clone() });
        }
        Ok(Self {
            model,
            opts,
            cache,
            pending: Some(logits),
            pending_duration: prefill_duration,
            pending_attention,
            steps_done: 0,
            all_embeds: opts.no_cache.then_some(embeds),
            full_mask,
            traces,
            prefill_duration,
            prefix_len,
            prior: model.waypoint_prior(prior_ego, &model.query_tenths())?,
            plan: model.config.plan(),
            queries_done: 0,
            queries: model.action_query_embeddings(ego)?,
            frame_input,
            imagined_slots,
        })
    }

    pub fn steps_done(&self) -> usize {
        self.steps_done
    }
    pub fn kv_len(&self) -> usize {
        match &self.all_embeds {
            Some(e) => e.dim(1).unwrap_or(0),
            None => self.cache.len(),
        }
    }
    pub fn is_done(&self) -> bool {
        self.steps_done >= self.plan.len()
    }
    /// Steps of the whole rollout.
    pub fn steps_total(&self) -> usize {
        self.plan.len()
    }
    /// Time (tenths after t) of the frame the next step yields; None when done.
    pub fn next_frame_tenths(&self) -> Option<u32> {
        self.plan.get(self.steps_done).map(|p| p.frame)
    }

    /// The additive mask (n, past + n) that hides the imagined frame slots from `n` new tokens.
    fn hiding_imagined(&self, n: usize) -> Result<Tensor> {
        let past = self.cache.len();
        let mut m = vec![0f32; n * (past + n)];
        for r in self.imagined_slots.iter().filter(|r| r.start < past) {
            for row in 0..n {
                m[row * (past + n) + r.start..row * (past + n) + r.end.min(past)].fill(f32::NEG_INFINITY);
            }
        }
        Tensor::from_vec(m, (n, past + n), self.model.device())
    }

    /// One incremental pass over `embeds` (B, n, H): all-zero mask over cache + new tokens, or
    /// `mask` (n, past + n).
    fn pass(&mut self, embeds: &Tensor, capture: Capture) -> Result<(Tensor, Vec<Tensor>)> {
        self.pass_masked(embeds, None, capture)
    }

    fn pass_masked(&mut self, embeds: &Tensor, mask: Option<&Tensor>, capture: Capture) -> Result<(Tensor, Vec<Tensor>)> {
        let n = embeds.dim(1)?;
        match &self.all_embeds {
            None => {
                let out = self.model.forward(embeds, mask, Some(&mut self.cache), capture)?;
                Ok((out.hidden, out.attention))
            }
            Some(prev) => {
                let all = Tensor::cat(&[prev, embeds], 1)?;
                let s = all.dim(1)?;
                let mask = self.full_mask.additive(s, s, self.model.device())?;
                let rows: Vec<usize>;
                let capture = match capture {
                    Capture::Rows(r) => {
                        rows = r.iter().map(|x| x + s - n).collect();
                        Capture::Rows(&rows)
                    }
                    Capture::None => Capture::None,
                };
                let out = self.model.forward(&all, Some(&mask), None, capture)?;
                self.all_embeds = Some(all);
                Ok((out.hidden.narrow(1, s - n, n)?, out.attention))
            }
        }
    }

    /// The next frame-action step.
    pub fn step(&mut self) -> Result<StepOutput> {
        self.step_feeding(None)
    }

    /// The next step, feeding `next_frame` (per batch row the 30 ids `<|sod|> codes <|eod|>`)
    /// into the following frame slot instead of the frame the step predicted — e.g. the
    /// ground-truth frame, teacher-forced (`compare --b-frames ground-truth`).
    pub fn step_feeding(&mut self, next_frame: Option<&[Vec<u32>]>) -> Result<StepOutput> {
        let model = self.model;
        let k = self.steps_done;
        let Some(plan) = self.plan.get(k).cloned() else { candle_core::bail!("rollout already finished after {k} frame-action steps") };
        // The step's frame from the pending frame-pass logits (the prefill or the last step's
        // frame pass always leaves one while steps remain).
        let Some(logits) = self.pending.take() else { candle_core::bail!("no frame pass pending before step {}", k + 1) };
        let frame_pass = self.pending_duration;
        let frame_attention = self.pending_attention.take();
        let frame_ids = model.greedy_frame(&logits, &self.frame_input, self.opts.frame_decode.copy_bonus())?;
        let summary = summarize(&logits, model, self.opts.top_k)?;

        // Action pass k: the step's queries between two `<|act|>`s.
        let start = Instant::now();
        let (first, n) = (self.queries_done, plan.waypoints.len());
        let act = model.action_pass_embeddings(first, n, &self.queries)?;
        let rows: Vec<usize> = (1..=n).collect();
        let capture = if self.opts.capture_attention { Capture::Rows(&rows) } else { Capture::None };
        let hide = if self.opts.hide_imagined_frames { Some(self.hiding_imagined(act.dim(1)?)?) } else { None };
        let (hidden, attention) = self.pass_masked(&act, hide.as_ref(), capture)?;
        let q_hidden = hidden.narrow(1, 1, n)?;
        let wp = match &self.prior {
            Some(p) => (model.waypoints(&q_hidden)? + p.narrow(1, first, n)?)?,
            None => model.waypoints(&q_hidden)?,
        };
        let action_pass = start.elapsed();
        let waypoints: Vec<Vec<[f32; 3]>> =
            wp.to_vec3::<f32>()?.into_iter().map(|row| row.into_iter().map(|r| [r[0], r[1], r[2]]).collect()).collect();
        if self.opts.trace {
            let logits = model.logits(&hidden)?;
            self.traces.push(PassTrace { kind: PassKind::Action, embeds: act, hidden, logits });
        }
        // The step's last query (scheme E: its only one).
        let attention = QueryAttention::from_layers(&attention, CapturedRows::Last)?;
        self.steps_done += 1;
        self.queries_done += n;

        // Frame pass for the next step (not after the last action).
        let mut fed_frame_ids = None;
        if self.steps_done < self.plan.len() {
            let fed = match next_frame {
                Some(f) if f.len() == frame_ids.len() && f.iter().zip(&frame_ids).all(|(a, b)| a.len() == b.len()) => f.to_vec(),
                Some(f) => candle_core::bail!(
                    "step {}: the frame to feed has {} rows of {:?} ids, expected {} of {}",
                    k + 1,
                    f.len(),
                    f.first().map(|r| r.len()),
                    frame_ids.len(),
                    frame_ids.first().map_or(0, |r| r.len())
                ),
                None => frame_ids.clone(),
            };
            let start = Instant::now();
            let ids = Tensor::new(fed.clone(), model.device())?;
            let embeds = model.embed(&ids)?;
            let code_rows: Vec<usize> = (1..embeds.dim(1)? - 1).collect();
            let capture = if self.opts.capture_attention { Capture::Rows(&code_rows) } else { Capture::None };
            let (hidden, captured) = self.pass(&embeds, capture)?;
            let logits = frame_logits(model, &hidden, self.opts.trace || self.opts.full_logits)?;
            self.pending_duration = start.elapsed();
            self.pending_attention = QueryAttention::from_layers(&captured, CapturedRows::Mean)?;
            if self.opts.trace {
                self.traces.push(PassTrace { kind: PassKind::Frame, embeds, hidden, logits: logits.clone() });
            }
            self.pending = Some(logits);
            self.frame_input.clone_from(&fed);
            fed_frame_ids = Some(fed);
        }
        Ok(StepOutput {
            step: k + 1,
            steps_total: self.plan.len(),
            frame_tenths: plan.frame,
            frame_ids,
            waypoint_tenths: plan.waypoints,
            first_query: first,
            waypoints,
            logits: summary,
            frame_pass,
            action_pass,
            kv_len: self.kv_len(),
            attention,
            frame_attention,
            fed_frame_ids,
        })
    }
}

/// The trajectory a rollout's steps predicted at the 2 Hz waypoint times (per batch row, in
/// order), each time's latest prediction (`Scheme::scored_queries`).
pub fn scored_waypoints(config: &super::Config, steps: &[StepOutput]) -> Vec<Vec<[f32; 3]>> {
    let rows = steps.first().map(|s| s.waypoints.len()).unwrap_or(0);
    (0..rows).map(|r| scored_from_queries(config, &steps.iter().flat_map(|s| s.waypoints[r].iter().copied()).collect::<Vec<_>>())).collect()
}

/// The scored 2 Hz waypoints out of every query's prediction of one row, in query order (as
/// many as were predicted so far).
pub fn scored_from_queries(config: &super::Config, queries: &[[f32; 3]]) -> Vec<[f32; 3]> {
    config.scheme.scored_queries(config.layout.actions).iter().filter_map(|&q| queries.get(q).copied()).collect()
}

impl StepOutput {
    /// Row `row`'s waypoint at the step's frame time (every scheme predicts one there), else
    /// its last.
    pub fn waypoint_at_frame(&self, row: usize) -> [f32; 3] {
        let i = self.waypoint_tenths.iter().position(|&t| t == self.frame_tenths).unwrap_or(self.waypoint_tenths.len() - 1);
        self.waypoints[row][i]
    }
}

/// Top-k and entropy over the generation range for the 28 code rows of batch row 0.
/// A frame pass's logits: over the generation range only, which is all its decoding reads
/// (x8 fewer lm_head rows at the released size), or over the whole vocabulary.
fn frame_logits(model: &UniWorldVla, hidden: &Tensor, full: bool) -> Result<Tensor> {
    match full {
        true => model.logits(hidden),
        false => model.code_logits(hidden),
    }
}

fn summarize(logits30: &Tensor, model: &UniWorldVla, top_k: usize) -> Result<LogitSummary> {
    let t = model.config.tokens();
    let range = t.generation_range();
    let n = model.config.layout.dynamic_tokens;
    let inner = model.code_columns(&logits30.i(0)?.narrow(0, 1, n)?)?.contiguous()?;
    let probs = candle_nn::ops::softmax_last_dim(&inner)?;
    let logp = probs.clamp(1e-30, 1.0)?.log()?;
    let entropy = (probs.mul(&logp)?.sum(D::Minus1)? * -1.0)?.to_vec1::<f32>()?;
    let rows = probs.to_vec2::<f32>()?;
    let top_k = rows
        .iter()
        .map(|r| {
            let mut idx: Vec<usize> = (0..r.len()).collect();
            idx.select_nth_unstable_by(top_k.min(r.len()) - 1, |&a, &b| r[b].total_cmp(&r[a]));
            let mut top: Vec<(u32, f32)> = idx[..top_k.min(r.len())].iter().map(|&j| (j as u32 + range.start, r[j])).collect();
            top.sort_by(|a, b| b.1.total_cmp(&a.1));
            top
        })
        .collect();
    Ok(LogitSummary { top_k, entropy })
}
