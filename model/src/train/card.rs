//! The card a run writes beside its checkpoint (`FILE.card.json`): how it was trained, its loss
//! curve and validation, and the card of the checkpoint it started from, so one card tells
//! every stage. A run resumes from its checkpoint, optimizer state and card.

use super::adamw::{optim_path, AdamW};
use super::config::{StepLog, TrainConfig};
use super::spec::{TrainSpec, DEPTH_TOKENIZER};
use crate::error::{Context, Result};
use crate::vla::checkpoint::card_path;
use crate::vla::scheme::Scheme;
use candle_core::Device;
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What a checkpoint's card says (written next to it as JSON).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Card {
    pub preset: String,
    /// The generation scheme the sequences were laid out in (cards before schemes: E).
    #[serde(default)]
    pub scheme: Scheme,
    pub tokenizer: String,
    pub depth: bool,
    pub train_seeds: String,
    pub val_seeds: String,
    pub config: TrainConfig,
    pub steps_done: usize,
    pub parameters_trained: usize,
    pub first_loss: Option<StepLog>,
    pub final_loss: Option<StepLog>,
    pub val_loss: Option<f64>,
    pub seconds: f64,
    /// What did not train: parameter-name prefixes (or "all but …").
    #[serde(default)]
    pub frozen: Vec<String>,
    /// The checkpoint the run started from (`--init`).
    #[serde(default)]
    pub init: Option<String>,
    /// That checkpoint's own card, when it had one (so one card tells every stage).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_card: Option<Box<Card>>,
    /// The closed-form refit of the output layer (`--refit-head`), when it ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head_refit: Option<HeadRefit>,
    /// A patch decoder's held-out PSNR per horizon (`train --patch-decoder`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decoder_val: Option<DecoderValidation>,
    /// A MagVIT-v2's held-out round trip through its hard quantiser, both branches
    /// (`train --tokenizer-stage`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokenizer_val: Option<TokenizerValidation>,
    pub curve: Vec<StepLog>,
}

/// Mean PSNR (dB) and SSIM of held-out frames encoded and decoded: context frames at the
/// context size, dynamic frames at the dynamic size conditioned on their context pair.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TokenizerValidation {
    pub context_frames: usize,
    pub context_psnr: f64,
    pub context_ssim: f64,
    pub dynamic_frames: usize,
    pub dynamic_psnr: f64,
    pub dynamic_ssim: f64,
    /// Distinct codes the held-out frames were encoded to, of the codebook's 2^bits (a
    /// collapsed codebook shows here first); absent on cards written before it was recorded.
    #[serde(default)]
    pub context_codes_used: Option<usize>,
    #[serde(default)]
    pub dynamic_codes_used: Option<usize>,
}

/// What `--refit-head` did: ridge regression of `pred_trajectory` on the teacher-forced head
/// features of the training scenes (row of waypoint k weighted 1/(k+1)^2); teacher-forced
/// training-set waypoint L1 (unweighted) before and after.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HeadRefit {
    pub scenes: usize,
    pub rows: usize,
    pub ridge: f64,
    pub l1_before: f64,
    pub l1_after: f64,
}

/// Held-out PSNR (dB) per horizon of frames decoded over the frame at t (causal decoding):
/// with the true codes, with the context's own codes (what the decoder adds by itself), and
/// copying the context frame.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DecoderValidation {
    pub horizons_s: Vec<f64>,
    pub psnr_true_codes: Vec<f64>,
    pub psnr_context_codes: Vec<f64>,
    pub psnr_copy: Vec<f64>,
}

fn seeds_str((a, b): (u64, u64)) -> String {
    format!("{a}..{b}")
}

fn frozen_parts(spec: &TrainSpec) -> Vec<String> {
    let mut v = Vec::new();
    if spec.freeze_backbone {
        v.push("all but depth_encoder.".to_string());
    }
    if spec.depth && !spec.train_depth_tokenizer {
        v.push(DEPTH_TOKENIZER.to_string());
    }
    v
}

/// A card of the run so far (`val_loss` and the stage's results filled in by the caller).
pub fn card(
    spec: &TrainSpec,
    preset: String,
    tokenizer: String,
    depth: bool,
    opt: &AdamW,
    curve: &[StepLog],
    t0: std::time::Instant,
) -> Card {
    Card {
        preset,
        scheme: spec.config.scheme,
        tokenizer,
        depth,
        train_seeds: seeds_str(spec.train_seeds),
        val_seeds: seeds_str(spec.val_seeds),
        config: spec.train.clone(),
        steps_done: opt.step,
        parameters_trained: opt.parameters(),
        first_loss: curve.first().copied(),
        final_loss: curve.last().copied(),
        val_loss: None,
        seconds: t0.elapsed().as_secs_f64(),
        frozen: frozen_parts(spec),
        init: spec.init.as_ref().map(|p| p.display().to_string()),
        init_card: spec
            .init
            .as_ref()
            .and_then(|p| crate::files::read_text(&card_path(p), crate::files::MAX_SMALL_JSON, "training card").ok())
            .and_then(|t| serde_json::from_str(&t).ok())
            .map(Box::new),
        head_refit: None,
        decoder_val: None,
        tokenizer_val: None,
        curve: curve.to_vec(),
    }
}

pub fn write_card(ckpt: &Path, card: &Card) -> Result<()> {
    std::fs::write(card_path(ckpt), serde_json::to_string_pretty(card)?).with_context(|| format!("writing the card of {}", ckpt.display()))
}

pub fn read_card(ckpt: &Path) -> Result<Card> {
    let path = card_path(ckpt);
    let text = crate::files::read_text(&path, crate::files::MAX_SMALL_JSON, "training card")?;
    serde_json::from_str(&text).with_context(|| format!("{}: not a training card", path.display()))
}

/// Continues the run written at `spec.out`: its weights into `varmap` (in place, so modules
/// built over it see them), its optimizer moments and step into `opt`; returns its card's curve.
pub fn resume(spec: &TrainSpec, varmap: &mut VarMap, opt: &mut AdamW) -> Result<Vec<StepLog>> {
    varmap.load(&spec.out).with_context(|| format!("{}: cannot resume", spec.out.display()))?;
    let card = read_card(&spec.out).context("reading the card to resume")?;
    opt.load_state(&candle_core::safetensors::load(optim_path(&spec.out), &Device::Cpu)?, card.steps_done)?;
    Ok(card.curve)
}
