//! The Uni-World VLA: Phi backbone, ego MLP, action queries and action head
//! (upstream models/modeling_showo.py `Showo`: `init_ego`, `init_action`, `action_forward`).

use super::config::{Config, WaypointPrior};
use super::phi::{Cache, Capture, PassOutput, PhiModel};
use super::sequence::Sequence;
use super::tokens::Special;
use crate::depth::DepthEncoder;
use crate::nn::{linear, Linear};
use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

/// `ego_mlps`: Linear(8, H/2) -> SiLU -> Linear(H/2, H).
#[derive(Debug)]
pub struct EgoMlp {
    l0: Linear,
    l2: Linear,
}

impl EgoMlp {
    pub fn load(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let h = cfg.phi.hidden_size;
        Ok(Self { l0: linear(cfg.ego_dim, h / 2, vb.pp("0"))?, l2: linear(h / 2, h, vb.pp("2"))? })
    }
    pub fn forward(&self, ego: &Tensor) -> Result<Tensor> {
        self.l2.forward(&self.l0.forward(ego)?.silu()?)
    }
}

/// `pred_act_mlps` + `pred_trajectory`: Linear(H, H/2) -> SiLU -> Linear(H/2, H/2) -> Linear(H/2, 3).
#[derive(Debug)]
pub struct ActionHead {
    l0: Linear,
    l2: Linear,
    out: Linear,
}

impl ActionHead {
    pub fn load(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let h = cfg.phi.hidden_size;
        Ok(Self {
            l0: linear(h, h / 2, vb.pp("pred_act_mlps").pp("0"))?,
            l2: linear(h / 2, h / 2, vb.pp("pred_act_mlps").pp("2"))?,
            out: linear(h / 2, cfg.waypoint_dim, vb.pp("pred_trajectory"))?,
        })
    }
    /// No activation between `pred_act_mlps.2` and `pred_trajectory`, as upstream.
    pub fn forward(&self, hidden: &Tensor) -> Result<Tensor> {
        self.out.forward(&self.features(hidden)?)
    }
    /// What `pred_trajectory` reads: `pred_act_mlps` of the query's hidden state (…, H/2).
    pub fn features(&self, hidden: &Tensor) -> Result<Tensor> {
        self.l2.forward(&self.l0.forward(hidden)?.silu()?)
    }
}

/// The whole model, module tree = checkpoint key tree.
#[derive(Debug)]
pub struct UniWorldVla {
    pub config: Config,
    pub phi: PhiModel,
    pub lm_head: Linear,
    pub action_queries: Tensor,
    pub ego_mlp: EgoMlp,
    pub action_head: ActionHead,
    /// Present when the config has depth and the checkpoint carries `depth_encoder.*`.
    pub depth_encoder: Option<DepthEncoder>,
}

/// A key every depth checkpoint has; its presence decides whether depth is loaded.
pub const DEPTH_PROBE_KEY: &str = "depth_encoder.context_mlp.0.weight";

impl UniWorldVla {
    pub fn load(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let rows = cfg.total_vocab();
        let h = cfg.phi.hidden_size;
        let showo = vb.pp("showo");
        Ok(Self {
            phi: PhiModel::load(&cfg.phi, rows, showo.pp("model"))?,
            lm_head: linear(h, rows, showo.pp("lm_head"))?,
            action_queries: vb.pp("action_queries").get_with_hints(
                (cfg.action_queries, h),
                "weight",
                candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 },
            )?,
            ego_mlp: EgoMlp::load(cfg, vb.pp("ego_mlps"))?,
            action_head: ActionHead::load(cfg, vb.clone())?,
            depth_encoder: match &cfg.depth {
                Some(d) if vb.contains_tensor(DEPTH_PROBE_KEY) => Some(DepthEncoder::load(d, vb.pp("depth_encoder"))?),
                _ => None,
            },
            config: cfg.clone(),
        })
    }

    pub fn device(&self) -> &Device {
        self.action_queries.device()
    }
    pub fn dtype(&self) -> DType {
        self.action_queries.dtype()
    }

    /// Token embeddings (B, T) -> (B, T, H).
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        self.phi.embed_tokens.forward(ids)
    }

    /// Training-style input embeddings: token embeddings with the ego MLP output at the ego
    /// placeholder and action query k (`action_query_embeddings`) at the middle `<|act|>` of
    /// triple k.
    pub fn input_embeddings(&self, ids: &Tensor, seq: &Sequence, ego: &Tensor) -> Result<Tensor> {
        let ego_e = self.ego_embedding(ego)?;
        let mut e = self.with_ego(self.embed(ids)?, seq, &ego_e)?;
        let (b, _, h) = e.dims3()?;
        let queries = self.queries_with_ego(&ego_e)?;
        for (k, p) in seq.action_query_positions().into_iter().enumerate() {
            e = e.slice_assign(&[0..b, p..p + 1, 0..h], &queries.narrow(1, k, 1)?)?;
        }
        Ok(e)
    }

    /// The ego MLP output (B, 1, H) of the ego status (B, 8).
    fn ego_embedding(&self, ego: &Tensor) -> Result<Tensor> {
        let b = ego.dim(0)?;
        self.ego_mlp.forward(&ego.to_dtype(self.dtype())?)?.reshape((b, 1, self.config.phi.hidden_size))
    }

    /// Writes the ego embedding (B, 1, H) over the ego placeholder row of `e` (B, T, H).
    fn with_ego(&self, e: Tensor, seq: &Sequence, ego_e: &Tensor) -> Result<Tensor> {
        let (b, _, h) = e.dims3()?;
        let ep = seq.ego_position();
        e.slice_assign(&[0..b, ep..ep + 1, 0..h], ego_e)
    }

    /// The embeddings that stand at the action-query positions, (B, action_queries, H):
    /// `action_queries`, plus the ego embedding when `Config::ego_in_action_queries`.
    pub fn action_query_embeddings(&self, ego: &Tensor) -> Result<Tensor> {
        self.queries_with_ego(&self.ego_embedding(ego)?)
    }

    fn queries_with_ego(&self, ego_e: &Tensor) -> Result<Tensor> {
        let (b, _, h) = ego_e.dims3()?;
        let q = self.action_queries.unsqueeze(0)?.broadcast_as((b, self.config.action_queries, h))?;
        if self.config.ego_in_action_queries {
            q.broadcast_add(ego_e)
        } else {
            q.contiguous()
        }
    }

    /// Prefill embeddings: token embeddings of the prefix with the ego MLP output at the ego
    /// placeholder (B, prefix, H).
    pub fn prefix_embeddings(&self, seq: &Sequence, ids: &Tensor, ego: &Tensor) -> Result<Tensor> {
        self.with_ego(self.embed(&ids.narrow(1, 0, seq.prefix_len())?.contiguous()?)?, seq, &self.ego_embedding(ego)?)
    }

    /// Context depth tokens (1, F, n, H) from metric depth maps (F, 1, Hc, Wc) of the
    /// sequence's context frames: CDE, then `context_mlp` (spec §8.2–8.3).
    pub fn context_depth_tokens(&self, depth_m: &Tensor) -> Result<Tensor> {
        self.context_depth_tokens_from_cde(&self.context_depth_cde(depth_m)?)
    }

    /// The CDE feature of context depth maps (the part of `context_depth_tokens` before
    /// `context_mlp`; constant while the depth MagVIT is frozen, so training computes it once).
    pub fn context_depth_cde(&self, depth_m: &Tensor) -> Result<Tensor> {
        Ok(self.depth()?.cde(&depth_m.to_dtype(self.dtype())?)?.feature)
    }

    /// `context_mlp` over a CDE feature: (1, F, n, H).
    pub fn context_depth_tokens_from_cde(&self, cde: &Tensor) -> Result<Tensor> {
        self.depth()?.context_tokens(cde)?.unsqueeze(0)
    }

    /// The fused context embeddings of spec §8.4: the rows inside each context interval of
    /// `embeds` replaced by the cross-attention fusion with `depth_tokens` (B, F, n, H).
    pub fn fuse_context_depth(&self, embeds: &Tensor, seq: &Sequence, depth_tokens: &Tensor) -> Result<Tensor> {
        let intervals: Vec<std::ops::Range<usize>> = seq
            .segments
            .iter()
            .filter(|s| s.kind == super::sequence::SegmentKind::ContextFrame)
            .map(|s| s.start + 1..s.end() - 1)
            .collect();
        let b = embeds.dim(0)?;
        let tokens = depth_tokens.broadcast_as((b, depth_tokens.dim(1)?, depth_tokens.dim(2)?, depth_tokens.dim(3)?))?.contiguous()?;
        Ok(self.depth()?.depth_cross_attention_module.fuse(false, embeds, &intervals, &tokens)?.embeddings)
    }

    fn depth(&self) -> Result<&DepthEncoder> {
        self.depth_encoder.as_ref().ok_or_else(|| {
            candle_core::Error::Msg("this model has no depth encoder (no `depth_encoder.*` tensors in the checkpoint)".into())
        })
    }

    /// Embeddings of an action pass over queries `first..first + n`: [E(<|act|>), query…,
    /// E(<|act|>)], (B, n + 2, H), from the rollout's `action_query_embeddings` (B, action_queries,
    /// H). Scheme E: n = 1, the triple of upstream's action pass k.
    pub fn action_pass_embeddings(&self, first: usize, n: usize, queries: &Tensor) -> Result<Tensor> {
        let b = queries.dim(0)?;
        let act = self.config.tokens().special(Special::Act);
        let e = self.embed(&Tensor::new(&[act], self.device())?)?.unsqueeze(0)?.broadcast_as((b, 1, self.config.phi.hidden_size))?; // (B, 1, H)
        Tensor::cat(&[&e, &queries.narrow(1, first, n)?, &e], 1)
    }

    pub fn forward(&self, embeds: &Tensor, mask: Option<&Tensor>, cache: Option<&mut Cache>, capture: Capture) -> Result<PassOutput> {
        self.phi.forward_embeds(embeds, mask, cache, capture)
    }

    /// lm_head logits in f32.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        self.lm_head.forward(hidden)?.to_dtype(DType::F32)
    }

    /// The lm_head's logits over the generation range only (B, n, codes), f32: all a frame
    /// pass's decoding reads (`greedy_frame` and the rollout's summary take either form).
    pub fn code_logits(&self, hidden: &Tensor) -> Result<Tensor> {
        let range = self.config.tokens().generation_range();
        self.lm_head.forward_columns(hidden, range.start as usize..range.end as usize)?.to_dtype(DType::F32)
    }

    /// `logits`' generation-range columns, from full logits (..., V) or from `code_logits`.
    pub fn code_columns(&self, logits: &Tensor) -> Result<Tensor> {
        let range = self.config.tokens().generation_range();
        let codes = (range.end - range.start) as usize;
        match logits.dim(D::Minus1)? {
            v if v == self.config.total_vocab() => logits.narrow(D::Minus1, range.start as usize, codes),
            v if v == codes => Ok(logits.clone()),
            v => candle_core::bail!(
                "logits have {v} columns, expected the vocabulary's {} or its {codes} image codes",
                self.config.total_vocab()
            ),
        }
    }

    /// The trajectory the action head's output is added to (`Config::waypoint_prior`): (B, n, 3)
    /// f32 at the `tenths` (n times, tenths of a second after t) from the ego status (B, 8), or None.
    pub fn waypoint_prior(&self, ego: &Tensor, tenths: &[u32]) -> Result<Option<Tensor>> {
        match self.config.waypoint_prior {
            WaypointPrior::None => Ok(None),
            WaypointPrior::ConstantVelocity => {
                let n = tenths.len();
                let speed = ego.to_dtype(DType::F32)?.narrow(1, 0, 2)?.sqr()?.sum_keepdim(1)?.sqrt()?; // (B, 1)
                let times = Tensor::from_vec(tenths.iter().map(|&t| t as f32 / 10.0).collect::<Vec<_>>(), (1, n), ego.device())?;
                let x = speed.broadcast_mul(&times)?;
                let zero = x.zeros_like()?;
                Ok(Some(Tensor::stack(&[&x, &zero, &zero], 2)?))
            }
        }
    }

    /// The waypoint times of every action query of this model's rollout, in order (tenths).
    pub fn query_tenths(&self) -> Vec<u32> {
        self.config.scheme.query_tenths(self.config.layout.actions)
    }

    /// Waypoints (…, 3) from hidden states at action-query positions, f32 (the head alone,
    /// without `waypoint_prior`).
    pub fn waypoints(&self, hidden: &Tensor) -> Result<Tensor> {
        self.action_head.forward(hidden)?.to_dtype(DType::F32)
    }

    /// Greedy frame ids from the logits of a 30-row frame pass (B, 30, V), or their generation
    /// range (`code_logits`): rows 1..29, argmax over the generation range (ids >= vocab_size),
    /// wrapped in `<|sod|>`/`<|eod|>`.
    /// `input` (B rows of the 30 ids that pass was run over) and a `copy_bonus` > 0 add that
    /// much to the logit of the id each row holds now before the argmax (see `FrameDecode`).
    pub fn greedy_frame(&self, logits30: &Tensor, input: &[Vec<u32>], copy_bonus: f32) -> Result<Vec<Vec<u32>>> {
        let t = self.config.tokens();
        let range = t.generation_range();
        let n = self.config.layout.dynamic_tokens;
        let inner = self.code_columns(&logits30.narrow(1, 1, n)?)?;
        // Ties go to the lowest index, like torch.argmax: candle's argmax keeps the first max.
        let mut idx = inner.argmax(D::Minus1)?.to_dtype(DType::U32)?.to_vec2::<u32>()?;
        if copy_bonus > 0.0 {
            if input.len() != idx.len() || input.iter().any(|r| r.len() != n + 2) {
                candle_core::bail!("greedy_frame: the input frame must be {} rows of {} ids", idx.len(), n + 2);
            }
            // Only the max and the current id's logit matter: argmax(l + bonus·onehot(cur)) is
            // cur when l[cur] + bonus beats the max (a tie goes to the lower index).
            let cur: Vec<Vec<u32>> = input
                .iter()
                .map(|r| r[1..=n].iter().map(|&id| id.saturating_sub(range.start).min(range.end - range.start - 1)).collect())
                .collect();
            let inner = inner.to_dtype(DType::F32)?;
            let max = inner.max(D::Minus1)?.to_vec2::<f32>()?;
            let at_cur = inner
                .contiguous()?
                .gather(&Tensor::new(cur.clone(), inner.device())?.unsqueeze(D::Minus1)?, D::Minus1)?
                .squeeze(D::Minus1)?
                .to_vec2::<f32>()?;
            for b in 0..idx.len() {
                for j in 0..n {
                    let biased = at_cur[b][j] + copy_bonus;
                    if biased > max[b][j] || (biased == max[b][j] && cur[b][j] < idx[b][j]) {
                        idx[b][j] = cur[b][j];
                    }
                }
            }
        }
        Ok(idx
            .into_iter()
            .map(|row| {
                std::iter::once(t.special(Special::Sod))
                    .chain(row.into_iter().map(|j| j + range.start))
                    .chain(std::iter::once(t.special(Special::Eod)))
                    .collect()
            })
            .collect())
    }
}
