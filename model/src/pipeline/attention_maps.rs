//! Where the action query looks inside the images (paper §3, "does the planner look at its
//! imagined frames, and where?"): its attention over each image block's code positions, on the
//! block's own token grid — context frames on the contextual grid, history dynamic frames and
//! frame slots on the dynamic grid. The same for a frame pass (where the predicted frame looks).
//! The values are the model's probabilities averaged over layers and heads
//! (`QueryAttention::averaged`), not re-normalised: a block's cells plus its two delimiters sum
//! to that block's share of the attention.

use crate::vla::sequence::{LayoutConfig, Segment, SegmentKind};

/// One image block's attention map.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageAttention {
    /// Index of the block in the sequence's segments.
    pub segment: usize,
    pub kind: SegmentKind,
    /// Time of the block's frame relative to t (s), where the sequence records it.
    pub time: Option<f64>,
    /// (rows, cols) of the block's token grid.
    pub grid: (usize, usize),
    /// Layer- and head-averaged probability of each code position, row-major over `grid`.
    pub values: Vec<f32>,
}

impl ImageAttention {
    /// The map's total attention mass (its cells only, not the block's delimiters).
    pub fn mass(&self) -> f32 {
        self.values.iter().sum()
    }
}

/// The maps of every image block the query can see (`averaged`: its attention over the keys,
/// averaged over layers and heads; blocks at or past its length are not seen). Blocks are
/// `<|sod|>` / `<|soi|>`, grid codes, `<|eod|>` / `<|eoi|>`; a block of another length is not a
/// grid and is left out.
pub fn image_attention(averaged: &[f32], segments: &[Segment], layout: &LayoutConfig) -> Vec<ImageAttention> {
    let keys = averaged.len();
    segments
        .iter()
        .enumerate()
        .filter_map(|(i, s)| {
            let grid = match s.kind {
                SegmentKind::ContextFrame => layout.context_grid,
                SegmentKind::DynamicFrame | SegmentKind::FrameSlot => layout.dynamic_grid,
                _ => return None,
            };
            let cells = grid.0 * grid.1;
            if s.len != cells + 2 || s.end() > keys {
                return None;
            }
            let values = averaged[s.start + 1..s.start + 1 + cells].to_vec();
            Some(ImageAttention { segment: i, kind: s.kind, time: s.time, grid, values })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seg(kind: SegmentKind, start: usize, len: usize) -> Segment {
        Segment { kind, label: String::new(), time: Some(0.0), start, len }
    }

    #[test]
    fn maps_are_the_probabilities_of_the_code_cells_on_their_grid() {
        let layout = LayoutConfig {
            system_prompt_len: 0,
            user_prompt_len: 0,
            prev_1s_dynamic_frames: 0,
            prev_2s_dynamic_frames: 0,
            context_tokens: 4,
            dynamic_tokens: 2,
            actions: 1,
            context_grid: (2, 2),
            dynamic_grid: (1, 2),
        };
        // [ctx: soi c c c c eoi] [dyn: sod c c eod] [act] [slot beyond the query: sod c c eod]
        let segments = vec![
            seg(SegmentKind::ContextFrame, 0, 6),
            seg(SegmentKind::DynamicFrame, 6, 4),
            seg(SegmentKind::ActionGroup, 10, 1),
            seg(SegmentKind::FrameSlot, 11, 4),
        ];
        let avg: Vec<f32> = vec![0.025, 0.2, 0.1, 0.05, 0.1, 0.025, 0.05, 0.2, 0.15, 0.0, 0.1];
        let maps = image_attention(&avg, &segments, &layout);
        assert_eq!(maps.len(), 2, "the slot after the query is not visible");
        assert_eq!(maps[0].grid, (2, 2));
        assert_eq!(maps[0].values, vec![0.2, 0.1, 0.05, 0.1]);
        assert_eq!(maps[1].values, vec![0.2, 0.15]);
        // Cells plus delimiters = the block's share, exactly as the group shares count it.
        for (m, s) in maps.iter().zip(&segments) {
            let share: f32 = avg[s.start..s.end()].iter().sum();
            let delimiters = avg[s.start] + avg[s.end() - 1];
            assert!((m.mass() + delimiters - share).abs() < 1e-6);
        }
    }
}
