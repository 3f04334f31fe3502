//! The losses each stage minimises, one optimisation step each: the VLA (teacher-forced scheme
//! sequences under the omni-attention training mask, dynamic-weighted frame CE x 0.3 +
//! trajectory L1 x 1.0), the MagVIT-v2 tokenizer (L1 reconstruction + commitment) and the patch
//! decoder (MSE).

use super::adamw::AdamW;
use super::config::{Example, StepLog, TrainConfig};
use crate::tokenizer::placeholder::PatchDecoder;
use crate::vla::losses::{frame_labels, trajectory_l1, weighted_frame_ce};
use crate::vla::mask::{AllowedMask, MaskVariant};
use crate::vla::phi::Capture;
use crate::vla::sequence::Sequence;
use crate::vla::UniWorldVla;
use crate::world::scene::EgoStatus;
use candle_core::{DType, Device, Result, Tensor};

/// The context depth tokens of a batch, by the examples' indices.
pub type DepthTokens<'m> = Box<dyn Fn(&[usize]) -> Result<Tensor> + 'm>;

/// Precomputed per-layout tensors shared by every batch.
pub struct Trainer<'m> {
    pub model: &'m UniWorldVla,
    pub sequence: Sequence,
    mask: Tensor,
    frame_positions: Vec<usize>,
    frame_index: Tensor,
    action_index: Tensor,
    /// Fuses context depth into the embeddings (paper mode): depth tokens per example.
    pub context_depth: Option<DepthTokens<'m>>,
}

impl<'m> Trainer<'m> {
    pub fn new(model: &'m UniWorldVla, sequence: Sequence, device: &Device) -> Result<Self> {
        let allowed = AllowedMask::build(&sequence.segments, MaskVariant::Training);
        let mask = allowed.additive(sequence.len(), sequence.len(), device)?.to_dtype(DType::F32)?;
        let t = model.config.tokens();
        let ids: Vec<i64> = sequence.ids.iter().map(|&v| v as i64).collect();
        use crate::vla::tokens::Special;
        let frame_positions =
            crate::vla::losses::frame_positions(&ids, t.sot() as i64, t.special(Special::Sod) as i64, t.special(Special::Eod) as i64);
        let to_t = |v: &[usize]| Tensor::from_vec(v.iter().map(|&p| p as u32).collect::<Vec<_>>(), v.len(), device);
        let frame_index = to_t(&frame_positions)?;
        let action_index = to_t(&sequence.action_query_positions())?;
        Ok(Self { model, sequence, mask, frame_positions, frame_index, action_index, context_depth: None })
    }

    /// The ego status rows (B, 8) of `batch`; where `hidden_kinematics[i]`, example i's
    /// velocity and acceleration read 0 (ego-status dropout, `TrainConfig::ego_dropout`).
    fn ego_status(&self, batch: &[&Example], hidden_kinematics: Option<&[bool]>) -> Result<Tensor> {
        let rows = batch.iter().enumerate().flat_map(|(i, e)| {
            if hidden_kinematics.is_some_and(|h| h[i]) {
                EgoStatus::without_kinematics(e.ego)
            } else {
                e.ego
            }
        });
        Tensor::from_vec(rows.collect::<Vec<_>>(), (batch.len(), 8), self.model.device())
    }

    /// Final hidden states of a teacher-forced batch (B, L, H), the model reading `ego` (B, 8).
    fn hidden(&self, batch: &[&Example], indices: &[usize], ego: &Tensor) -> Result<Tensor> {
        let dev = self.model.device();
        let b = batch.len();
        let l = self.sequence.len();
        let ids = Tensor::from_vec(batch.iter().flat_map(|e| e.ids.iter().copied()).collect::<Vec<_>>(), (b, l), dev)?;
        let mut embeds = self.model.input_embeddings(&ids, &self.sequence, ego)?;
        if let Some(depth) = &self.context_depth {
            embeds = self.model.fuse_context_depth(&embeds, &self.sequence, &depth(indices)?)?;
        }
        Ok(self.model.forward(&embeds, Some(&self.mask), None, Capture::None)?.hidden)
    }

    /// Teacher-forced waypoints (B, queries, 3): every frame slot holds the ground-truth frame.
    pub fn teacher_forced_waypoints(&self, batch: &[&Example], indices: &[usize]) -> Result<Tensor> {
        let ego = self.ego_status(batch, None)?;
        self.waypoints(&self.hidden(batch, indices, &ego)?, &ego)
    }

    /// Teacher-forced hidden states at the action-query rows, (B, queries, H).
    pub fn query_hidden(&self, batch: &[&Example], indices: &[usize]) -> Result<Tensor> {
        self.hidden(batch, indices, &self.ego_status(batch, None)?)?.index_select(&self.action_index, 1)
    }

    /// The action head at the query rows of `hidden`, plus the model's waypoint prior of the
    /// true ego status `ego` (B, 8).
    fn waypoints(&self, hidden: &Tensor, ego: &Tensor) -> Result<Tensor> {
        let wp = self.model.action_head.forward(&hidden.index_select(&self.action_index, 1)?)?;
        match self.model.waypoint_prior(ego, &self.model.query_tenths())? {
            Some(p) => wp + p,
            None => Ok(wp),
        }
    }

    /// Loss of a batch: (total, frame, trajectory), differentiable; the model reads every
    /// example's full ego status unless `hidden_kinematics` hides it (ego-status dropout).
    pub fn loss(
        &self,
        batch: &[&Example],
        indices: &[usize],
        cfg: &TrainConfig,
        hidden_kinematics: Option<&[bool]>,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let dev = self.model.device();
        let b = batch.len();
        let ego = self.ego_status(batch, None)?;
        let seen_ego = match hidden_kinematics {
            Some(h) if h.iter().any(|&d| d) => self.ego_status(batch, Some(h))?,
            _ => ego.clone(),
        };
        let hidden = self.hidden(batch, indices, &seen_ego)?;
        let frame_logits = self.model.logits(&hidden.index_select(&self.frame_index, 1)?)?;
        let labels: Vec<Vec<i64>> = batch.iter().map(|e| e.labels.clone()).collect();
        let inputs: Vec<Vec<i64>> = batch.iter().map(|e| e.ids.iter().map(|&v| v as i64).collect()).collect();
        let (lab, w) = frame_labels(&labels, &inputs, &self.frame_positions, cfg.alpha, cfg.beta);
        let frame = weighted_frame_ce(&frame_logits, &lab, &w)?;
        let wp = self.waypoints(&hidden, &ego)?;
        let q = self.action_index.dim(0)?;
        if let Some(e) = batch.iter().find(|e| e.waypoints.len() != q) {
            candle_core::bail!("an example has {} waypoint targets, the sequence has {q} action queries", e.waypoints.len());
        }
        let gt = Tensor::from_vec(batch.iter().flat_map(|e| e.waypoints.iter().flatten().copied()).collect::<Vec<_>>(), (b, q, 3), dev)?;
        let traj = trajectory_l1(&wp, &gt)?;
        let total = ((&frame * cfg.video_coeff)? + (&traj * cfg.traj_coeff)?)?;
        Ok((total, frame, traj))
    }

    /// One optimisation step on `batch` (examples `indices` of the training set), hiding the
    /// ego kinematics of the examples `TrainConfig::ego_dropped` draws for this step.
    pub fn step(&self, opt: &mut AdamW, batch: &[&Example], indices: &[usize], cfg: &TrainConfig) -> Result<StepLog> {
        let hidden_kinematics: Vec<bool> = indices.iter().map(|&i| cfg.ego_dropped(opt.step, i)).collect();
        let (total, frame, traj) = self.loss(batch, indices, cfg, Some(&hidden_kinematics))?;
        descend(opt, cfg, &total, &frame, Some(&traj))
    }
}

/// One tokenizer training sample: a context pair and dynamic frames conditioned on it, in [-1, 1].
pub struct TokenizerSample {
    pub context: Tensor,
    pub dynamic: Tensor,
}

/// The tokenizer stage's loss on one sample, term by term (MagVIT-v2 §3.1 and upstream's
/// LFQ training losses): L1 reconstruction of both branches + `commitment_weight` ×
/// commitment + `entropy_weight` × (per-position entropy − codebook entropy), the LFQ terms
/// summed over the two branches.
pub struct TokenizerLoss {
    pub total: Tensor,
    pub context_l1: Tensor,
    pub dynamic_l1: Tensor,
    pub commitment: Tensor,
    /// Per-position minus codebook entropy (nats), before its weight.
    pub entropy: Tensor,
}

pub fn tokenizer_loss(tok: &crate::tokenizer::CompressiveMagvit, s: &TokenizerSample, cfg: &TrainConfig) -> Result<TokenizerLoss> {
    use crate::tokenizer::lfq::{commitment, entropy_terms};
    let out = tok.autoencode(&s.context, &s.dynamic)?;
    let context_l1 = (&out.context_image - &s.context)?.abs()?.mean_all()?;
    let dynamic_l1 = (&out.dynamic_image - &s.dynamic)?.abs()?.mean_all()?;
    let latents = [&out.context_latent, &out.dynamic_latent];
    let commitment = (commitment(latents[0])? + commitment(latents[1])?)?;
    let mut total = ((&context_l1 + &dynamic_l1)? + (&commitment * cfg.commitment_weight)?)?;
    let mut entropy = commitment.zeros_like()?;
    if cfg.entropy_weight > 0.0 {
        for z in latents {
            let (per_position, codebook) = entropy_terms(z, cfg.entropy_temperature)?;
            entropy = (entropy + (per_position - codebook)?)?;
        }
        total = (total + (&entropy * cfg.entropy_weight)?)?;
    }
    Ok(TokenizerLoss { total, context_l1, dynamic_l1, commitment, entropy })
}

/// Tokenizer stage (the VQ autoencoder with LFQ): one AdamW step down `tokenizer_loss`.
pub fn tokenizer_step(
    tok: &crate::tokenizer::CompressiveMagvit,
    opt: &mut AdamW,
    s: &TokenizerSample,
    cfg: &TrainConfig,
) -> Result<StepLog> {
    let loss = tokenizer_loss(tok, s, cfg)?;
    descend(opt, cfg, &loss.total, &loss.context_l1, Some(&loss.dynamic_l1))
}

/// Patch-decoder stage: mean squared error of the decoded frames (B, 3, H, W) in [-1, 1]
/// (PSNR is a function of it) against the true frames.
pub fn patch_decoder_step(
    dec: &PatchDecoder,
    opt: &mut AdamW,
    context: &Tensor,
    planes: &Tensor,
    target: &Tensor,
    cfg: &TrainConfig,
) -> Result<StepLog> {
    let loss = (dec.forward(context, planes)? - target)?.sqr()?.mean_all()?;
    descend(opt, cfg, &loss, &loss, None)
}

/// One AdamW update down `total`'s gradient at the schedule's rate for this step, logged with
/// the loss's two parts (`traj`: none for single-term losses).
fn descend(opt: &mut AdamW, cfg: &TrainConfig, total: &Tensor, frame: &Tensor, traj: Option<&Tensor>) -> Result<StepLog> {
    let lr = cfg.lr_at(opt.step);
    let grads = total.backward()?;
    let grad_norm = opt.update(&grads, lr, cfg)?;
    let value = |t: &Tensor| -> Result<f64> { Ok(t.to_scalar::<f32>()? as f64) };
    Ok(StepLog {
        step: opt.step,
        lr,
        loss: value(total)?,
        frame_loss: value(frame)?,
        traj_loss: traj.map(value).transpose()?.unwrap_or(0.0),
        grad_norm,
    })
}
