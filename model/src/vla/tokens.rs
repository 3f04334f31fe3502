//! The unified token space (upstream training/fine-tune_navsim.py, models/prompting_utils.py,
//! data_utils/prepare_input_ids.py): text ids, special tokens, contextual and dynamic codes.

use serde::{Deserialize, Serialize};

/// Sizes that define the unified token space (see [`TokenSpace`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct VocabConfig {
    /// Stock text tokenizer length (phi-1_5: 50295), before `[PAD]` and the 9 specials.
    pub text_vocab: u32,
    /// `<|endoftext|>` id, used as both `<|sot|>` and `<|eot|>`.
    pub endoftext_id: u32,
    /// Contextual codebook size (num_vq_embeddings).
    pub codebook_size: u32,
    /// Dynamic codebook rows appended by `resize_dynamic_size`.
    pub dynamic_size: u32,
}

/// Special tokens in the order upstream appends them after the text vocabulary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Special {
    Pad,
    Soi,
    Eoi,
    Sod,
    Eod,
    T2i,
    Mmu,
    T2d,
    Act,
    Lvg,
}

/// Id arithmetic of the unified vocabulary. For the released model: text 0..50294,
/// `[PAD]` 50295, specials 50296..50304, contextual code c -> 50305 + c (but c = 0 -> 0),
/// dynamic code d -> 58497 + d, 66 690 rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TokenSpace {
    pub vocab: VocabConfig,
}

impl TokenSpace {
    pub fn new(vocab: VocabConfig) -> Self {
        Self { vocab }
    }

    pub fn special(&self, s: Special) -> u32 {
        self.vocab.text_vocab + s as u32
    }
    pub fn sot(&self) -> u32 {
        self.vocab.endoftext_id
    }
    /// `len(tokenizer)` after `[PAD]` and the 9 specials (50305).
    pub fn tokenizer_len(&self) -> u32 {
        self.vocab.text_vocab + 10
    }
    /// Show-o `vocab_size` (58498): also the first id the frame pass may generate.
    pub fn vocab_size(&self) -> u32 {
        self.tokenizer_len() + self.vocab.codebook_size + 1
    }
    pub fn total_rows(&self) -> u32 {
        self.vocab_size() + self.vocab.dynamic_size
    }

    /// Contextual code -> id. Upstream's quirk: code 0 is not shifted and becomes text id 0.
    pub fn context_id(&self, code: u32) -> u32 {
        if code == 0 {
            0
        } else {
            code + self.tokenizer_len()
        }
    }
    /// Dynamic code -> id (code + codebook + len(tokenizer)); code 0 shares the mask-token row.
    pub fn dynamic_id(&self, code: u32) -> u32 {
        code + self.vocab.codebook_size + self.tokenizer_len()
    }
    /// A dynamic frame's ids: `<|sod|>`, its codes, `<|eod|>`.
    pub fn dynamic_frame_ids(&self, codes: &[u32]) -> Vec<u32> {
        std::iter::once(self.special(Special::Sod))
            .chain(codes.iter().map(|&c| self.dynamic_id(c)))
            .chain(std::iter::once(self.special(Special::Eod)))
            .collect()
    }
    /// Id -> contextual code, as `detokenize` does (clamped).
    pub fn context_code(&self, id: u32) -> u32 {
        (id as i64 - self.tokenizer_len() as i64).clamp(0, self.vocab.codebook_size as i64 - 1) as u32
    }
    /// Id -> dynamic code, as `detokenize` does (clamped).
    pub fn dynamic_code(&self, id: u32) -> u32 {
        (id as i64 - self.tokenizer_len() as i64 - self.vocab.codebook_size as i64).clamp(0, self.vocab.dynamic_size as i64 - 1) as u32
    }
    /// Range of ids the frame pass's argmax runs over.
    pub fn generation_range(&self) -> std::ops::Range<u32> {
        self.vocab_size()..self.total_rows()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vla::config::Config;

    #[test]
    fn released_layout_ids() {
        let t = Config::uniworld_vla().tokens();
        assert_eq!(t.special(Special::Pad), 50295);
        assert_eq!(t.special(Special::Soi), 50296);
        assert_eq!(t.special(Special::Act), 50303);
        assert_eq!(t.vocab_size(), 58498);
        assert_eq!(t.total_rows(), 66690);
        assert_eq!(t.context_id(0), 0);
        assert_eq!(t.context_id(5), 50310);
        assert_eq!(t.dynamic_id(0), 58497);
        assert_eq!(t.dynamic_code(66689), 8191);
        assert_eq!(t.context_code(t.context_id(77)), 77);
        assert_eq!(t.dynamic_code(t.dynamic_id(77)), 77);
    }
}
