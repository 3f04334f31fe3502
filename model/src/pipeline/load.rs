//! Where a rollout's weights come from: a checkpoint file, or deterministic random weights for
//! running without one; the files shipped in the repository's `checkpoints/`; and the frame
//! decoding a checkpoint's card asks for.

use crate::bail;
use crate::error::{Context, Result};
use crate::vla::checkpoint::{card_path, expected_depth_tensors, expected_tensors, load_model, load_model_from, recorded_scheme};
use crate::vla::rollout::FrameDecode;
use crate::vla::scheme::Scheme;
use crate::vla::{Config, UniWorldVla};
use crate::weights::{self, Expected};
use candle_core::{DType, Device, Tensor};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// How frame logits become codes (`--frame-decode`), before the checkpoint's loss weights
/// are known.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameDecodeChoice {
    /// Upstream: the argmax of the frame logits.
    Argmax,
    /// The argmax with the training loss's dynamic weighting (α changed / β unchanged) undone.
    Unweighted,
}

impl std::str::FromStr for FrameDecodeChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "argmax" => Ok(FrameDecodeChoice::Argmax),
            "unweighted" => Ok(FrameDecodeChoice::Unweighted),
            _ => Err(format!("unknown frame decoding `{s}` (known: argmax, unweighted)")),
        }
    }
}

/// The loss weights a training card records, read without the trainer's types: the card of a
/// refit-only stage (0 steps) names the stage that trained the frame loss in `init_card`.
#[derive(serde::Deserialize)]
struct CardLossWeights {
    steps_done: usize,
    config: LossWeights,
    #[serde(default)]
    init_card: Option<Box<CardLossWeights>>,
}

#[derive(serde::Deserialize)]
struct LossWeights {
    alpha: f32,
    beta: f32,
}

/// Upstream's frame-loss weights (`train::TrainConfig`'s defaults): changed 1.0, unchanged 0.4.
const DEFAULT_LOSS_WEIGHTS: (f32, f32) = (1.0, 0.4);

/// `choice` for a checkpoint: `unweighted` takes α and β from the checkpoint's card (the stage
/// that trained the frame loss), else the training defaults (upstream's 1.0 / 0.4).
pub fn frame_decode(choice: FrameDecodeChoice, checkpoint: Option<&Path>) -> Result<FrameDecode> {
    if choice == FrameDecodeChoice::Argmax {
        return Ok(FrameDecode::Argmax);
    }
    let (mut alpha, mut beta) = DEFAULT_LOSS_WEIGHTS;
    if let Some(card_file) = checkpoint.map(card_path).filter(|c| c.exists()) {
        let text = crate::files::read_text(&card_file, crate::files::MAX_SMALL_JSON, "training card")?;
        let card: CardLossWeights = serde_json::from_str(&text).with_context(|| format!("{}: not a training card", card_file.display()))?;
        let mut stage = &card;
        while stage.steps_done == 0 {
            match &stage.init_card {
                Some(c) => stage = c,
                None => break,
            }
        }
        (alpha, beta) = (stage.config.alpha, stage.config.beta);
    }
    if !(alpha > 0.0 && beta > 0.0) {
        bail!("--frame-decode unweighted needs positive loss weights, the card says alpha {alpha}, beta {beta}");
    }
    Ok(FrameDecode::Unweighted { alpha, beta })
}

/// Where the weights came from, for the recording's properties.
#[derive(Debug, Clone)]
pub struct Provenance {
    pub checkpoint: String,
    pub sha256: String,
    pub random_init: bool,
}

/// Deterministic random weights for a preset, depth encoder included when the preset has one
/// (see `weights::random_tensors` for the distributions).
pub fn random_tensors(cfg: &Config, seed: u64) -> Result<HashMap<String, Tensor>> {
    let mut expected: Vec<Expected> =
        expected_tensors(cfg).into_iter().map(|(key, shape)| Expected { key, shape, dtype: DType::F32 }).collect();
    if let Some(d) = &cfg.depth {
        expected.extend(expected_depth_tensors(d)?);
    }
    Ok(weights::random_tensors(&expected, seed)?)
}

/// Every tensor a checkpoint of `cfg` holds (depth encoder included where the preset has one),
/// with its shape, sorted by key.
pub fn expected_keys(cfg: &Config) -> Result<Vec<(String, Vec<usize>)>> {
    let mut keys = expected_tensors(cfg);
    if let Some(d) = &cfg.depth {
        keys.extend(expected_depth_tensors(d)?.into_iter().map(|e| (e.key, e.shape)));
    }
    keys.sort();
    Ok(keys)
}

/// Loads `checkpoint`, or builds random weights when `None`. A checkpoint laid out in another
/// scheme than `cfg`'s (recorded in its config) loads as `cfg` in that scheme.
pub fn load(cfg: &Config, checkpoint: Option<&Path>, seed: u64, dtype: DType) -> Result<(UniWorldVla, Provenance)> {
    match checkpoint {
        Some(p) => {
            let cfg = &match recorded_scheme(p)? {
                Some(s) if s != cfg.scheme => cfg.clone().with_scheme(s),
                _ => cfg.clone(),
            };
            let model = load_model(p, cfg, dtype, &Device::Cpu)?;
            let sha = sha256_file(p)?;
            Ok((model, Provenance { checkpoint: crate::files::shareable_name(p), sha256: sha, random_init: false }))
        }
        None => {
            let t = random_tensors(cfg, seed)?;
            let name = PathBuf::from(format!("random-init:{}:seed{seed}", cfg.name));
            let model = load_model_from(t, &name, cfg, dtype, &Device::Cpu)?;
            Ok((model, Provenance { checkpoint: name.display().to_string(), sha256: "none (random weights)".into(), random_init: true }))
        }
    }
}

pub fn sha256_file(p: &Path) -> Result<String> {
    let mut f = std::fs::File::open(p).with_context(|| format!("opening {}", p.display()))?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(format!("{:x}", h.finalize()))
}

/// The repository's `checkpoints/` folder (of the checkout this library was built from).
pub fn checkpoints_dir() -> PathBuf {
    // This crate lives in `model/` of the workspace.
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap_or(Path::new(".")).join("checkpoints")
}

pub const SHIPPED_DEPTH: &str = "small-depth.safetensors";
pub const SHIPPED_NO_DEPTH: &str = "small-nodepth.safetensors";
pub const SHIPPED_PATCH_DECODER: &str = "patch-decoder.safetensors";

/// The trained checkpoints in the repository's `checkpoints/` (preset `small` only): the depth
/// model and the no-depth model trained with the same data, steps and seed.
pub fn shipped_checkpoint(preset: &str, depth: bool) -> Result<Option<PathBuf>> {
    if preset != "small" {
        return Ok(None);
    }
    let p = checkpoints_dir().join(if depth { SHIPPED_DEPTH } else { SHIPPED_NO_DEPTH });
    if !p.exists() {
        bail!("{}: the shipped checkpoint is not there (this binary was built from that checkout); give --checkpoint FILE, or --checkpoint random for random weights", p.display());
    }
    Ok(Some(p))
}

/// The shipped scheme ablation (preset `small`, no depth): `checkpoints/schemes/small-nodepth-X`
/// for X in A–E, each fine-tuned from the no-depth model with one recipe (docs/training.md).
pub fn shipped_scheme_checkpoints(preset: &str) -> Result<Vec<PathBuf>> {
    if preset != "small" {
        return Ok(Vec::new());
    }
    let dir = checkpoints_dir().join("schemes");
    let files: Vec<PathBuf> = Scheme::ALL.iter().map(|s| dir.join(format!("small-nodepth-{s}.safetensors"))).collect();
    let missing: Vec<String> = files.iter().filter(|p| !p.exists()).map(|p| p.display().to_string()).collect();
    match missing.len() {
        0 => Ok(files),
        n if n == files.len() => Ok(Vec::new()),
        _ => bail!(
            "{}: some of the scheme checkpoints A–E are missing ({}); restore them or pass --checkpoint",
            dir.display(),
            missing.join(", ")
        ),
    }
}

/// The trained patch decoder in the repository's `checkpoints/` (preset `small`'s codes).
pub fn shipped_patch_decoder() -> Result<PathBuf> {
    let p = checkpoints_dir().join(SHIPPED_PATCH_DECODER);
    if !p.exists() {
        bail!("{}: the shipped patch decoder is not there (this binary was built from that checkout); give --tokenizer patch:FILE, or --tokenizer placeholder for the colour-shift decoding", p.display());
    }
    Ok(p)
}
