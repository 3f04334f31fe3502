//! The placeholder tokenizer the shipped small models were trained on (not MagVIT-v2):
//! `codes`, LFQ-style signs of a frozen random projection of each latent cell's mean colours
//! (as BEST-RQ's quantiser), and `decoder`, a small trained conditional decoder that maps a
//! predicted code grid over the context frame back to a frame.

pub mod codes;
pub mod decoder;

pub use codes::{CodeColors, EncodedFrame, PatchCodes};
pub use decoder::{PatchDecoder, PatchDecoderConfig};
