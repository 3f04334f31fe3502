//! The attention one query paid, as the rollout captures it for the debugger: per layer and
//! head, its probabilities over every key it could see (paper §3's "where does the planner
//! look"). The action pass captures its last action query; a frame pass the mean over its
//! code queries (what the predicted frame attends to).

use candle_core::{DType, IndexOp, Result, Tensor};

/// One query's attention, (layer, head, key), batch row 0.
#[derive(Debug, Clone, PartialEq)]
pub struct QueryAttention {
    pub layers: usize,
    pub heads: usize,
    pub keys: usize,
    /// Row-major over (layer, head, key).
    pub probs: Vec<f32>,
}

/// Which of a pass's captured query rows a `QueryAttention` holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CapturedRows {
    /// The last captured row (the step's last action query).
    Last,
    /// The mean over the captured rows (a frame pass's code queries).
    Mean,
}

impl QueryAttention {
    /// From a pass's per-layer captures (B, heads, rows, keys); `None` when nothing was captured.
    pub fn from_layers(layers: &[Tensor], rows: CapturedRows) -> Result<Option<Self>> {
        let Some(first) = layers.first() else { return Ok(None) };
        let (_, heads, n, keys) = first.dims4()?;
        let mut probs = Vec::with_capacity(layers.len() * heads * keys);
        for l in layers {
            let row0 = l.i(0)?.to_dtype(DType::F32)?;
            let picked = match rows {
                CapturedRows::Last => row0.narrow(1, n - 1, 1)?.squeeze(1)?,
                CapturedRows::Mean => row0.mean(1)?,
            };
            probs.extend(picked.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(Some(Self { layers: layers.len(), heads, keys, probs }))
    }

    /// Head `head` of layer `layer` over the keys.
    pub fn row(&self, layer: usize, head: usize) -> &[f32] {
        let start = (layer * self.heads + head) * self.keys;
        &self.probs[start..start + self.keys]
    }

    /// Per layer, the head-averaged row.
    pub fn layer_rows(&self) -> Vec<Vec<f32>> {
        (0..self.layers)
            .map(|l| {
                let mut acc = vec![0f32; self.keys];
                for h in 0..self.heads {
                    acc.iter_mut().zip(self.row(l, h)).for_each(|(a, p)| *a += p);
                }
                acc.iter_mut().for_each(|a| *a /= self.heads as f32);
                acc
            })
            .collect()
    }

    /// The row averaged over layers and heads: what the maps and the group shares show.
    pub fn averaged(&self) -> Vec<f32> {
        let rows = self.layer_rows();
        (0..self.keys).map(|p| rows.iter().map(|r| r[p]).sum::<f32>() / rows.len().max(1) as f32).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn last_and_mean_rows_keep_every_layer_and_head() {
        // Two layers of (B=1, heads=2, rows=2, keys=3).
        let l0 = Tensor::new(&[[[[0.1f32, 0.2, 0.7], [0.3, 0.3, 0.4]], [[0.5, 0.5, 0.0], [1.0, 0.0, 0.0]]]], &Device::Cpu).unwrap();
        let l1 = (l0.clone() * 0.5).unwrap();
        let last = QueryAttention::from_layers(&[l0.clone(), l1.clone()], CapturedRows::Last).unwrap().unwrap();
        assert_eq!((last.layers, last.heads, last.keys), (2, 2, 3));
        assert_eq!(last.row(0, 0), &[0.3, 0.3, 0.4]);
        assert_eq!(last.row(0, 1), &[1.0, 0.0, 0.0]);
        assert_eq!(last.row(1, 1), &[0.5, 0.0, 0.0]);
        let mean = QueryAttention::from_layers(&[l0, l1], CapturedRows::Mean).unwrap().unwrap();
        assert!((mean.row(0, 1)[0] - 0.75).abs() < 1e-7);
        let heads_avg = mean.layer_rows();
        assert!((heads_avg[0][2] - 0.275).abs() < 1e-7, "{heads_avg:?}");
        let all = mean.averaged();
        assert!((all[2] - (0.275 + 0.1375) / 2.0).abs() < 1e-6);
        assert!(QueryAttention::from_layers(&[], CapturedRows::Last).unwrap().is_none());
    }
}
