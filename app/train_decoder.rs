//! `uniworld train --patch-decoder`: trains the placeholder tokenizer's conditional decoder
//! (`uniworld_model::vla::patch_decoder`) on synthetic scenes. Its encoder, the fixed
//! patch-sign projection, is what the shipped VLA models were trained on, so their codes keep
//! their meaning and only the frames they decode to change.

use crate::train::{Card, TrainSpec};
use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;
use uniworld_model::metrics::video::psnr;
use uniworld_model::tokenizer::resize::{images_to_tensor, tensor_to_images};
use uniworld_model::train::{self, AdamW, StepLog};
use uniworld_model::vla::patch_codes::PatchCodes;
use uniworld_model::vla::patch_decoder::{PatchDecoder, PatchDecoderConfig, NAME};
use uniworld_model::vla::Config;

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
    let scene = uniworld_model::world::generate(seed);
    let now = scene.meta.current_frame;
    let frames: Vec<RgbImage> = (0..SLOTS).map(|j| scene.dynamic_frame(now + 5 * j).rgb).collect();
    let codes = frames.iter().map(|f| codes.encode(f, grid.0, grid.1).codes).collect();
    SlotFrames { frames, codes }
}

fn scenes(cfg: &Config, (a, b): (u64, u64), bar: &indicatif::ProgressBar) -> Vec<SlotFrames> {
    let pc = PatchCodes::new(cfg.vocab.dynamic_size);
    (a..b)
        .into_par_iter()
        .map(|seed| {
            let s = slot_frames(seed, &pc, cfg.layout.dynamic_grid);
            bar.inc(1);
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
    let tgt_codes: Vec<Vec<u32>> = if context_codes { ctx_codes.clone() } else { items.iter().map(|&(s, _, t)| set[s].codes[t].clone()).collect() };
    let planes = dec.code_planes(&tgt_codes, &ctx_codes, &Device::Cpu)?;
    Ok((images_to_tensor(&ctx, hw, &Device::Cpu)?, planes, images_to_tensor(&tgt, hw, &Device::Cpu)?))
}

/// Held-out PSNR (dB) per horizon of frames decoded over the frame at t (causal decoding):
/// with the true codes, with the context's own codes (what the decoder adds by itself), and
/// copying the context frame.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DecoderValidation {
    pub horizons_s: Vec<f64>,
    pub psnr_true_codes: Vec<f64>,
    pub psnr_context_codes: Vec<f64>,
    pub psnr_copy: Vec<f64>,
}

fn validate(dec: &PatchDecoder, set: &[SlotFrames]) -> Result<DecoderValidation> {
    let mut v = DecoderValidation { horizons_s: Vec::new(), psnr_true_codes: Vec::new(), psnr_context_codes: Vec::new(), psnr_copy: Vec::new() };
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

/// Loads a trained decoder for `cfg`'s dynamic codes, refusing a file whose tensors do not fit
/// (every bad key named).
pub fn load(path: &Path, cfg: &Config) -> Result<PatchDecoder> {
    let dc = PatchDecoderConfig::for_codes(cfg.vocab.dynamic_size, cfg.layout.dynamic_grid);
    let tensors = uniworld_model::vla::checkpoint::read_tensors(path)?;
    let expected = uniworld_model::weights::probe(|vb| PatchDecoder::load(&dc, vb))?;
    if let Some(report) = uniworld_model::weights::report(&expected, &tensors, &[]) {
        bail!("{}: not a patch decoder for preset `{}` ({} codes on a {:?} grid):\n{report}", path.display(), cfg.name, cfg.vocab.dynamic_size, cfg.layout.dynamic_grid);
    }
    Ok(PatchDecoder::load(&dc, VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu))?)
}

/// Trains the decoder for `spec.config`'s codes and writes it with its card (`decoder_val`:
/// held-out PSNR per horizon; `val_loss`: its mean with the true codes).
pub fn run(spec: &TrainSpec) -> Result<Card> {
    let t0 = std::time::Instant::now();
    let cfg = &spec.config;
    let bar = crate::train::data_bar((spec.train_seeds.1 - spec.train_seeds.0) + (spec.val_seeds.1 - spec.val_seeds.0));
    let train_set = scenes(cfg, spec.train_seeds, &bar);
    let val_set = scenes(cfg, spec.val_seeds, &bar);
    bar.finish_and_clear();
    let dc = PatchDecoderConfig::for_codes(cfg.vocab.dynamic_size, cfg.layout.dynamic_grid);
    let mut varmap = VarMap::new();
    let dec = PatchDecoder::load(&dc, train::seeded_var_builder(&varmap, spec.train.seed, DType::F32, &Device::Cpu))?;
    let mut opt = AdamW::new(&varmap, |_| true)?;
    let mut curve: Vec<StepLog> = if spec.resume { crate::train::resume(spec, &mut varmap, &mut opt)? } else { Vec::new() };
    let mut order: Vec<(usize, usize, usize)> = (0..train_set.len()).flat_map(|s| slot_pairs().into_iter().map(move |(c, t)| (s, c, t))).collect();
    use rand::{seq::SliceRandom, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(spec.train.seed ^ opt.step as u64);
    let pbar = crate::train::train_bar(spec.train.steps, opt.step);
    let write = |opt: &AdamW, curve: &[StepLog], val: Option<DecoderValidation>| -> Result<Card> {
        train::save(&varmap, opt, None, &spec.out)?;
        let card = Card {
            val_loss: val.as_ref().map(|v| v.psnr_true_codes.iter().sum::<f64>() / v.psnr_true_codes.len() as f64),
            decoder_val: val,
            ..crate::train::card(spec, "patch-decoder".into(), NAME.into(), false, opt, curve, t0)
        };
        crate::train::write_card(&spec.out, &card)?;
        Ok(card)
    };
    while opt.step < spec.train.steps {
        order.shuffle(&mut rng);
        for chunk in order.chunks(spec.train.batch.max(1)) {
            if opt.step >= spec.train.steps {
                break;
            }
            let (ctx, planes, target) = batch(&dec, &train_set, chunk, false)?;
            let log = train::patch_decoder_step(&dec, &mut opt, &ctx, &planes, &target, &spec.train)?;
            pbar.set_message(format!("mse {:.5} (PSNR {:.2} dB) lr {:.1e}", log.loss, 10.0 * (4.0 / log.loss).log10(), log.lr));
            pbar.inc(1);
            if log.step % spec.log_every.max(1) == 0 || log.step == 1 {
                curve.push(log);
                tracing::info!(step = log.step, mse = log.loss, "patch decoder");
            }
            if log.step % 100 == 0 && log.step < spec.train.steps {
                write(&opt, &curve, None)?;
            }
        }
    }
    pbar.finish_and_clear();
    let val = validate(&dec, &val_set)?;
    write(&opt, &curve, Some(val))
}
