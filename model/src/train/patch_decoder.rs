//! `uniworld train --patch-decoder`: trains the placeholder tokenizer's conditional decoder
//! (`tokenizer::placeholder::decoder`) on synthetic scenes. Its encoder, the fixed
//! patch-sign projection, is what the shipped VLA models were trained on, so their codes keep
//! their meaning and only the frames they decode to change.

use super::adamw::{save, AdamW};
use super::card::{card, resume, write_card, Card, DecoderValidation};
use super::config::StepLog;
use super::driver::{self, Schedule};
use super::objectives::patch_decoder_step;
use super::seeded::seeded_var_builder;
use super::spec::TrainSpec;
use crate::error::Result;
use crate::metrics::video::psnr;
use crate::progress::Progress;
use crate::tokenizer::placeholder::decoder::NAME;
use crate::tokenizer::placeholder::{PatchCodes, PatchDecoder, PatchDecoderConfig};
use crate::tokenizer::resize::{images_to_tensor, tensor_to_images};
use crate::vla::Config;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use image::RgbImage;
use rayon::prelude::*;

/// Frames of a scene every half second from t to t+4 s ("slots" 0..=8) at the dynamic size, and
/// their codes.
struct SlotFrames {
    frames: Vec<RgbImage>,
    codes: Vec<Vec<u32>>,
}

/// Slots 0..=8 (t + 0.5 s · slot).
const SLOTS: usize = 9;

/// (context slot, target slot) pairs of one scene: the context at t, t+1, t+2 or t+3 s (the
/// frames causal and upstream-eval decoding condition on), every later slot as the target.
fn slot_pairs() -> Vec<(usize, usize)> {
    [0, 2, 4, 6].into_iter().flat_map(|c| (c + 1..SLOTS).map(move |t| (c, t))).collect()
}

fn slot_frames(seed: u64, codes: &PatchCodes, grid: (usize, usize)) -> SlotFrames {
    let scene = crate::world::generate(seed);
    let now = scene.meta.current_frame;
    let frames: Vec<RgbImage> = (0..SLOTS).map(|j| scene.dynamic_frame(now + 5 * j).rgb).collect();
    let codes = frames.iter().map(|f| codes.encode(f, grid.0, grid.1).codes).collect();
    SlotFrames { frames, codes }
}

fn scenes(cfg: &Config, (a, b): (u64, u64), progress: &dyn Progress) -> Vec<SlotFrames> {
    let pc = PatchCodes::new(cfg.vocab.dynamic_size);
    (a..b)
        .into_par_iter()
        .map(|seed| {
            let s = slot_frames(seed, &pc, cfg.layout.dynamic_grid);
            progress.advance(1);
            s
        })
        .collect()
}

/// The decoder's input and target tensors for `(scene, context slot, target slot)` triples, with
/// the target's codes replaced by the context's when `context_codes` (the "no change" input).
fn batch(dec: &PatchDecoder, set: &[SlotFrames], items: &[(usize, usize, usize)], context_codes: bool) -> Result<(Tensor, Tensor, Tensor)> {
    let hw = dec.config.size;
    let ctx: Vec<&RgbImage> = items.iter().map(|&(s, c, _)| &set[s].frames[c]).collect();
    let tgt: Vec<&RgbImage> = items.iter().map(|&(s, _, t)| &set[s].frames[t]).collect();
    let ctx_codes: Vec<Vec<u32>> = items.iter().map(|&(s, c, _)| set[s].codes[c].clone()).collect();
    let tgt_codes: Vec<Vec<u32>> =
        if context_codes { ctx_codes.clone() } else { items.iter().map(|&(s, _, t)| set[s].codes[t].clone()).collect() };
    let planes = dec.code_planes(&tgt_codes, &ctx_codes, &Device::Cpu)?;
    Ok((images_to_tensor(&ctx, hw, &Device::Cpu)?, planes, images_to_tensor(&tgt, hw, &Device::Cpu)?))
}

fn validate(dec: &PatchDecoder, set: &[SlotFrames]) -> Result<DecoderValidation> {
    let mut v =
        DecoderValidation { horizons_s: Vec::new(), psnr_true_codes: Vec::new(), psnr_context_codes: Vec::new(), psnr_copy: Vec::new() };
    for t in 1..SLOTS {
        let items: Vec<(usize, usize, usize)> = (0..set.len()).map(|s| (s, 0, t)).collect();
        let mean = |xs: Vec<f64>| xs.iter().sum::<f64>() / xs.len().max(1) as f64;
        let decoded = |context_codes: bool| -> Result<f64> {
            let mut all = Vec::new();
            for chunk in items.chunks(16) {
                let (ctx, planes, _) = batch(dec, set, chunk, context_codes)?;
                let out = tensor_to_images(&dec.forward(&ctx, &planes)?.clamp(-1f32, 1f32)?)?;
                all.extend(out.iter().zip(chunk).map(|(img, &(s, _, t))| psnr(img, &set[s].frames[t])));
            }
            Ok(mean(all))
        };
        v.horizons_s.push(0.5 * t as f64);
        v.psnr_true_codes.push(decoded(false)?);
        v.psnr_context_codes.push(decoded(true)?);
        v.psnr_copy.push(mean(set.iter().map(|s| psnr(&s.frames[0], &s.frames[t])).collect()));
    }
    Ok(v)
}

/// Trains the decoder for `spec.config`'s codes and writes it with its card (`decoder_val`:
/// held-out PSNR per horizon; `val_loss`: its mean with the true codes).
pub fn run(spec: &TrainSpec, progress: &dyn Progress) -> Result<Card> {
    let t0 = std::time::Instant::now();
    let cfg = &spec.config;
    progress.begin("data", spec.scene_count(), 0);
    let train_set = scenes(cfg, spec.train_seeds, progress);
    let val_set = scenes(cfg, spec.val_seeds, progress);
    progress.finish();
    let dc = PatchDecoderConfig::for_codes(cfg.vocab.dynamic_size, cfg.layout.dynamic_grid);
    let mut varmap = VarMap::new();
    let dec = PatchDecoder::load(&dc, seeded_var_builder(&varmap, spec.train.seed, DType::F32, &Device::Cpu))?;
    let mut opt = AdamW::new(&varmap, |_| true)?;
    let mut curve: Vec<StepLog> = if spec.resume { resume(spec, &mut varmap, &mut opt)? } else { Vec::new() };
    let items: Vec<(usize, usize, usize)> =
        (0..train_set.len()).flat_map(|s| slot_pairs().into_iter().map(move |(c, t)| (s, c, t))).collect();
    let write = |opt: &AdamW, curve: &[StepLog], val: Option<DecoderValidation>| -> Result<Card> {
        save(&varmap, opt, None, &spec.out)?;
        let card = Card {
            val_loss: val.as_ref().map(|v| v.psnr_true_codes.iter().sum::<f64>() / v.psnr_true_codes.len() as f64),
            decoder_val: val,
            ..card(spec, "patch-decoder".into(), NAME.into(), false, opt, curve, t0)
        };
        write_card(&spec.out, &card)?;
        Ok(card)
    };
    let schedule = Schedule::of(spec, "patch decoder", progress);
    driver::train(
        &schedule,
        &mut opt,
        &items,
        &mut curve,
        |opt, chunk| {
            let (ctx, planes, target) = batch(&dec, &train_set, chunk, false)?;
            Ok(patch_decoder_step(&dec, opt, &ctx, &planes, &target, &spec.train)?)
        },
        |log| format!("mse {:.5} (PSNR {:.2} dB) lr {:.1e}", log.loss, 10.0 * (4.0 / log.loss).log10(), log.lr),
        |opt, curve| write(opt, curve, None).map(|_| ()),
    )?;
    let val = validate(&dec, &val_set)?;
    write(&opt, &curve, Some(val))
}
