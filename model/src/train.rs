//! Teacher-forced training of the VLA on candle (spec §9; upstream training/fine-tune_navsim.py):
//! scheme-E sequences with ground-truth future frames in the slots, the omni-attention training
//! mask, dynamic-weighted frame CE (α 1.0 changed / β 0.4 unchanged) × 0.3 + trajectory L1 × 1.0,
//! AdamW with linear warm-up and half-cosine decay, global-norm gradient clipping, checkpoints
//! under the loader's key names, resumable (optimizer state saved beside the weights).

use crate::vla::losses::{frame_labels, trajectory_l1, weighted_frame_ce};
use crate::vla::mask::{AllowedMask, MaskVariant};
use crate::vla::phi::Capture;
use crate::vla::sequence::Sequence;
use crate::vla::UniWorldVla;
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// One training sample: a full scheme-E sequence and its targets.
#[derive(Debug, Clone)]
pub struct Example {
    pub ids: Vec<u32>,
    /// Position-aligned labels (-100 where no loss).
    pub labels: Vec<i64>,
    pub ego: [f32; 8],
    /// GT (x, y, heading) of the 8 waypoints.
    pub waypoints: [[f32; 3]; 8],
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainConfig {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub warmup: usize,
    /// Floor of the cosine as a fraction of `lr` (upstream 0.1).
    pub min_lr_ratio: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub clip: f64,
    pub video_coeff: f64,
    pub traj_coeff: f64,
    pub alpha: f32,
    pub beta: f32,
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self { steps: 1000, batch: 2, lr: 1e-3, warmup: 50, min_lr_ratio: 0.1, weight_decay: 0.01, beta1: 0.9, beta2: 0.999, eps: 1e-8, clip: 2.0, video_coeff: 0.3, traj_coeff: 1.0, alpha: 1.0, beta: 0.4, seed: 10086 }
    }
}

impl TrainConfig {
    /// Linear warm-up, then half-cosine down to `min_lr_ratio · lr` at `steps`.
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let progress = (step - self.warmup) as f64 / (self.steps.saturating_sub(self.warmup)).max(1) as f64;
        let floor = self.lr * self.min_lr_ratio;
        floor + (self.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
    }
}

/// AdamW with its moments kept as named tensors, so a run can be saved and resumed.
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub step: usize,
}

impl AdamW {
    /// Optimises the variables of `varmap` whose names pass `trainable` (frozen ones are kept).
    pub fn new(varmap: &VarMap, trainable: impl Fn(&str) -> bool) -> Result<Self> {
        let data = varmap.data().lock().expect("varmap lock");
        let mut vars: Vec<(String, Var)> = data.iter().filter(|(k, _)| trainable(k)).map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars.iter().map(|(_, v)| v.zeros_like()).collect::<Result<Vec<_>>>()?;
        let v = vars.iter().map(|(_, v)| v.zeros_like()).collect::<Result<Vec<_>>>()?;
        Ok(Self { vars, m, v, step: 0 })
    }

    pub fn parameters(&self) -> usize {
        self.vars.iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// One update from `grads` with learning rate `lr`; gradients are first clipped to a global
    /// L2 norm of `cfg.clip`. Returns the norm before clipping.
    pub fn update(&mut self, grads: &candle_core::backprop::GradStore, lr: f64, cfg: &TrainConfig) -> Result<f64> {
        let mut sq = 0f64;
        for (_, var) in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        let norm = sq.sqrt();
        let scale = if norm > cfg.clip { cfg.clip / (norm + 1e-6) } else { 1.0 };
        self.step += 1;
        let t = self.step as i32;
        let (bc1, bc2) = (1.0 - cfg.beta1.powi(t), 1.0 - cfg.beta2.powi(t));
        for (i, (name, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let g = (g * scale)?;
            self.m[i] = ((&self.m[i] * cfg.beta1)? + (&g * (1.0 - cfg.beta1))?)?;
            self.v[i] = ((&self.v[i] * cfg.beta2)? + (g.sqr()? * (1.0 - cfg.beta2))?)?;
            let m_hat = (&self.m[i] / bc1)?;
            let v_hat = (&self.v[i] / bc2)?;
            // No decay for biases and norms (upstream's no-decay group, generalised).
            let decay = if name.ends_with(".bias") || name.contains("norm") { 0.0 } else { cfg.weight_decay };
            let w = var.as_tensor().detach();
            let step_dir = (m_hat / (v_hat.sqrt()? + cfg.eps)?)?;
            let next = ((&w * (1.0 - lr * decay))? - (step_dir * lr)?)?;
            var.set(&next)?;
        }
        Ok(norm)
    }

    /// Moments as `m.<name>` / `v.<name>` tensors.
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("m.{name}"), self.m[i].clone());
            out.insert(format!("v.{name}"), self.v[i].clone());
        }
        out
    }

    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, step: usize) -> Result<()> {
        for (i, (name, _)) in self.vars.iter().enumerate() {
            let get = |k: String| state.get(&k).cloned().ok_or_else(|| candle_core::Error::Msg(format!("optimizer state lacks `{k}`")));
            self.m[i] = get(format!("m.{name}"))?;
            self.v[i] = get(format!("v.{name}"))?;
        }
        self.step = step;
        Ok(())
    }
}

/// What one step measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepLog {
    pub step: usize,
    pub lr: f64,
    pub loss: f64,
    pub frame_loss: f64,
    pub traj_loss: f64,
    pub grad_norm: f64,
}

/// Precomputed per-layout tensors shared by every batch.
pub struct Trainer<'m> {
    pub model: &'m UniWorldVla,
    pub sequence: Sequence,
    mask: Tensor,
    frame_positions: Vec<usize>,
    frame_index: Tensor,
    action_index: Tensor,
    /// Fuses context depth into the embeddings (paper mode): depth tokens per example.
    pub context_depth: Option<Box<dyn Fn(&[usize]) -> Result<Tensor> + 'm>>,
}

impl<'m> Trainer<'m> {
    pub fn new(model: &'m UniWorldVla, sequence: Sequence, device: &Device) -> Result<Self> {
        let allowed = AllowedMask::build(&sequence.segments, MaskVariant::Training);
        let mask = allowed.additive(sequence.len(), sequence.len(), device)?.to_dtype(DType::F32)?;
        let t = model.config.tokens();
        let ids: Vec<i64> = sequence.ids.iter().map(|&v| v as i64).collect();
        use crate::vla::tokens::Special;
        let frame_positions = crate::vla::losses::frame_positions(&ids, t.sot() as i64, t.special(Special::Sod) as i64, t.special(Special::Eod) as i64);
        let to_t = |v: &[usize]| Tensor::from_vec(v.iter().map(|&p| p as u32).collect::<Vec<_>>(), v.len(), device);
        let frame_index = to_t(&frame_positions)?;
        let action_index = to_t(&sequence.action_query_positions())?;
        Ok(Self { model, sequence, mask, frame_positions, frame_index, action_index, context_depth: None })
    }

    /// Loss of a batch: (total, frame, trajectory), differentiable.
    pub fn loss(&self, batch: &[&Example], indices: &[usize], cfg: &TrainConfig) -> Result<(Tensor, Tensor, Tensor)> {
        let dev = self.model.device();
        let b = batch.len();
        let l = self.sequence.len();
        let ids = Tensor::from_vec(batch.iter().flat_map(|e| e.ids.iter().copied()).collect::<Vec<_>>(), (b, l), dev)?;
        let ego = Tensor::from_vec(batch.iter().flat_map(|e| e.ego).collect::<Vec<_>>(), (b, 8), dev)?;
        let mut embeds = self.model.input_embeddings(&ids, &self.sequence, &ego)?;
        if let Some(depth) = &self.context_depth {
            embeds = self.model.fuse_context_depth(&embeds, &self.sequence, &depth(indices)?)?;
        }
        let hidden = self.model.forward(&embeds, Some(&self.mask), None, Capture::None)?.hidden;
        let frame_logits = self.model.logits(&hidden.index_select(&self.frame_index, 1)?)?;
        let labels: Vec<Vec<i64>> = batch.iter().map(|e| e.labels.clone()).collect();
        let inputs: Vec<Vec<i64>> = batch.iter().map(|e| e.ids.iter().map(|&v| v as i64).collect()).collect();
        let (lab, w) = frame_labels(&labels, &inputs, &self.frame_positions, cfg.alpha, cfg.beta);
        let frame = weighted_frame_ce(&frame_logits, &lab, &w)?;
        let wp = self.model.action_head.forward(&hidden.index_select(&self.action_index, 1)?)?;
        let gt = Tensor::from_vec(batch.iter().flat_map(|e| e.waypoints.iter().flatten().copied()).collect::<Vec<_>>(), (b, 8, 3), dev)?;
        let traj = trajectory_l1(&wp, &gt)?;
        let total = ((&frame * cfg.video_coeff)? + (&traj * cfg.traj_coeff)?)?;
        Ok((total, frame, traj))
    }

    /// One optimisation step on `batch`.
    pub fn step(&self, opt: &mut AdamW, batch: &[&Example], indices: &[usize], cfg: &TrainConfig) -> Result<StepLog> {
        let lr = cfg.lr_at(opt.step);
        let (total, frame, traj) = self.loss(batch, indices, cfg)?;
        let grads = total.backward()?;
        let grad_norm = opt.update(&grads, lr, cfg)?;
        Ok(StepLog { step: opt.step, lr, loss: total.to_scalar::<f32>()? as f64, frame_loss: frame.to_scalar::<f32>()? as f64, traj_loss: traj.to_scalar::<f32>()? as f64, grad_norm })
    }
}

/// Writes weights (`path`), optimizer moments (`path` with `.optim.safetensors`) atomically.
pub fn save(varmap: &VarMap, opt: &AdamW, path: &Path) -> Result<()> {
    let tmp = path.with_extension("safetensors.partial");
    varmap.save(&tmp)?;
    std::fs::rename(&tmp, path).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))?;
    let opt_path = optim_path(path);
    let tmp = opt_path.with_extension("partial");
    candle_core::safetensors::save(&opt.state(), &tmp)?;
    std::fs::rename(&tmp, &opt_path).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", opt_path.display())))?;
    Ok(())
}

pub fn optim_path(path: &Path) -> std::path::PathBuf {
    path.with_extension("optim.safetensors")
}

/// One tokenizer training sample: a context pair and dynamic frames conditioned on it, in [-1, 1].
pub struct TokenizerSample {
    pub context: Tensor,
    pub dynamic: Tensor,
}

/// Tokenizer stage (the VQ autoencoder with LFQ): L1 reconstruction of both branches plus
/// 0.25 × commitment, through the straight-through quantiser.
pub fn tokenizer_step(tok: &crate::tokenizer::CompressiveMagvit, opt: &mut AdamW, s: &TokenizerSample, cfg: &TrainConfig) -> Result<StepLog> {
    let lr = cfg.lr_at(opt.step);
    let (rc, rd, commit) = tok.autoencode(&s.context, &s.dynamic)?;
    let lc = (rc - &s.context)?.abs()?.mean_all()?;
    let ld = (rd - &s.dynamic)?.abs()?.mean_all()?;
    let total = ((&lc + &ld)? + (&commit * 0.25)?)?;
    let grads = total.backward()?;
    let grad_norm = opt.update(&grads, lr, cfg)?;
    Ok(StepLog { step: opt.step, lr, loss: total.to_scalar::<f32>()? as f64, frame_loss: lc.to_scalar::<f32>()? as f64, traj_loss: ld.to_scalar::<f32>()? as f64, grad_norm })
}
