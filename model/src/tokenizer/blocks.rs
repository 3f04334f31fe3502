//! MagVIT-v2 building blocks (spec §7.1; upstream models/modeling_magvitv2.py, common_modules.py).

use crate::nn::{conv2d, group_norm, Conv2d, GroupNorm};
use candle_core::{Module, Result, Tensor, D};
use candle_nn::{linear, Conv2dConfig, Linear, VarBuilder};

/// GroupNorm(32, c, eps 1e-6), affine.
pub fn norm(c: usize, vb: VarBuilder) -> Result<GroupNorm> {
    group_norm(32, c, 1e-6, vb)
}

pub fn conv3x3(cin: usize, cout: usize, vb: VarBuilder) -> Result<Conv2d> {
    conv2d(cin, cout, 3, Conv2dConfig { padding: 1, ..Default::default() }, vb)
}

pub fn conv1x1(cin: usize, cout: usize, vb: VarBuilder) -> Result<Conv2d> {
    conv2d(cin, cout, 1, Default::default(), vb)
}

/// `ResnetBlock`: GN -> swish -> conv3x3 -> GN -> swish -> conv3x3, plus a 1x1 `nin_shortcut`
/// when the channel count changes. No time embedding.
#[derive(Debug)]
pub struct ResnetBlock {
    norm1: GroupNorm,
    conv1: Conv2d,
    norm2: GroupNorm,
    conv2: Conv2d,
    nin_shortcut: Option<Conv2d>,
}

impl ResnetBlock {
    pub fn load(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm1: norm(cin, vb.pp("norm1"))?,
            conv1: conv3x3(cin, cout, vb.pp("conv1"))?,
            norm2: norm(cout, vb.pp("norm2"))?,
            conv2: conv3x3(cout, cout, vb.pp("conv2"))?,
            nin_shortcut: if cin != cout { Some(conv1x1(cin, cout, vb.pp("nin_shortcut"))?) } else { None },
        })
    }
}

impl Module for ResnetBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.conv1.forward_after_norm(x, &self.norm1, None)?;
        let skip = match &self.nin_shortcut {
            Some(s) => s.forward(x)?,
            None => x.clone(),
        };
        self.conv2.forward_after_norm(&h, &self.norm2, Some(&skip))
    }
}

/// `Downsample`: zero-pad right and bottom by one, then conv3x3 with stride 2, no padding.
#[derive(Debug)]
pub struct Downsample {
    conv: Conv2d,
}

impl Downsample {
    pub fn load(c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { conv: conv2d(c, c, 3, Conv2dConfig { stride: 2, ..Default::default() }, vb.pp("conv"))? })
    }
}

impl Module for Downsample {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward_padded_after(x, 1)
    }
}

/// `Upsample`: nearest x2, then conv3x3.
#[derive(Debug)]
pub struct Upsample {
    conv: Conv2d,
}

impl Upsample {
    pub fn load(c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { conv: conv3x3(c, c, vb.pp("conv"))? })
    }
}

impl Module for Upsample {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward_upsampled(x, 2)
    }
}

/// Single-head attention of token-major q (B, n, c) over k, v (B or 1, m, c), scale c^-0.5.
fn single_head_attention(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    crate::profile::timed(crate::profile::Part::Attention, |_| Some(0), || attend(q, k, v))
}

fn attend(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    let c = q.dim(D::Minus1)?;
    let b = q.dim(0)?;
    let (k, v) =
        if k.dim(0)? != b { (k.broadcast_as((b, k.dim(1)?, c))?, v.broadcast_as((b, v.dim(1)?, c))?) } else { (k.clone(), v.clone()) };
    let scores = (q.matmul(&k.t()?)? * (c as f64).powf(-0.5))?;
    crate::nn::softmax_last_dim(&scores)?.matmul(&v.contiguous()?)
}

/// (B, c, h, w) -> token-major (B, h*w, c), token = y*w + x.
fn tokens(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h * w))?.transpose(1, 2)
}

/// (B, h*w, c) -> (B, c, h, w).
fn untokens(t: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (b, _, c) = t.dims3()?;
    t.transpose(1, 2)?.reshape((b, c, h, w))
}

/// GroupNorm and the 1x1 q/k/v/proj_out convolutions both attention blocks carry.
#[derive(Debug)]
struct Projections {
    norm: GroupNorm,
    q: Conv2d,
    k: Conv2d,
    v: Conv2d,
    proj_out: Conv2d,
}

impl Projections {
    fn load(c: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: norm(c, vb.pp("norm"))?,
            q: conv1x1(c, c, vb.pp("q"))?,
            k: conv1x1(c, c, vb.pp("k"))?,
            v: conv1x1(c, c, vb.pp("v"))?,
            proj_out: conv1x1(c, c, vb.pp("proj_out"))?,
        })
    }
}

/// `AttnBlock`: single-head self-attention over the HW positions with a residual.
#[derive(Debug)]
pub struct AttnBlock {
    p: Projections,
}

impl AttnBlock {
    pub fn load(c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { p: Projections::load(c, &vb)? })
    }
}

impl Module for AttnBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        let p = &self.p;
        let n = p.norm.forward(x)?;
        let q = tokens(&p.q.forward(&n)?)?;
        let k = tokens(&p.k.forward(&n)?)?;
        let v = tokens(&p.v.forward(&n)?)?;
        let out = untokens(&single_head_attention(&q, &k, &v)?, h, w)?;
        x + p.proj_out.forward(&out)?
    }
}

/// `CxAttnBlock`: cross-attention from a feature map to the features of the conditioning
/// frames, with learned positional embeddings added to q and k after their 1x1 projections.
/// The conditioning frames are normalised one by one, stacked along height, and one softmax
/// runs over all of their positions (spec §7.1, verified order).
#[derive(Debug)]
pub struct CrossAttnBlock {
    p: Projections,
    q_pos_emb: Tensor,
    kv_pos_emb: Tensor,
}

impl CrossAttnBlock {
    /// `q_tokens` = h*w of the query map; `kv_tokens` = frames * h2 * w2.
    pub fn load(c: usize, q_tokens: usize, kv_tokens: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            p: Projections::load(c, &vb)?,
            q_pos_emb: vb.get((q_tokens, c), "q_pos_emb")?,
            kv_pos_emb: vb.get((kv_tokens, c), "kv_pos_emb")?,
        })
    }

    /// `x` (B, c, h, w) attends to `frames` (F, c, h2, w2), shared by the whole batch.
    pub fn forward(&self, x: &Tensor, frames: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = x.dims4()?;
        let (f, _, h2, w2) = frames.dims4()?;
        let p = &self.p;
        let n = p.norm.forward(x)?;
        // GN over the frame batch = statistics per frame; then stack along height.
        let kv = p.norm.forward(frames)?.transpose(0, 1)?.reshape((1, c, f * h2, w2))?;
        let q = tokens(&p.q.forward(&n)?)?.broadcast_add(&self.q_pos_emb)?;
        let k = tokens(&p.k.forward(&kv)?)?.broadcast_add(&self.kv_pos_emb)?;
        let v = tokens(&p.v.forward(&kv)?)?;
        let out = untokens(&single_head_attention(&q, &k, &v)?, h, w)?;
        x + p.proj_out.forward(&out)?
    }
}

/// sf_att -> cross_att -> post_sf_att, the conditional branch's attention triple.
#[derive(Debug)]
pub struct CondTriple {
    pub sf_att: AttnBlock,
    pub cross_att: CrossAttnBlock,
    pub post_sf_att: AttnBlock,
}

impl CondTriple {
    /// Loads block `i` of `sf_att_blocks`, `cross_att_blocks` and `post_sf_att_blocks`.
    pub fn load(i: usize, c: usize, q_tokens: usize, kv_tokens: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(Self {
            sf_att: AttnBlock::load(c, vb.pp("sf_att_blocks").pp(i))?,
            cross_att: CrossAttnBlock::load(c, q_tokens, kv_tokens, vb.pp("cross_att_blocks").pp(i))?,
            post_sf_att: AttnBlock::load(c, vb.pp("post_sf_att_blocks").pp(i))?,
        })
    }

    pub fn forward(&self, x: &Tensor, frames: &Tensor) -> Result<Tensor> {
        let x = self.sf_att.forward(x)?;
        let x = self.cross_att.forward(&x, frames)?;
        self.post_sf_att.forward(&x)
    }
}

/// `dy_quant_l_in` / `dy_quant_l_out`: Linear -> SiLU -> (Dropout) -> Linear -> SiLU -> (Dropout)
/// -> Linear, keys `mlp.0`, `mlp.3`, `mlp.6`.
#[derive(Debug)]
pub struct PatchMlp {
    l0: Linear,
    l3: Linear,
    l6: Linear,
}

impl PatchMlp {
    pub fn load(cin: usize, hidden: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("mlp");
        Ok(Self { l0: linear(cin, hidden, vb.pp("0"))?, l3: linear(hidden, hidden, vb.pp("3"))?, l6: linear(hidden, cout, vb.pp("6"))? })
    }
}

impl Module for PatchMlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.l6.forward(&self.l3.forward(&self.l0.forward(x)?.silu()?)?.silu()?)
    }
}
