//! Omni-attention masks built from the segment list (upstream models/prompting_utils.py
//! `create_attention_mask_for_nusc`, models/modeling_showo.py `navsim_alt_gen`).

use super::sequence::{Segment, SegmentKind};
use candle_core::{Device, Result, Tensor};

/// Boolean attention mask, row-major `len x len`, true = row may attend column.
#[derive(Debug, Clone, PartialEq)]
pub struct AllowedMask {
    pub len: usize,
    pub allowed: Vec<bool>,
}

/// Upstream's blocked value: float(int64 min).
pub const BLOCKED: f32 = -9.223_372e18;

/// Which variant of the action-triple rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MaskVariant {
    /// Training: action triples causal among themselves.
    Training,
    /// Inference (navsim_alt_gen): every pass after the prefix sees all cached tokens and its
    /// own tokens bidirectionally, so action triples are bidirectional too.
    Inference { prefix_len: usize },
}

impl AllowedMask {
    /// Causal across segments, bidirectional inside image blocks (delimiters included).
    pub fn build(segments: &[Segment], variant: MaskVariant) -> AllowedMask {
        let len = segments.last().map(|s| s.end()).unwrap_or(0);
        // Per position, the last column it may see.
        let mut last = vec![0usize; len];
        for s in segments {
            let bidirectional = s.kind.is_image_block()
                || matches!(variant, MaskVariant::Inference { prefix_len } if s.start >= prefix_len && s.kind == SegmentKind::ActionGroup);
            for (p, l) in last.iter_mut().enumerate().take(s.end()).skip(s.start) {
                *l = if bidirectional { s.end() - 1 } else { p };
            }
        }
        let mut allowed = vec![false; len * len];
        for (r, &l) in last.iter().enumerate() {
            allowed[r * len..r * len + l + 1].iter_mut().for_each(|a| *a = true);
        }
        AllowedMask { len, allowed }
    }

    /// The `[rows) x [cols)` corner as an additive f32 tensor of shape (1, 1, rows, cols).
    pub fn additive(&self, rows: usize, cols: usize, device: &Device) -> Result<Tensor> {
        let mut v = Vec::with_capacity(rows * cols);
        for r in 0..rows {
            v.extend(self.allowed[r * self.len..r * self.len + cols].iter().map(|&a| if a { 0.0 } else { BLOCKED }));
        }
        Tensor::from_vec(v, (1, 1, rows, cols), device)
    }

    pub fn row_counts(&self) -> Vec<usize> {
        self.allowed.chunks(self.len).map(|r| r.iter().filter(|&&a| a).count()).collect()
    }

    /// Bit-packed rows, little bit order (the fixture's `allowed_packed`).
    pub fn packed(&self) -> Vec<u8> {
        let row_bytes = self.len.div_ceil(8);
        let mut out = vec![0u8; self.len * row_bytes];
        for r in 0..self.len {
            for c in 0..self.len {
                if self.allowed[r * self.len + c] {
                    out[r * row_bytes + c / 8] |= 1 << (c % 8);
                }
            }
        }
        out
    }
}
