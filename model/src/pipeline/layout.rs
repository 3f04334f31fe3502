//! The sequence as the model will see it (`uniworld layout`): every segment with its first
//! position and length (and the ids of the text segments), the prefix the prefill covers and
//! the KV length at the end of the rollout. The first thing to check when a real checkpoint
//! behaves oddly.

use super::prepare::build_sequence_with;
use crate::error::Result;
use crate::tokenizer::history::HistoryCodes;
use crate::vla::prompts::Prompts;
use crate::vla::sequence::SegmentKind;
use crate::vla::Config;
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct SegmentInfo {
    pub name: String,
    pub kind: SegmentKind,
    pub start: usize,
    pub len: usize,
    /// The ids of a text segment (prompts, task tokens).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ids: Option<Vec<u32>>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Layout {
    pub preset: String,
    pub scheme: String,
    /// Where the prompt ids come from.
    pub prompts: String,
    pub segments: Vec<SegmentInfo>,
    /// Positions the prefill covers (through frame slot 0).
    pub prefix_len: usize,
    /// The KV length once every frame and action has been generated.
    pub total_len: usize,
}

/// `cfg`'s sequence with `prompts` (codes zero: the layout does not depend on them).
pub fn layout(cfg: &Config, prompts: &Prompts) -> Result<Layout> {
    let l = &cfg.layout;
    let zeros = |n: usize| vec![0u32; n];
    let history = HistoryCodes {
        prev_1s_dynamic: vec![zeros(l.dynamic_tokens); l.prev_1s_dynamic_frames],
        prev_2s_context: zeros(l.context_tokens),
        prev_2s_dynamic: vec![zeros(l.dynamic_tokens); l.prev_2s_dynamic_frames],
        current_context: zeros(l.context_tokens),
        current_dynamic: zeros(l.dynamic_tokens),
    };
    let slots = vec![zeros(l.dynamic_tokens); cfg.plan().len()];
    let seq = build_sequence_with(cfg, prompts, &history, &slots)?;
    let text =
        |k: SegmentKind| matches!(k, SegmentKind::TaskTokens | SegmentKind::SystemPrompt | SegmentKind::Sot | SegmentKind::UserPrompt);
    let segments = seq
        .segments
        .iter()
        .map(|s| SegmentInfo {
            name: s.label.clone(),
            kind: s.kind,
            start: s.start,
            len: s.len,
            ids: text(s.kind).then(|| seq.ids[s.start..s.end()].to_vec()),
        })
        .collect();
    Ok(Layout {
        preset: cfg.name.clone(),
        scheme: cfg.scheme.to_string(),
        prompts: prompts.source.clone(),
        segments,
        prefix_len: seq.prefix_len(),
        total_len: seq.len(),
    })
}

impl Layout {
    /// One line per segment.
    pub fn table(&self) -> String {
        let mut out = format!("preset {} scheme {}; prompts: {}\n", self.preset, self.scheme, self.prompts);
        for s in &self.segments {
            let ids = s.ids.as_ref().map(|v| format!("  ids {v:?}")).unwrap_or_default();
            out.push_str(&format!("{:>5} +{:<4} {:?} {}{ids}\n", s.start, s.len, s.kind, s.name));
        }
        out.push_str(&format!("prefix_len {} (the prefill), total_len {} (KV length at the end)\n", self.prefix_len, self.total_len));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_released_layout_has_upstreams_prompts_and_lengths() {
        let cfg = Config::preset("uniworld_vla").unwrap();
        let l = layout(&cfg, &Prompts::for_config(&cfg)).unwrap();
        let text = |k: SegmentKind| l.segments.iter().find(|s| s.kind == k).and_then(|s| s.ids.clone()).unwrap();
        assert_eq!(text(SegmentKind::SystemPrompt), crate::vla::prompts::RELEASED_SYSTEM_IDS);
        assert_eq!(text(SegmentKind::UserPrompt), crate::vla::prompts::RELEASED_USER_IDS);
        assert_eq!((l.prefix_len, l.total_len), (1521, 1755));
    }
}
