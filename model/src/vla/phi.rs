//! Phi-1.5 decoder with per-head q/k LayerNorm, partial rotary embeddings, an explicit
//! additive mask and a KV cache (upstream models/phi.py, HF `PhiForCausalLM`).
//!
//! Layer: `x + Attn(LN(x)) + MLP(LN(x))` — attention and MLP in parallel from one LayerNorm.

use super::config::PhiConfig;
use crate::nn::linear::packed_linear;
use crate::nn::Linear;
use crate::nn::{layer_norm, LayerNorm};
use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{kv_cache::KvCache, Embedding, VarBuilder};

/// cos/sin tables for the rotary channels of every position.
#[derive(Debug, Clone)]
struct Rotary {
    cos: Tensor,
    sin: Tensor,
    dim: usize,
}

impl Rotary {
    fn new(cfg: &PhiConfig, dtype: DType, dev: &Device) -> Result<Self> {
        let dim = cfg.rotary_dim();
        let inv: Vec<f32> = (0..dim / 2).map(|i| 1.0 / (cfg.rope_theta.powf(2.0 * i as f64 / dim as f64)) as f32).collect();
        let inv = Tensor::from_vec(inv, (1, dim / 2), dev)?;
        let pos = Tensor::arange(0u32, cfg.max_position_embeddings as u32, dev)?
            .to_dtype(DType::F32)?
            .reshape((cfg.max_position_embeddings, 1))?;
        let freqs = pos.matmul(&inv)?;
        Ok(Self { cos: freqs.cos()?.to_dtype(dtype)?, sin: freqs.sin()?.to_dtype(dtype)?, dim })
    }

    /// Rotate-half RoPE on the first `dim` channels of (B, heads, T, head_dim).
    fn apply(&self, x: &Tensor, pos: usize) -> Result<Tensor> {
        let (_, _, t, hd) = x.dims4()?;
        let cos = self.cos.narrow(0, pos, t)?;
        let sin = self.sin.narrow(0, pos, t)?;
        let rot = x.narrow(D::Minus1, 0, self.dim)?.contiguous()?;
        let rot = crate::nn::rope(&rot, &cos, &sin)?;
        if self.dim == hd {
            return Ok(rot);
        }
        let pass = x.narrow(D::Minus1, self.dim, hd - self.dim)?;
        Tensor::cat(&[rot, pass], D::Minus1)
    }
}

/// Which query rows should return their attention probabilities (per layer and head).
#[derive(Debug, Clone, Copy)]
pub enum Capture<'a> {
    None,
    Rows(&'a [usize]),
}

/// The attention probabilities (B, heads, rows, keys) of query `rows` of a pass: the softmax
/// of their scaled scores plus their mask rows, the same row-wise softmax the pass applies.
fn row_probabilities(q: &Tensor, k: &Tensor, scale: f64, mask: Option<&Tensor>, rows: &[usize]) -> Result<Tensor> {
    let idx = Tensor::from_vec(rows.iter().map(|&r| r as u32).collect::<Vec<_>>(), rows.len(), q.device())?;
    let scores = (q.index_select(&idx, 2)?.matmul(&k.t()?)? * scale)?;
    let scores = match mask {
        Some(m) => scores.broadcast_add(&m.index_select(&idx, m.rank() - 2)?.to_dtype(DType::F32)?)?,
        None => scores,
    };
    crate::nn::softmax_last_dim(&scores)
}

#[derive(Debug)]
struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    dense: Linear,
    q_layernorm: Option<LayerNorm>,
    k_layernorm: Option<LayerNorm>,
    heads: usize,
    head_dim: usize,
}

impl Attention {
    fn load(cfg: &PhiConfig, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        let hd = cfg.head_dim();
        let (q_layernorm, k_layernorm) = if cfg.qk_layernorm {
            (
                Some(layer_norm(hd, cfg.layer_norm_eps, vb.pp("q_layernorm"))?),
                Some(layer_norm(hd, cfg.layer_norm_eps, vb.pp("k_layernorm"))?),
            )
        } else {
            (None, None)
        };
        Ok(Self {
            q_proj: packed_linear(h, h, vb.pp("q_proj"))?,
            k_proj: packed_linear(h, h, vb.pp("k_proj"))?,
            v_proj: packed_linear(h, h, vb.pp("v_proj"))?,
            dense: packed_linear(h, h, vb.pp("dense"))?,
            q_layernorm,
            k_layernorm,
            heads: cfg.num_attention_heads,
            head_dim: hd,
        })
    }

    /// `limits`: `mask` as per-query key limits (`attention::key_limits`), when it has that form.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        x: &Tensor,
        pos: usize,
        mask: Option<&Tensor>,
        limits: Option<&[u32]>,
        rotary: &Rotary,
        cache: Option<&mut KvCache>,
        capture: Capture,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let (b, t, _) = x.dims3()?;
        let split = |y: Tensor, ln: &Option<LayerNorm>| -> Result<Tensor> {
            let y = y.reshape((b, t, self.heads, self.head_dim))?;
            let y = match ln {
                Some(ln) => ln.forward(&y)?,
                None => y,
            };
            y.transpose(1, 2)?.contiguous()
        };
        let in_dtype = x.dtype();
        // Attention runs in f32 whatever the weights (scores and softmax in f32, as the eager
        // path does); the new tokens' k and v are widened once, so the cache holds f32 and no
        // pass re-widens it.
        let q = rotary.apply(&split(self.q_proj.forward(x)?, &self.q_layernorm)?, pos)?.to_dtype(DType::F32)?;
        let k = rotary.apply(&split(self.k_proj.forward(x)?, &self.k_layernorm)?, pos)?.to_dtype(DType::F32)?.contiguous()?;
        let v = split(self.v_proj.forward(x)?, &None)?.to_dtype(DType::F32)?;
        let (k, v) = match cache {
            Some(c) => c.append(&k, &v)?,
            None => (k, v),
        };
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        // An incremental pass sees every cached key (no mask), the prefill a prefix of the keys
        // per query (the omni-attention mask, as `limits`): both go through the fused kernel;
        // any other mask stays on candle's path. Capturing does not change the path, so a
        // recorded rollout computes exactly what an unrecorded one does.
        let fused = if mask.is_none() || limits.is_some() {
            crate::kernels::attention::fused_attention(&q, &k, &v, scale as f32, limits)?
        } else {
            None
        };
        let out = match fused {
            Some(out) => out,
            None => {
                let scores = (q.matmul(&k.t()?)? * scale)?;
                let scores = match mask {
                    Some(m) => scores.broadcast_add(m)?,
                    None => scores,
                };
                crate::nn::softmax_last_dim(&scores)?.matmul(&v)?
            }
        };
        let captured = match capture {
            Capture::None => None,
            Capture::Rows(rows) => Some(row_probabilities(&q, &k, scale, mask, rows)?),
        };
        let out = out.to_dtype(in_dtype)?.transpose(1, 2)?.reshape((b, t, self.heads * self.head_dim))?;
        Ok((self.dense.forward(&out)?, captured))
    }
}

#[derive(Debug)]
struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    fn load(cfg: &PhiConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: packed_linear(cfg.hidden_size, cfg.intermediate_size, vb.pp("fc1"))?,
            fc2: packed_linear(cfg.intermediate_size, cfg.hidden_size, vb.pp("fc2"))?,
        })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // gelu_new = tanh approximation (candle's `gelu`).
        self.fc2.forward(&self.fc1.forward_gelu(x)?)
    }
}

#[derive(Debug)]
struct DecoderLayer {
    self_attn: Attention,
    mlp: Mlp,
    input_layernorm: LayerNorm,
}

/// Per-layer KV caches of one rollout.
#[derive(Debug, Clone)]
pub struct Cache {
    layers: Vec<KvCache>,
}

impl Cache {
    /// Preallocated for `max_len` tokens (the whole rollout), so appends never reallocate.
    pub fn new(layers: usize, max_len: usize) -> Self {
        Self { layers: (0..layers).map(|_| KvCache::new(2, max_len)).collect() }
    }
    pub fn len(&self) -> usize {
        self.layers.first().map(|c| c.current_seq_len()).unwrap_or(0)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Output of one backbone pass.
#[derive(Debug)]
pub struct PassOutput {
    /// Final LayerNorm output (B, T, H).
    pub hidden: Tensor,
    /// Per layer, the probabilities (B, heads, rows, keys) of the captured rows.
    pub attention: Vec<Tensor>,
}

/// The decoder stack (`showo.model`).
#[derive(Debug)]
pub struct PhiModel {
    pub embed_tokens: Embedding,
    layers: Vec<DecoderLayer>,
    final_layernorm: LayerNorm,
    rotary: Rotary,
    pub config: PhiConfig,
}

impl PhiModel {
    pub fn load(cfg: &PhiConfig, vocab_rows: usize, vb: VarBuilder) -> Result<Self> {
        let embed_tokens = candle_nn::embedding(vocab_rows, cfg.hidden_size, vb.pp("embed_tokens"))?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| {
                let vb = vb.pp("layers").pp(i);
                Ok(DecoderLayer {
                    self_attn: Attention::load(cfg, vb.pp("self_attn"))?,
                    mlp: Mlp::load(cfg, vb.pp("mlp"))?,
                    input_layernorm: layer_norm(cfg.hidden_size, cfg.layer_norm_eps, vb.pp("input_layernorm"))?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let final_layernorm = layer_norm(cfg.hidden_size, cfg.layer_norm_eps, vb.pp("final_layernorm"))?;
        let rotary = Rotary::new(cfg, vb.dtype(), vb.device())?;
        Ok(Self { embed_tokens, layers, final_layernorm, rotary, config: cfg.clone() })
    }

    pub fn new_cache(&self, max_len: usize) -> Cache {
        Cache::new(self.layers.len(), max_len)
    }

    /// One pass over `embeds` (B, T, H) at positions `cache.len() ..`, with an additive mask
    /// (1 or B, 1, T, past + T); `None` = everything allowed.
    pub fn forward_embeds(
        &self,
        embeds: &Tensor,
        mask: Option<&Tensor>,
        mut cache: Option<&mut Cache>,
        capture: Capture,
    ) -> Result<PassOutput> {
        let pos = cache.as_ref().map(|c| c.len()).unwrap_or(0);
        let mut x = embeds.clone();
        let mut attention = Vec::new();
        // Once per pass, not per layer (training keeps candle's differentiable path).
        let limits = match mask {
            Some(m) if !embeds.track_op() => crate::kernels::attention::key_limits(m)?,
            _ => None,
        };
        for (i, layer) in self.layers.iter().enumerate() {
            let h = layer.input_layernorm.forward(&x)?;
            let kv = cache.as_mut().map(|c| &mut c.layers[i]);
            let (a, probs) = layer.self_attn.forward(&h, pos, mask, limits.as_deref(), &self.rotary, kv, capture)?;
            let m = layer.mlp.forward(&h)?;
            x = ((a + m)? + x)?;
            if let Some(p) = probs {
                attention.push(p);
            }
        }
        Ok(PassOutput { hidden: self.final_layernorm.forward(&x)?, attention })
    }
}
