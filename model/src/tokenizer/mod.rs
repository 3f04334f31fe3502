//! The compressive dual-branch MagVIT-v2 tokenizer (spec §7): contextual frames (256x448) to
//! 448 codes, dynamic frames (128x224) to 28 codes conditioned on two contextual frames, and
//! back. Module tree = `tokenizer/diffusion_pytorch_model.safetensors` key tree. `history`
//! tokenises a scene's history as upstream's lists do; `placeholder` is the stand-in tokenizer
//! the shipped small models were trained on.

pub mod blocks;
pub mod config;
pub mod decoder;
pub mod encoder;
pub mod history;
pub mod lfq;
pub mod magvit;
pub mod placeholder;
pub mod resize;

pub use config::MagvitConfig;
pub use magvit::{Autoencoded, CompressiveMagvit, Parts};
