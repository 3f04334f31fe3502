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

/// One training sample: a full sequence (its scheme's layout) and its targets.
#[derive(Debug, Clone)]
pub struct Example {
    pub ids: Vec<u32>,
    /// Position-aligned labels (-100 where no loss).
    pub labels: Vec<i64>,
    pub ego: [f32; 8],
    /// GT (x, y, heading) at each action query's time, in order (scheme E: the 8 waypoints).
    pub waypoints: Vec<[f32; 3]>,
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
    /// Learning-rate multiplier for the action head (`HEAD_PREFIXES`). Adam moves each weight
    /// by about `lr` per step, and the zero-initialised output layer must grow to metre-scale
    /// outputs: a linear probe on the head's input after 100 steps reads the waypoints far
    /// better than the head does (the small presets' recipe uses 10).
    #[serde(default = "one")]
    pub head_lr_mult: f64,
    /// Start the action head's output layer at the mean training residual (bias) with zero
    /// weights, instead of candle's random init.
    #[serde(default)]
    pub init_head_bias: bool,
}

fn one() -> f64 {
    1.0
}

/// Parameters in the learning-rate group of `TrainConfig::head_lr_mult`.
pub const HEAD_PREFIXES: [&str; 2] = ["pred_act_mlps.", "pred_trajectory."];

fn in_head_group(name: &str) -> bool {
    HEAD_PREFIXES.iter().any(|p| name.starts_with(p))
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self { steps: 1000, batch: 2, lr: 1e-3, warmup: 50, min_lr_ratio: 0.1, weight_decay: 0.01, beta1: 0.9, beta2: 0.999, eps: 1e-8, clip: 2.0, video_coeff: 0.3, traj_coeff: 1.0, alpha: 1.0, beta: 0.4, seed: 10086, head_lr_mult: 1.0, init_head_bias: true }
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
            let lr = if in_head_group(name) { lr * cfg.head_lr_mult } else { lr };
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

    /// Final hidden states of a teacher-forced batch (B, L, H).
    fn hidden(&self, batch: &[&Example], indices: &[usize]) -> Result<Tensor> {
        let dev = self.model.device();
        let b = batch.len();
        let l = self.sequence.len();
        let ids = Tensor::from_vec(batch.iter().flat_map(|e| e.ids.iter().copied()).collect::<Vec<_>>(), (b, l), dev)?;
        let ego = Tensor::from_vec(batch.iter().flat_map(|e| e.ego).collect::<Vec<_>>(), (b, 8), dev)?;
        let mut embeds = self.model.input_embeddings(&ids, &self.sequence, &ego)?;
        if let Some(depth) = &self.context_depth {
            embeds = self.model.fuse_context_depth(&embeds, &self.sequence, &depth(indices)?)?;
        }
        Ok(self.model.forward(&embeds, Some(&self.mask), None, Capture::None)?.hidden)
    }

    /// Teacher-forced waypoints (B, queries, 3): every frame slot holds the ground-truth frame.
    pub fn teacher_forced_waypoints(&self, batch: &[&Example], indices: &[usize]) -> Result<Tensor> {
        self.waypoints(&self.hidden(batch, indices)?, batch)
    }

    /// Teacher-forced hidden states at the action-query rows, (B, queries, H).
    pub fn query_hidden(&self, batch: &[&Example], indices: &[usize]) -> Result<Tensor> {
        self.hidden(batch, indices)?.index_select(&self.action_index, 1)
    }

    /// The action head at the query rows of `hidden`, plus the model's waypoint prior.
    fn waypoints(&self, hidden: &Tensor, batch: &[&Example]) -> Result<Tensor> {
        let wp = self.model.action_head.forward(&hidden.index_select(&self.action_index, 1)?)?;
        let ego = Tensor::from_vec(batch.iter().flat_map(|e| e.ego).collect::<Vec<_>>(), (batch.len(), 8), self.model.device())?;
        match self.model.waypoint_prior(&ego, &self.model.query_tenths())? {
            Some(p) => wp + p,
            None => Ok(wp),
        }
    }

    /// Loss of a batch: (total, frame, trajectory), differentiable.
    pub fn loss(&self, batch: &[&Example], indices: &[usize], cfg: &TrainConfig) -> Result<(Tensor, Tensor, Tensor)> {
        let dev = self.model.device();
        let b = batch.len();
        let hidden = self.hidden(batch, indices)?;
        let frame_logits = self.model.logits(&hidden.index_select(&self.frame_index, 1)?)?;
        let labels: Vec<Vec<i64>> = batch.iter().map(|e| e.labels.clone()).collect();
        let inputs: Vec<Vec<i64>> = batch.iter().map(|e| e.ids.iter().map(|&v| v as i64).collect()).collect();
        let (lab, w) = frame_labels(&labels, &inputs, &self.frame_positions, cfg.alpha, cfg.beta);
        let frame = weighted_frame_ce(&frame_logits, &lab, &w)?;
        let wp = self.waypoints(&hidden, batch)?;
        let q = self.action_index.dim(0)?;
        if let Some(e) = batch.iter().find(|e| e.waypoints.len() != q) {
            candle_core::bail!("an example has {} waypoint targets, the sequence has {q} action queries", e.waypoints.len());
        }
        let gt = Tensor::from_vec(batch.iter().flat_map(|e| e.waypoints.iter().flatten().copied()).collect::<Vec<_>>(), (b, q, 3), dev)?;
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

/// Writes weights (`path`, with the VLA config it was trained with when given), optimizer
/// moments (`path` with `.optim.safetensors`) atomically.
pub fn save(varmap: &VarMap, opt: &AdamW, cfg: Option<&crate::vla::Config>, path: &Path) -> Result<()> {
    let tmp = path.with_extension("safetensors.partial");
    let tensors: std::collections::HashMap<String, Tensor> = varmap.data().lock().expect("varmap lock").iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    crate::vla::checkpoint::save_safetensors(&tensors, cfg, &tmp)?;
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

/// Patch-decoder stage: mean squared error of the decoded frames (B, 3, H, W) in [-1, 1]
/// (PSNR is a function of it) against the true frames.
pub fn patch_decoder_step(dec: &crate::vla::patch_decoder::PatchDecoder, opt: &mut AdamW, context: &Tensor, planes: &Tensor, target: &Tensor, cfg: &TrainConfig) -> Result<StepLog> {
    let lr = cfg.lr_at(opt.step);
    let loss = (dec.forward(context, planes)? - target)?.sqr()?.mean_all()?;
    let grads = loss.backward()?;
    let grad_norm = opt.update(&grads, lr, cfg)?;
    let l = loss.to_scalar::<f32>()? as f64;
    Ok(StepLog { step: opt.step, lr, loss: l, frame_loss: l, traj_loss: 0.0, grad_norm })
}

/// A `VarBuilder` over `varmap` whose fresh variables are drawn from an RNG seeded by `seed` and
/// the variable's name (candle's CPU RNG cannot be seeded). A run is therefore reproducible, and
/// a variable starts the same in two models that share it (a depth and a no-depth model).
pub fn seeded_var_builder(varmap: &VarMap, seed: u64, dtype: DType, device: &Device) -> candle_nn::VarBuilder<'static> {
    candle_nn::VarBuilder::from_backend(Box::new(SeededVars { map: varmap.clone(), seed }), dtype, device.clone())
}

struct SeededVars {
    map: VarMap,
    seed: u64,
}

impl candle_nn::var_builder::SimpleBackend for SeededVars {
    fn get(&self, s: candle_core::Shape, name: &str, h: candle_nn::Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        if !self.map.data().lock().expect("varmap lock").contains_key(name) {
            let t = seeded_init(&s, h, self.seed, name)?.to_dtype(dtype)?.to_device(dev)?;
            self.map.data().lock().expect("varmap lock").insert(name.to_string(), Var::from_tensor(&t)?);
        }
        self.map.get(s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("`{name}`: a fresh model has no tensor without a shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.map.data().lock().expect("varmap lock").contains_key(name)
    }
}

/// `init` sampled with a ChaCha RNG seeded by (seed, FNV-1a of `name`), the same distributions
/// as candle's `Init::var`.
fn seeded_init(shape: &candle_core::Shape, init: candle_nn::Init, seed: u64, name: &str) -> Result<Tensor> {
    use candle_nn::init::{Init, NormalOrUniform};
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let name_hash = name.bytes().fold(0xcbf29ce484222325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100000001b3));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ name_hash);
    let n = shape.elem_count();
    let normal = |rng: &mut rand_chacha::ChaCha8Rng, mean: f64, std: f64| -> Vec<f32> {
        let d = rand_distr::Normal::new(mean, std.max(0.0)).expect("finite std");
        (0..n).map(|_| d.sample(rng) as f32).collect()
    };
    let uniform = |rng: &mut rand_chacha::ChaCha8Rng, lo: f64, up: f64| -> Vec<f32> {
        let d = rand_distr::Uniform::new(lo, up.max(lo + f64::EPSILON)).expect("lo < up");
        (0..n).map(|_| d.sample(rng) as f32).collect()
    };
    let values = match init {
        Init::Const(v) => vec![v as f32; n],
        Init::Randn { mean, stdev } => normal(&mut rng, mean, stdev),
        Init::Uniform { lo, up } => uniform(&mut rng, lo, up),
        Init::Kaiming { dist, fan, non_linearity } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Normal => normal(&mut rng, 0.0, std),
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(&mut rng, -bound, bound)
                }
            }
        }
    };
    Tensor::from_vec(values, shape.clone(), &Device::Cpu)
}
