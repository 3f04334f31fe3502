//! AdamW with linear warm-up and half-cosine decay (`TrainConfig::lr_at`), global-norm gradient
//! clipping, and its moments saved beside the weights so that a run resumes where it stopped.

use super::config::{in_head_group, TrainConfig};
use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;
use std::collections::HashMap;
use std::path::Path;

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

/// Writes weights (`path`, with the VLA config it was trained with when given), optimizer
/// moments (`path` with `.optim.safetensors`) atomically.
pub fn save(varmap: &VarMap, opt: &AdamW, cfg: Option<&crate::vla::Config>, path: &Path) -> Result<()> {
    let tmp = path.with_extension("safetensors.partial");
    let tensors: std::collections::HashMap<String, Tensor> =
        varmap.data().lock().expect("varmap lock").iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    crate::vla::checkpoint::save_safetensors(&tensors, cfg, &tmp).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        candle_core::Error::Msg(format!("writing {}: {e}", tmp.display()))
    })?;
    std::fs::rename(&tmp, path).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))?;
    let opt_path = optim_path(path);
    let tmp = opt_path.with_extension("partial");
    candle_core::safetensors::save(&opt.state(), &tmp).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        candle_core::Error::Msg(format!("writing {}: {e}", tmp.display()))
    })?;
    std::fs::rename(&tmp, &opt_path).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", opt_path.display())))?;
    Ok(())
}

pub fn optim_path(path: &Path) -> std::path::PathBuf {
    path.with_extension("optim.safetensors")
}
