//! Tokenizer configuration (spec §7; upstream `Compressive_magvit_v2` constructor defaults).

use serde::{Deserialize, Serialize};

/// Sizes of a dual-branch MagVIT-v2. Every shape of the module tree follows from these.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MagvitConfig {
    pub name: String,
    /// Base channel count (`ch`).
    pub ch: usize,
    pub encoder_ch_mult: Vec<usize>,
    pub encoder_num_res_blocks: Vec<usize>,
    pub decoder_ch_mult: Vec<usize>,
    pub decoder_num_res_blocks: Vec<usize>,
    /// LFQ bits = latent channels (13 -> 8192 codes).
    pub z_channels: usize,
    /// Dynamic patch compression (2 -> 2x2 patches of the dynamic latent).
    pub patch_size: usize,
    /// Hidden width of `dy_quant_l_in` / `dy_quant_l_out`.
    pub dy_quant_hidden: usize,
    /// Contextual frame (height, width), e.g. 256x448.
    pub context_hw: (usize, usize),
    /// Dynamic frame (height, width), e.g. 128x224.
    pub dynamic_hw: (usize, usize),
    /// Context encoder: downsample outputs with height <= this become cond features.
    pub context_encoder_max_att: usize,
    /// Context decoder: upsample outputs with height <= this become cond features.
    pub context_decoder_max_att: usize,
    /// Conditional encoder: attention triple after downsamples with height <= this (dynamic h / 16).
    pub cond_encoder_max_att: usize,
    /// Conditional decoder: attention triple after upsamples with height <= this (dynamic h / 8).
    pub cond_decoder_max_att: usize,
}

impl MagvitConfig {
    /// The released tokenizer (`tokenizer/diffusion_pytorch_model.safetensors`, 904 tensors).
    pub fn released() -> Self {
        Self {
            name: "released".into(),
            ch: 128,
            encoder_ch_mult: vec![1, 2, 2, 4, 4],
            encoder_num_res_blocks: vec![4, 3, 4, 3, 4],
            decoder_ch_mult: vec![1, 1, 2, 2, 4],
            decoder_num_res_blocks: vec![4, 4, 3, 4, 3],
            z_channels: 13,
            patch_size: 2,
            dy_quant_hidden: 512,
            context_hw: (256, 448),
            dynamic_hw: (128, 224),
            context_encoder_max_att: 32,
            context_decoder_max_att: 32,
            cond_encoder_max_att: 8,
            cond_decoder_max_att: 16,
        }
    }

    /// A CPU-trainable tokenizer at the real frame sizes: 32..64 channels, one block per level,
    /// 9-bit LFQ (512 codes) to match the `small` VLA preset's codebooks.
    pub fn small() -> Self {
        Self {
            name: "small".into(),
            z_channels: 9,
            ch: 32,
            encoder_ch_mult: vec![1, 1, 2, 2, 2],
            encoder_num_res_blocks: vec![1, 1, 1, 1, 1],
            decoder_ch_mult: vec![1, 1, 1, 2, 2],
            decoder_num_res_blocks: vec![1, 1, 1, 1, 1],
            dy_quant_hidden: 128,
            ..Self::released()
        }
    }

    pub const PRESETS: [&'static str; 2] = ["released", "small"];

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "released" => Some(Self::released()),
            "small" => Some(Self::small()),
            _ => None,
        }
    }

    pub fn levels(&self) -> usize {
        self.encoder_ch_mult.len()
    }

    /// Spatial downsampling factor of both encoders (2^(levels-1)).
    pub fn factor(&self) -> usize {
        1 << (self.levels() - 1)
    }

    pub fn codebook_size(&self) -> usize {
        1 << self.z_channels
    }

    /// Context latent grid (h, w): 16x28 for the released size.
    pub fn context_grid(&self) -> (usize, usize) {
        (self.context_hw.0 / self.factor(), self.context_hw.1 / self.factor())
    }

    /// Dynamic latent grid before patch compression (8x14 released).
    pub fn dynamic_latent_grid(&self) -> (usize, usize) {
        (self.dynamic_hw.0 / self.factor(), self.dynamic_hw.1 / self.factor())
    }

    /// Dynamic token grid after patch compression (4x7 released).
    pub fn dynamic_grid(&self) -> (usize, usize) {
        let (h, w) = self.dynamic_latent_grid();
        (h / self.patch_size, w / self.patch_size)
    }

    pub fn context_tokens(&self) -> usize {
        let (h, w) = self.context_grid();
        h * w
    }

    pub fn dynamic_tokens(&self) -> usize {
        let (h, w) = self.dynamic_grid();
        h * w
    }

    /// Checks the sizes make a consistent tree (divisibility, GroupNorm's 32 groups).
    pub fn validate(&self) -> Result<(), String> {
        let n = self.levels();
        if n < 2 || self.encoder_num_res_blocks.len() != n || self.decoder_ch_mult.len() != n || self.decoder_num_res_blocks.len() != n {
            return Err(format!("tokenizer `{}`: ch_mult and num_res_blocks must all have the same length >= 2", self.name));
        }
        let f = self.factor() * self.patch_size;
        for (what, (h, w), div) in [("context_hw", self.context_hw, self.factor()), ("dynamic_hw", self.dynamic_hw, f)] {
            if h % div != 0 || w % div != 0 || h == 0 || w == 0 {
                return Err(format!("tokenizer `{}`: {what} {h}x{w} must be a positive multiple of {div}", self.name));
            }
        }
        let chans = self.encoder_ch_mult.iter().chain(&self.decoder_ch_mult).map(|m| m * self.ch);
        if let Some(c) = chans.into_iter().find(|c| c % 32 != 0) {
            return Err(format!("tokenizer `{}`: channel count {c} is not a multiple of GroupNorm's 32 groups", self.name));
        }
        Ok(())
    }
}
