//! The floors the benchmarks divide by: what the backbone's weights cost per token (FLOPs and
//! bytes read) and the box's read bandwidth, measured in the same run.

use anyhow::Result;
use std::time::Instant;
use uniworld_model::depth::DepthConfig;
use uniworld_model::vla::checkpoint::expected_depth_tensors;
use uniworld_model::vla::Config;

/// Parameters by role: `streamed` are read in full by every pass (all but the token embedding,
/// of which a pass gathers only its rows, and the lm_head); `code_head` are the lm_head's
/// generation-range rows, which a frame pass also reads for its code logits (an action pass
/// reads no logits); `linear` multiply every prefill token.
pub struct WeightCount {
    pub streamed: usize,
    pub code_head: usize,
    pub linear: usize,
}

impl WeightCount {
    pub fn of(cfg: &Config) -> Result<Self> {
        let mut no_depth = cfg.clone();
        no_depth.depth = None;
        let shapes = uniworld_model::vla::checkpoint::expected_tensors(&no_depth);
        let count = |keep: &dyn Fn(&str, &[usize]) -> bool| {
            shapes.iter().filter(|(k, s)| keep(k, s)).map(|(_, s)| s.iter().product::<usize>()).sum::<usize>()
        };
        let range = cfg.tokens().generation_range();
        Ok(Self {
            streamed: count(&|k, _| !k.contains("embed_tokens") && !k.contains("lm_head")),
            code_head: (range.end - range.start) as usize * (cfg.phi.hidden_size + 1),
            linear: count(&|k, s| k.starts_with("showo.model.layers.") && k.ends_with(".weight") && s.len() == 2),
        })
    }

    /// 2 FLOPs per multiply-add: every layer's linear weights on every token, plus QK^T and PV
    /// over the full square (the mask does not skip work).
    pub fn prefill_flops(&self, cfg: &Config, tokens: usize) -> f64 {
        let (t, h, l) = (tokens as f64, cfg.phi.hidden_size as f64, cfg.phi.num_hidden_layers as f64);
        2.0 * t * self.linear as f64 + l * 4.0 * t * t * h
    }

    /// One cached pass of `tokens` new tokens over a KV cache of `kv`: every layer's linears
    /// on each token, the code rows of the lm_head where the pass reads `logits`, and QK^T and
    /// PV against the cache.
    pub fn pass_flops(&self, cfg: &Config, tokens: usize, kv: usize, logits: bool) -> f64 {
        let (t, h, l) = (tokens as f64, cfg.phi.hidden_size as f64, cfg.phi.num_hidden_layers as f64);
        let head = if logits { self.code_head } else { 0 };
        2.0 * t * (self.linear + head) as f64 + 4.0 * t * kv as f64 * h * l
    }
}

/// FLOPs of fusing `frames` context depth frames of `per_frame` tokens each into the prefix
/// (spec §8.4), 2 per multiply-add: every weight matrix of the context path (`context_mlp`,
/// the context cross-attention, its projector) on each row, and QKᵀ and PV within each frame.
/// The depth MagVIT's convolutions are counted by the conv kernels themselves.
pub fn context_depth_fusion_flops(depth: &DepthConfig, frames: usize, per_frame: usize) -> Result<f64> {
    let prefixes =
        ["context_mlp.", "depth_cross_attention_module.context_cross_attention.", "depth_cross_attention_module.context_projector."];
    let matrices: usize = expected_depth_tensors(depth)?
        .iter()
        .filter(|t| t.shape.len() == 2 && prefixes.iter().any(|p| t.key.starts_with(&format!("depth_encoder.{p}"))))
        .map(|t| t.shape.iter().product::<usize>())
        .sum();
    let (rows, n, w) = ((frames * per_frame) as f64, per_frame as f64, depth.width as f64);
    Ok(2.0 * rows * matrices as f64 + 4.0 * frames as f64 * n * n * w)
}

/// Best of 3 multi-threaded sums over a 512 MiB buffer, in GB/s.
pub fn read_bandwidth_gbs(threads: usize) -> f64 {
    let buf = vec![1.0f32; 128 << 20];
    let chunk = buf.len().div_ceil(threads.max(1));
    (0..3)
        .map(|_| {
            let t = Instant::now();
            let total: f32 = std::thread::scope(|s| {
                // 16 independent lanes, so the loop vectorises and the read, not the add chain, is timed.
                let sum = |c: &[f32]| -> f32 {
                    let mut lanes = [0f32; 16];
                    for block in c.chunks_exact(16) {
                        lanes.iter_mut().zip(block).for_each(|(l, &x)| *l += x);
                    }
                    lanes.iter().sum::<f32>() + c.chunks_exact(16).remainder().iter().sum::<f32>()
                };
                let parts: Vec<_> = buf.chunks(chunk).map(|c| s.spawn(move || sum(c))).collect();
                parts.into_iter().map(|p| p.join().expect("sum thread")).sum()
            });
            std::hint::black_box(total);
            (buf.len() * 4) as f64 / t.elapsed().as_secs_f64() / 1e9
        })
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use uniworld_model::tokenizer::MagvitConfig;

    /// The context path's matrices, counted by hand from spec §8.4: `context_mlp` C→W→W, the
    /// cross-attention's q, k, v, out (4 W²) and FFN W→4W→W (8 W²), the projector W→W→W; the
    /// dynamic path's and the depth MagVIT's weights are not in it.
    #[test]
    fn context_depth_fusion_counts_each_context_matrix_once_per_row() {
        let depth = DepthConfig { width: 64, heads: 8, tokenizer: MagvitConfig::small() };
        let (w, c) = (64.0, depth.cde_channels() as f64);
        let matrices = c * w + w * w + 4.0 * w * w + 8.0 * w * w + 2.0 * w * w;
        let (frames, per_frame) = (2.0, 448.0);
        let expected = 2.0 * frames * per_frame * matrices + 4.0 * frames * per_frame * per_frame * w;
        let got = context_depth_fusion_flops(&depth, 2, 448).unwrap();
        assert_eq!(got, expected);
    }
}
