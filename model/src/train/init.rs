//! Where a run's weights start: the checkpoint of an earlier stage (`--init`), the action
//! head's output at the mean training waypoint, and the closed-form refit of that output layer.

use super::card::HeadRefit;
use super::config::Example;
use super::objectives::Trainer;
use crate::bail;
use crate::error::{Context, Result};
use crate::vla::{Config, UniWorldVla};
use candle_core::Tensor;
use candle_nn::VarMap;
use std::path::Path;

/// Sets the variables of `varmap` that `init` (a checkpoint) also holds to its tensors; the
/// others keep their fresh initialisation. Another scheme's action queries are mapped to ours by
/// nearest waypoint time. Returns how many were loaded.
pub fn init_from_checkpoint(varmap: &VarMap, model: &UniWorldVla, cfg: &Config, preset: &str, init: &Path) -> Result<usize> {
    let tensors = crate::weights::read_tensors(init)?;
    let data = varmap.data().lock().expect("varmap lock");
    let mut loaded = 0;
    let init_scheme = crate::vla::checkpoint::recorded_scheme(init)?.unwrap_or_default();
    for (name, var) in data.iter() {
        if let Some(t) = tensors.get(name) {
            if name == "action_queries.weight" && init_scheme != cfg.scheme && t.dims()[1..] == var.dims()[1..] {
                // Another scheme's queries: each of ours starts from the one that predicted
                // the nearest waypoint time there.
                let theirs = init_scheme.query_tenths(cfg.layout.actions);
                let mut rows: Vec<u32> = model
                    .query_tenths()
                    .iter()
                    .map(|&ours| (0..theirs.len()).min_by_key(|&j| theirs[j].abs_diff(ours)).unwrap_or(0) as u32)
                    .collect();
                rows.resize(var.dims()[0], 0);
                if rows.iter().any(|&r| r as usize >= t.dims()[0]) {
                    bail!("{}: `{name}` has {} rows, scheme {init_scheme} needs {}", init.display(), t.dims()[0], theirs.len());
                }
                var.set(&t.index_select(&Tensor::new(rows.as_slice(), t.device())?, 0)?.to_dtype(var.dtype())?)?;
                loaded += 1;
                tracing::info!("action queries mapped from scheme {init_scheme} to {} by nearest waypoint time", cfg.scheme);
                continue;
            }
            if t.dims() != var.dims() {
                bail!("{}: `{name}` is {:?}, the model expects {:?}", init.display(), t.dims(), var.dims());
            }
            var.set(&t.to_dtype(var.dtype())?)?;
            loaded += 1;
        }
    }
    if loaded == 0 {
        bail!("{}: none of its tensors belong to preset `{}`", init.display(), preset);
    }
    tracing::info!(loaded, of = data.len(), "initialised from {}", init.display());
    Ok(loaded)
}

/// Refits `pred_trajectory` (the action head's last, linear layer) by weighted ridge regression:
/// the teacher-forced features it reads (`ActionHead::features`, every query of every training
/// scene) against the waypoint minus the prior, row k weighted 1/(k+1)^2. Adam moves each weight by about lr per step,
/// so on a CPU budget the zero-initialised layer lags far behind what its input already holds
/// (a probe after 100 steps: 0.16/0.59/1.59/3.28 m at 1-4 s vs the head's 0.29/0.99/2.30/4.41);
/// the least-squares optimum of a linear layer is one solve away.
pub fn refit_head(varmap: &VarMap, model: &UniWorldVla, trainer: &Trainer, set: &[Example]) -> Result<HeadRefit> {
    const RIDGE: f64 = 0.3;
    let mut rows: Vec<Vec<f64>> = Vec::new();
    let mut row_weights: Vec<f64> = Vec::new();
    let mut targets: Vec<[f64; 3]> = Vec::new();
    let mut before = 0.0;
    let times = model.query_tenths();
    for (i, e) in set.iter().enumerate() {
        let hidden = trainer.query_hidden(&[e], &[i])?.detach();
        let feats = model.action_head.features(&hidden)?.squeeze(0)?.to_vec2::<f32>()?;
        let ego = Tensor::new(&e.ego, model.device())?.unsqueeze(0)?;
        let prior = prior_rows(model, &ego, &times)?;
        let head = model.action_head.forward(&hidden)?.squeeze(0)?.to_vec2::<f32>()?;
        for (k, &t) in times.iter().enumerate() {
            let mut r: Vec<f64> = feats[k].iter().map(|&v| v as f64).collect();
            r.push(1.0);
            rows.push(r);
            // Residuals grow ~quadratically with the horizon: weight (0.5 s / τ)^2 (scheme E's
            // waypoint k: 1/(k+1)^2) so every horizon's error counts relative to its own scale
            // (unweighted, 4 s dominates and 0.5-1 s get worse than constant velocity on
            // held-out scenes).
            row_weights.push((5.0 / t as f64).powi(2));
            targets.push(std::array::from_fn(|d| (e.waypoints[k][d] - prior[k][d]) as f64));
            before += (0..3).map(|d| (head[k][d] as f64 - targets.last().expect("pushed")[d]).abs()).sum::<f64>();
        }
    }
    let (n, f) = (rows.len(), rows.first().map(|r| r.len()).context("no training rows to refit on")?);
    let x = nalgebra::DMatrix::from_fn(n, f, |i, j| rows[i][j]);
    let y = nalgebra::DMatrix::from_fn(n, 3, |i, j| targets[i][j]);
    let xw = nalgebra::DMatrix::from_fn(n, f, |i, j| rows[i][j] * row_weights[i]);
    let mut gram = xw.transpose() * &x;
    for j in 0..f - 1 {
        gram[(j, j)] += RIDGE; // the bias column is not shrunk
    }
    let w = gram.cholesky().context("refit: the feature Gram matrix is not positive definite")?.solve(&(xw.transpose() * &y)); // (f, 3)
    let after = (&x * &w - &y).abs().sum();
    let weight: Vec<f32> = (0..3).flat_map(|d| (0..f - 1).map(move |j| (d, j))).map(|(d, j)| w[(j, d)] as f32).collect();
    let bias: Vec<f32> = (0..3).map(|d| w[(f - 1, d)] as f32).collect();
    let data = varmap.data().lock().expect("varmap lock");
    let var = |name: &str| data.get(name).with_context(|| format!("refit: the model has no `{name}`"));
    var("pred_trajectory.weight")?.set(&Tensor::from_vec(weight, (3, f - 1), model.device())?)?;
    var("pred_trajectory.bias")?.set(&Tensor::from_vec(bias, 3, model.device())?)?;
    let refit =
        HeadRefit { scenes: set.len(), rows: n, ridge: RIDGE, l1_before: before / (3 * n) as f64, l1_after: after / (3 * n) as f64 };
    tracing::info!(l1_before = refit.l1_before, l1_after = refit.l1_after, rows = n, "refit pred_trajectory");
    Ok(refit)
}

/// The model's waypoint prior at `times` for one ego status (1, 8): a row per time, zeros
/// where the model has none.
fn prior_rows(model: &UniWorldVla, ego: &Tensor, times: &[u32]) -> Result<Vec<Vec<f32>>> {
    Ok(match model.waypoint_prior(ego, times)? {
        Some(p) => p.squeeze(0)?.to_vec2::<f32>()?,
        None => vec![vec![0.0; 3]; times.len()],
    })
}

/// `pred_trajectory.bias` = the mean (x, y, heading) of what the head must output over every
/// training waypoint (the waypoint minus the model's prior), and a zero `pred_trajectory.weight`,
/// so the head starts at that average.
pub fn set_mean_waypoint_bias(varmap: &VarMap, model: &UniWorldVla, set: &[Example]) -> Result<()> {
    let mut sum = [0f64; 3];
    let times = model.query_tenths();
    for e in set {
        let ego = Tensor::new(&e.ego, model.device())?.unsqueeze(0)?;
        let prior = prior_rows(model, &ego, &times)?;
        for (w, p) in e.waypoints.iter().zip(&prior) {
            (0..3).for_each(|c| sum[c] += (w[c] - p[c]) as f64);
        }
    }
    let n = (set.len() * times.len()).max(1) as f64;
    let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    let data = varmap.data().lock().expect("varmap lock");
    let bias = data.get("pred_trajectory.bias").context("the model has no `pred_trajectory.bias`")?;
    bias.set(&Tensor::new(mean.as_slice(), bias.device())?.to_dtype(bias.dtype())?)?;
    // A zero output layer: the first prediction is exactly prior + mean, not prior + noise.
    let weight = data.get("pred_trajectory.weight").context("the model has no `pred_trajectory.weight`")?;
    weight.set(&weight.zeros_like()?)?;
    Ok(())
}
