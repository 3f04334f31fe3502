//! Training losses (upstream models/modeling_showo.py `navsim_forward`, mode navsim_alt;
//! models/weighted_cross_entropy.py): dynamic-weighted frame cross-entropy, plain mean CE,
//! trajectory L1, and the grouped token-weighted CE.

use candle_core::{DType, IndexOp, Result, Tensor, D};

/// Per-position cross-entropy (no shift) of `logits` (N, V) against `labels` (N); 0 where the
/// label is -100.
pub fn cross_entropy_per_position(logits: &Tensor, labels: &[i64]) -> Result<Vec<f32>> {
    let logits = logits.to_dtype(DType::F32)?;
    let lsm = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
    let safe: Vec<u32> = labels.iter().map(|&l| if l < 0 { 0 } else { l as u32 }).collect();
    let idx = Tensor::from_vec(safe, (labels.len(), 1), logits.device())?;
    let picked = lsm.gather(&idx, 1)?.squeeze(1)?.to_vec1::<f32>()?;
    Ok(picked.iter().zip(labels).map(|(&lp, &l)| if l < 0 { 0.0 } else { -lp }).collect())
}

/// Frame-loss positions: after the second `<|sot|>`, inside `<|sod|>`..`<|eod|>` blocks
/// (delimiters included), from one row of ids.
pub fn frame_positions(ids: &[i64], sot: i64, sod: i64, eod: i64) -> Vec<usize> {
    let second_sot = ids.iter().enumerate().filter(|(_, &v)| v == sot).nth(1).map(|(i, _)| i).unwrap_or(0);
    let mut out = Vec::new();
    let mut inside = false;
    for (p, &v) in ids.iter().enumerate().skip(second_sot + 1) {
        if v == sod {
            inside = true;
        }
        if inside {
            out.push(p);
        }
        if v == eod {
            inside = false;
        }
    }
    out
}

/// Differentiable weighted CE of `frame_logits` (B, P, V) against `labels` (B×P): Σ w·CE /
/// (B·P); a label of -100 contributes 0 but is counted (upstream's divisor).
pub fn weighted_frame_ce(frame_logits: &Tensor, labels: &[Vec<i64>], weights: &[Vec<f32>]) -> Result<Tensor> {
    let (b, p, v) = frame_logits.dims3()?;
    let dev = frame_logits.device();
    let lsm = candle_nn::ops::log_softmax(&frame_logits.to_dtype(DType::F32)?.reshape((b * p, v))?, D::Minus1)?;
    let flat: Vec<i64> = labels.iter().flatten().copied().collect();
    let idx = Tensor::from_vec(flat.iter().map(|&l| l.max(0) as u32).collect::<Vec<_>>(), (b * p, 1), dev)?;
    let w: Vec<f32> = flat.iter().zip(weights.iter().flatten()).map(|(&l, &w)| if l < 0 { 0.0 } else { w }).collect();
    let w = Tensor::from_vec(w, b * p, dev)?;
    (lsm.gather(&idx, 1)?.squeeze(1)?.neg()? * w)?.sum_all()? / (b * p) as f64
}

/// Dynamic-weighted CE: Σ w·CE / (B × positions), w = beta where label == input id, else
/// alpha; positions taken from row 0 and used for every row.
pub fn dynamic_weighted_loss(
    logits: &Tensor,
    labels: &[Vec<i64>],
    ids: &[Vec<i64>],
    positions: &[usize],
    alpha: f32,
    beta: f32,
) -> Result<f32> {
    let rows = Tensor::from_vec(positions.iter().map(|&p| p as u32).collect::<Vec<_>>(), positions.len(), logits.device())?;
    let frame_logits = logits.index_select(&rows, 1)?;
    let (lab, w) = frame_labels(labels, ids, positions, alpha, beta);
    weighted_frame_ce(&frame_logits, &lab, &w)?.to_scalar::<f32>()
}

/// Labels and dynamic weights at `positions`: beta where the label equals the input id
/// (an unchanged token), alpha elsewhere.
pub fn frame_labels(labels: &[Vec<i64>], ids: &[Vec<i64>], positions: &[usize], alpha: f32, beta: f32) -> (Vec<Vec<i64>>, Vec<Vec<f32>>) {
    labels
        .iter()
        .zip(ids)
        .map(|(lab, inp)| {
            (positions.iter().map(|&p| lab[p]).collect(), positions.iter().map(|&p| if lab[p] == inp[p] { beta } else { alpha }).collect())
        })
        .unzip()
}

/// Plain mean CE over the frame positions whose label is not -100.
pub fn plain_frame_loss(logits: &Tensor, labels: &[Vec<i64>], positions: &[usize]) -> Result<f32> {
    let mut total = 0f32;
    let mut count = 0usize;
    for (b, lab) in labels.iter().enumerate() {
        let rows = Tensor::from_vec(positions.iter().map(|&p| p as u32).collect::<Vec<_>>(), positions.len(), logits.device())?;
        let l = logits.i(b)?.index_select(&rows, 0)?;
        let pl: Vec<i64> = positions.iter().map(|&p| lab[p]).collect();
        let ce = cross_entropy_per_position(&l, &pl)?;
        for (j, &p) in positions.iter().enumerate() {
            if lab[p] >= 0 {
                total += ce[j];
                count += 1;
            }
        }
    }
    Ok(total / count.max(1) as f32)
}

/// L1 between predicted and ground-truth waypoints, mean over every element.
pub fn trajectory_l1(pred: &Tensor, gt: &Tensor) -> Result<Tensor> {
    (pred - gt)?.abs()?.mean_all()
}

/// Result of the grouped token-weighted CE for one classification group.
#[derive(Debug, Clone)]
pub struct GroupLoss {
    /// (B, L) CE · weight.
    pub per_token: Vec<Vec<f32>>,
    /// Σ CE·w / Σ w over group positions with a label.
    pub group_loss: f32,
    pub total_tokens: usize,
    pub weighted_token_count: f32,
}

/// `token_weighted_cross_entropy_loss` with one group [start, end, g, alpha, beta]: group
/// positions per row over the whole sequence, `<|sod|>`..first `<|eod|>`, delimiters included.
pub fn token_weighted_group_loss(
    logits: &Tensor,
    labels: &[Vec<i64>],
    ids: &[Vec<i64>],
    start: i64,
    end: i64,
    alpha: f32,
    beta: f32,
) -> Result<GroupLoss> {
    let mut per_token = Vec::new();
    let (mut num, mut den, mut count) = (0f32, 0f32, 0usize);
    for (b, (lab, inp)) in labels.iter().zip(ids).enumerate() {
        let ce = cross_entropy_per_position(&logits.i(b)?, lab)?;
        let mut in_group = vec![false; inp.len()];
        let mut p = 0;
        while p < inp.len() {
            if inp[p] == start {
                let e = (p + 1..inp.len()).find(|&q| inp[q] == end).unwrap_or(inp.len() - 1);
                in_group[p..=e].iter_mut().for_each(|g| *g = true);
                p = e + 1;
            } else {
                p += 1;
            }
        }
        let mut row = vec![0f32; inp.len()];
        for q in 0..inp.len() {
            if in_group[q] {
                let w = if lab[q] == inp[q] { beta } else { alpha };
                row[q] = ce[q] * w;
                if lab[q] >= 0 {
                    num += ce[q] * w;
                    den += w;
                    count += 1;
                }
            }
        }
        per_token.push(row);
    }
    Ok(GroupLoss { per_token, group_loss: num / den.max(1e-12), total_tokens: count, weighted_token_count: den })
}
