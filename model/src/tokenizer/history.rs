//! Upstream's frame lists (spec §1.2–1.3, §7.6) over a 10 Hz history h[0..=now] and future:
//! which frames are contextual, which dynamic frames each context pair conditions, and which
//! pair decodes each predicted frame.

use super::magvit::CompressiveMagvit;
use super::resize::images_to_tensor;
use candle_core::{Device, Result, Tensor};
use image::RgbImage;

/// Frames per second of history (10 Hz) and per waypoint step (2 Hz).
pub const FRAMES_PER_STEP: usize = 5;
pub const FRAMES_PER_SECOND: usize = 10;

/// Codes of everything the scheme-E sequence holds, as upstream tokenises it.
#[derive(Debug, Clone)]
pub struct HistoryCodes {
    /// prev-1s dynamic frames h[0..n1], conditioned on (h[0], h[1]).
    pub prev_1s_dynamic: Vec<Vec<u32>>,
    /// The prev-2s context frame in the sequence: h[now-8] (second frame of its pair).
    pub prev_2s_context: Vec<u32>,
    /// prev-2s dynamic frames h[now-9 .. now-9+n2], conditioned on (h[now-9], h[now-8]).
    pub prev_2s_dynamic: Vec<Vec<u32>>,
    /// The current context frame h[now] (second frame of the pair (now-1, now)).
    pub current_context: Vec<u32>,
    /// The current frame's dynamic codes, conditioned on (h[now-1], h[now]).
    pub current_dynamic: Vec<u32>,
}

/// The history's codes and, encoded on the way, the context codes of the current pair
/// (h[now-1], h[now]): what decoding the frames of second 0 starts from.
#[derive(Debug, Clone)]
pub struct TokenizedHistory {
    pub codes: HistoryCodes,
    pub current_pair: [Vec<u32>; 2],
}

/// Frame index pair (t+s-0.1, t+s) that conditions future second `s` (0 = the present).
pub fn context_pair(now: usize, s: usize) -> [usize; 2] {
    let t = now + FRAMES_PER_SECOND * s;
    [t - 1, t]
}

/// The context pair upstream's evaluation decodes the frame predicted for `tenths` after t
/// with: the second of the slot input that predicted it, ceil(τ) - 1 s (scheme E's frame k at
/// t+0.5k: floor((k-1)/2)), i.e. ground truth from the future for τ > 1 s.
pub fn decode_pair_second(tenths: u32) -> usize {
    tenths.div_ceil(10).saturating_sub(1) as usize
}

/// Tokenises the history as upstream's dataset lists do. `context` / `dynamic` are the frames
/// at the two resolutions, indexed by frame; `now` is the current frame (h[19] upstream).
pub fn tokenize_history(
    tok: &CompressiveMagvit,
    context: &[&RgbImage],
    dynamic: &[&RgbImage],
    now: usize,
    n1: usize,
    n2: usize,
    device: &Device,
) -> Result<TokenizedHistory> {
    let cfg = &tok.config;
    if now < 19 || context.len() <= now || dynamic.len() <= now {
        candle_core::bail!(
            "tokenizing the history needs 20 frames up to the current one (now = {now}, {} frames given)",
            context.len().min(dynamic.len())
        );
    }
    let start_2s = now - 9;
    // Context pairs: prev-1s (h0, h1), prev-2s (h10, h11), current (h18, h19).
    let ctx_idx = [0, 1, start_2s, start_2s + 1, now - 1, now];
    let ctx_px = images_to_tensor(&ctx_idx.map(|i| context[i]), cfg.context_hw, device)?;
    let ctx = tok.encode_context(&ctx_px)?;
    let pair_cond = |p: usize| -> Result<Vec<Tensor>> { ctx.cond_features.iter().map(|c| c.narrow(0, 2 * p, 2)).collect() };
    let dyn_codes = |frames: &[usize], pair: usize| -> Result<Vec<Vec<u32>>> {
        let px = images_to_tensor(&frames.iter().map(|&i| dynamic[i]).collect::<Vec<_>>(), cfg.dynamic_hw, device)?;
        Ok(tok.encode_dynamic(&px, &pair_cond(pair)?)?.codes)
    };
    let p1: Vec<usize> = (0..n1).collect();
    let p2: Vec<usize> = (start_2s..start_2s + n2).collect();
    let codes = HistoryCodes {
        prev_1s_dynamic: dyn_codes(&p1, 0)?,
        prev_2s_context: ctx.codes[3].clone(),
        prev_2s_dynamic: dyn_codes(&p2, 1)?,
        current_context: ctx.codes[5].clone(),
        current_dynamic: dyn_codes(&[now], 2)?.remove(0),
    };
    Ok(TokenizedHistory { codes, current_pair: [ctx.codes[4].clone(), ctx.codes[5].clone()] })
}
