//! The floors the benchmarks divide by: what the backbone's weights cost per token (FLOPs and
//! bytes read) and the box's read bandwidth, measured in the same run.

use anyhow::Result;
use std::time::Instant;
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
