//! Prompt ids from a user's Hugging Face `tokenizer.json` (`--text-tokenizer`), through the
//! `tokenizers` crate (the ecosystem's implementation, not a hand-written BPE). A file that gives
//! other ids for the preset's prompts than the preset's own is refused unless the user asks for
//! its ids; the layout's prompt lengths are fixed either way.

use crate::bail;
use crate::error::Result;
use crate::vla::prompts::{Prompts, SYSTEM_PROMPT, USER_PROMPT};
use crate::vla::Config;
use std::path::Path;

/// A `tokenizer.json` (Phi-1.5's is 2 MB) larger than this is refused.
const MAX_TOKENIZER_BYTES: u64 = 64 << 20;

/// The prompts as `path` tokenises them for `cfg`; `use_its_ids` takes them even where they
/// differ from the preset's (`--prompt-ids-from-tokenizer`).
pub fn prompts_from_tokenizer(path: &Path, cfg: &Config, use_its_ids: bool) -> Result<Prompts> {
    let bytes = crate::files::read_bounded(path, MAX_TOKENIZER_BYTES, "tokenizer.json")?;
    let tok =
        tokenizers::Tokenizer::from_bytes(&bytes).map_err(|e| crate::err!("{}: not a Hugging Face tokenizer.json: {e}", path.display()))?;
    let encode = |text: &str| -> Result<Vec<u32>> {
        Ok(tok.encode(text, false).map_err(|e| crate::err!("{}: cannot tokenise the prompt: {e}", path.display()))?.get_ids().to_vec())
    };
    let (system, user) = (encode(SYSTEM_PROMPT)?, encode(USER_PROMPT)?);
    let own = Prompts::for_config(cfg);
    let differs = |name: &str, got: &[u32], want: &[u32]| -> Option<String> {
        (got != want).then(|| {
            let at = got.iter().zip(want).position(|(a, b)| a != b).unwrap_or(got.len().min(want.len()));
            format!("{name}: {} ids, first difference at {at} ({:?} vs {:?})", got.len(), got.get(at), want.get(at))
        })
    };
    let diffs: Vec<String> =
        [differs("system prompt", &system, &own.system), differs("user prompt", &user, &own.user)].into_iter().flatten().collect();
    if !diffs.is_empty() && !use_its_ids {
        bail!(
            "{}: tokenises the prompts differently from preset `{}`'s ids ({}): {}; pass --prompt-ids-from-tokenizer to use its ids",
            path.display(),
            cfg.name,
            own.source,
            diffs.join("; ")
        );
    }
    let l = &cfg.layout;
    if (system.len(), user.len()) != (l.system_prompt_len, l.user_prompt_len) {
        bail!(
            "{}: gives {} system and {} user prompt ids; preset `{}`'s layout holds {} and {}",
            path.display(),
            system.len(),
            user.len(),
            cfg.name,
            l.system_prompt_len,
            l.user_prompt_len
        );
    }
    if let Some(id) = system.iter().chain(&user).find(|&&id| id >= cfg.vocab.text_vocab) {
        bail!("{}: id {id} is beyond the preset's text vocabulary of {}", path.display(), cfg.vocab.text_vocab);
    }
    let source = if diffs.is_empty() {
        format!("{} (tokenised by {}, equal to them)", own.source, path.display())
    } else {
        format!("tokenised by {}", path.display())
    };
    Ok(Prompts { system, user, source })
}
