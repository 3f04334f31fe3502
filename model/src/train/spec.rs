//! What a training run trains: the preset, the data, the stage's options and where it writes.

use super::config::TrainConfig;
use crate::pipeline::codec::TokenizerChoice;
use crate::vla::Config;
use std::path::PathBuf;

pub struct TrainSpec {
    pub config: Config,
    pub train: TrainConfig,
    pub train_seeds: (u64, u64),
    pub val_seeds: (u64, u64),
    pub tokenizer: TokenizerChoice,
    pub depth: bool,
    pub out: PathBuf,
    pub resume: bool,
    pub log_every: usize,
    /// Stage 1 of the paper: train only `depth_encoder.*` (the backbone and heads frozen).
    pub freeze_backbone: bool,
    /// Start from the tensors of this checkpoint that exist in it (e.g. a trained no-depth
    /// model under a depth model); the others keep their fresh initialisation.
    pub init: Option<PathBuf>,
    /// Also train the depth MagVIT (CDE/DDE). Off: it stays frozen, as in upstream's released
    /// stage (everything but `depth_encoder.magvit_dual_encoder`) and the paper's stage 2.
    pub train_depth_tokenizer: bool,
    /// After the steps, refit the action head's output layer in closed form (`refit_head`).
    pub refit_head: bool,
}

impl TrainSpec {
    /// A spec for `config` writing `out`, everything else at the CLI's defaults (seeds 0..100,
    /// validation 1000..1010, the placeholder tokenizer, no depth, a fresh start).
    pub fn new(config: Config, train: TrainConfig, out: PathBuf) -> Self {
        Self {
            config,
            train,
            train_seeds: (0, 100),
            val_seeds: (1000, 1010),
            tokenizer: TokenizerChoice::Placeholder,
            depth: false,
            out,
            resume: false,
            log_every: 10,
            freeze_backbone: false,
            init: None,
            train_depth_tokenizer: false,
            refit_head: false,
        }
    }

    /// Training and validation scenes together.
    pub fn scene_count(&self) -> u64 {
        (self.train_seeds.1 - self.train_seeds.0) + (self.val_seeds.1 - self.val_seeds.0)
    }
}

/// The depth MagVIT's parameters (frozen unless `train_depth_tokenizer`).
pub const DEPTH_TOKENIZER: &str = "depth_encoder.magvit_dual_encoder.";
