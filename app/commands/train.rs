//! `uniworld train`: train a preset on synthetic scenes (teacher-forced, scheme E unless
//! --scheme, AdamW, warm-up + cosine, clipping), or its MagVIT-v2 tokenizer, or the patch
//! tokenizer's decoder; writes FILE.safetensors (loader key names), FILE.optim.safetensors and
//! FILE.card.json; --resume continues from them.

use crate::cli::{at_least_one, in_range, preset, seed_range};
use crate::progress::Bars;
use anyhow::{bail, Result};
use std::path::PathBuf;
use uniworld_model::pipeline::codec::TokenizerChoice;
use uniworld_model::train::{self, TrainConfig, TrainSpec};
use uniworld_model::vla::scheme::Scheme;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Training scenes: synthetic seeds START..END.
    #[arg(long, default_value = "0..200")]
    pub train_seeds: String,
    /// Held-out scenes for the validation loss.
    #[arg(long, default_value = "1000..1010")]
    pub val_seeds: String,
    #[arg(long, default_value_t = 500)]
    pub steps: usize,
    #[arg(long, default_value_t = 2)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 50)]
    pub warmup: usize,
    /// Learning-rate multiplier of the action head (`pred_act_mlps`, `pred_trajectory`;
    /// 1 = one group, as upstream; the shipped small models used 10).
    #[arg(long, default_value_t = 1.0)]
    pub head_lr_mult: f64,
    /// Weight of the frame (video) cross-entropy in the loss; trajectory L1 weighs 1.0
    /// (upstream: 0.3).
    #[arg(long, default_value_t = 0.3)]
    pub video_coeff: f64,
    /// Ego-status dropout: the chance (0..1) that a training example of a step hides its ego
    /// velocity and acceleration from the model (the command stays; the constant-velocity
    /// waypoint prior keeps the true speed), so the planner must read them off the camera
    /// history. 0 = upstream's recipe.
    #[arg(long, default_value_t = 0.0, conflicts_with_all = ["tokenizer_stage", "patch_decoder"])]
    pub ego_dropout: f64,
    /// Keep `pred_trajectory.bias` at 0 instead of the mean training waypoint.
    #[arg(long)]
    pub zero_head_bias: bool,
    #[arg(long, default_value_t = 10086)]
    pub seed: u64,
    #[arg(long, default_value = "placeholder")]
    pub tokenizer: TokenizerChoice,
    /// Generation scheme A–E the sequences are laid out in (paper Table 4; E = upstream's).
    #[arg(long, default_value = "E")]
    pub scheme: Scheme,
    /// Train with depth: context depth fused into the embeddings (paper mode), depth encoder
    /// trained jointly.
    #[arg(long)]
    pub depth: bool,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub resume: bool,
    /// Keep a loss point every N steps in the card's curve.
    #[arg(long, default_value_t = 10)]
    pub log_every: usize,
    /// Initialise from the matching tensors of this checkpoint (e.g. a trained no-depth model
    /// before depth stage 1).
    #[arg(long, conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Stage 1 (paper): with --depth, train only the depth encoder, backbone frozen.
    #[arg(long, requires = "depth")]
    pub freeze_backbone: bool,
    /// With --depth, also train the depth MagVIT (CDE/DDE); by default it stays frozen at
    /// its initialisation and its features are computed once per scene.
    #[arg(long, requires = "depth")]
    pub train_depth_tokenizer: bool,
    /// After the steps, refit the action head's output layer (`pred_trajectory`) in closed
    /// form: ridge regression on the teacher-forced features of the training scenes.
    #[arg(long)]
    pub refit_head: bool,
    /// Train the MagVIT-v2 tokenizer of this preset (small, released) instead of the VLA;
    /// the card's val_loss is then the held-out round-trip PSNR (dB).
    #[arg(long)]
    pub tokenizer_stage: Option<String>,
    /// With --tokenizer-stage: weight of MagVIT-v2's LFQ entropy penalty (per-position entropy
    /// minus codebook entropy; upstream 0.1; 0 = reconstruction and commitment only).
    #[arg(long, default_value_t = 0.1, requires = "tokenizer_stage")]
    pub entropy_weight: f64,
    /// Train the placeholder tokenizer's conditional decoder (`patch` tokenizer) for the
    /// preset's codes instead of the VLA; the card's `decoder_val` holds the held-out PSNR
    /// per horizon beside copying the context frame.
    #[arg(long, conflicts_with_all = ["tokenizer_stage", "depth", "init"])]
    pub patch_decoder: bool,
}

pub fn run(a: Args) -> Result<()> {
    let config = preset(&a.preset)?.with_scheme(a.scheme);
    crate::output::check_file(&a.out, "--out")?;
    if a.out.extension().is_none_or(|e| e != "safetensors") {
        bail!("{}: the checkpoint must end in .safetensors", a.out.display());
    }
    let train = TrainConfig {
        steps: a.steps,
        batch: at_least_one("batch", a.batch)?,
        lr: in_range("lr", a.lr, 1e-12, 10.0)?,
        warmup: a.warmup,
        seed: a.seed,
        head_lr_mult: in_range("head-lr-mult", a.head_lr_mult, 0.0, 1e4)?,
        video_coeff: in_range("video-coeff", a.video_coeff, 0.0, 1e4)?,
        init_head_bias: !a.zero_head_bias,
        entropy_weight: in_range("entropy-weight", a.entropy_weight, 0.0, 100.0)?,
        ego_dropout: in_range("ego-dropout", a.ego_dropout, 0.0, 1.0)?,
        ..Default::default()
    };
    let spec = TrainSpec {
        config,
        train,
        train_seeds: seed_range(&a.train_seeds, "train-seeds")?,
        val_seeds: seed_range(&a.val_seeds, "val-seeds")?,
        tokenizer: a.tokenizer,
        depth: a.depth,
        out: a.out.clone(),
        resume: a.resume,
        log_every: at_least_one("log-every", a.log_every)?,
        freeze_backbone: a.freeze_backbone,
        init: a.init,
        train_depth_tokenizer: a.train_depth_tokenizer,
        refit_head: a.refit_head,
    };
    let progress = Bars::default();
    let card = match &a.tokenizer_stage {
        Some(t) => train::tokenizer::run(&spec, t, &progress)?,
        None if a.patch_decoder => train::patch_decoder::run(&spec, &progress)?,
        None => train::vla::run(&spec, &progress)?,
    };
    let (f, l) = (card.first_loss.map(|s| s.loss).unwrap_or(f64::NAN), card.final_loss.map(|s| s.loss).unwrap_or(f64::NAN));
    crate::output::print(
        &(format!(
            "wrote {} ({} steps, {} parameters, loss {f:.4} -> {l:.4}, val loss {:.4}, {:.0} s)",
            a.out.display(),
            card.steps_done,
            card.parameters_trained,
            card.val_loss.unwrap_or(f64::NAN),
            card.seconds
        ) + "\n"),
    )?;
    Ok(())
}
