//! The text prompts every sequence carries (spec §1.4; upstream models/prompting_utils.py,
//! llava's "phi1.5" conversation template): the system prompt and the user turn, as Phi-1.5's
//! tokenizer (GPT-2's byte-level BPE) gives them (§1.4a). Presets without that vocabulary use
//! placeholder ids of the right counts, and say so.

use super::config::Config;

pub const SYSTEM_PROMPT: &str =
    "A chat between a curious user and an artificial intelligence assistant. The assistant gives helpful, detailed, and polite answers to the user's questions.";
pub const USER_PROMPT: &str = "USER: Before planning, imagine what will happen in the immediate future. ASSISTANT:";

/// Phi-1.5's ids of `SYSTEM_PROMPT` (spec §1.4a).
pub const RELEASED_SYSTEM_IDS: [u32; 28] = [
    32, 8537, 1022, 257, 11040, 2836, 290, 281, 11666, 4430, 8796, 13, 383, 8796, 3607, 7613, 11, 6496, 11, 290, 23507, 7429, 284, 262,
    2836, 338, 2683, 13,
];
/// Phi-1.5's ids of `USER_PROMPT` (spec §1.4a).
pub const RELEASED_USER_IDS: [u32; 18] = [29904, 25, 7413, 5410, 11, 5967, 644, 481, 1645, 287, 262, 7103, 2003, 13, 24994, 8808, 8643, 25];

/// Phi-1.5's text vocabulary (`len(tokenizer)`).
pub const PHI_TEXT_VOCAB: u32 = 50295;

/// The prompt ids a sequence is built with, and where they came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Prompts {
    pub system: Vec<u32>,
    pub user: Vec<u32>,
    /// For the recording's properties and `uniworld layout`.
    pub source: String,
}

impl Prompts {
    /// The released model's ids where `cfg` has Phi-1.5's vocabulary and upstream's prompt
    /// lengths (preset `uniworld_vla`); elsewhere placeholder ids of the layout's counts.
    pub fn for_config(cfg: &Config) -> Prompts {
        let l = &cfg.layout;
        if cfg.vocab.text_vocab == PHI_TEXT_VOCAB
            && l.system_prompt_len == RELEASED_SYSTEM_IDS.len()
            && l.user_prompt_len == RELEASED_USER_IDS.len()
        {
            return Prompts::released();
        }
        Prompts::placeholder(cfg)
    }

    /// Upstream's prompt strings as Phi-1.5 tokenises them.
    pub fn released() -> Prompts {
        Prompts {
            system: RELEASED_SYSTEM_IDS.to_vec(),
            user: RELEASED_USER_IDS.to_vec(),
            source: "upstream's prompts as Phi-1.5 tokenises them (spec §1.4a)".into(),
        }
    }

    /// Fixed ids of the layout's counts, in the text range: for presets with no text tokenizer.
    pub fn placeholder(cfg: &Config) -> Prompts {
        let v = cfg.vocab.text_vocab;
        Prompts {
            system: (0..cfg.layout.system_prompt_len as u32).map(|i| (i * 7 + 3) % v).collect(),
            user: (0..cfg.layout.user_prompt_len as u32).map(|i| (i * 11 + 5) % v).collect(),
            source: format!("placeholder ids (preset `{}` has no text tokenizer): the right counts, not real text", cfg.name),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_released_preset_carries_upstreams_ids_and_the_small_ones_placeholders() {
        let real = Prompts::for_config(&Config::preset("uniworld_vla").unwrap());
        assert_eq!((real.system.len(), real.user.len()), (28, 18));
        assert_eq!(real.system[..3], [32, 8537, 1022]);
        assert_eq!(real, Prompts::released());
        let small = Config::preset("small").unwrap();
        let p = Prompts::for_config(&small);
        assert!(p.source.starts_with("placeholder"));
        assert_eq!((p.system.len(), p.user.len()), (small.layout.system_prompt_len, small.layout.user_prompt_len));
    }
}
