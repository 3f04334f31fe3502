//! The tokenizer stage (`uniworld train --tokenizer-stage PRESET`): the dual-branch MagVIT-v2
//! autoencoder with LFQ trained on synthetic frames; the card's `tokenizer_val` holds the
//! held-out round trip through the hard quantiser at both sizes (PSNR, SSIM) and its `val_loss`
//! the dynamic frames' PSNR (dB).

use super::adamw::{save, AdamW};
use super::card::{card, resume, write_card, Card, TokenizerValidation};
use super::driver::{self, Schedule};
use super::objectives::{tokenizer_step, TokenizerSample};
use super::seeded::seeded_var_builder;
use super::spec::TrainSpec;
use crate::error::{Context, Result};
use crate::progress::Progress;
use crate::tokenizer::resize::{images_to_tensor, tensor_to_images};
use crate::tokenizer::{CompressiveMagvit, MagvitConfig, Parts};
use crate::weights::{random_tensors, Expected};
use candle_core::{DType, Device};
use candle_nn::VarMap;

/// Tokenizer-stage samples of synthetic scenes: for several times i in each scene, the pair
/// (i-1, i) at the context size and frames i+1, i+3 at the dynamic size.
fn tokenizer_samples(cfg: &MagvitConfig, (a, b): (u64, u64), progress: &dyn Progress) -> Result<Vec<TokenizerSample>> {
    let mut out = Vec::new();
    for seed in a..b {
        let scene = crate::world::generate(seed);
        for i in [1usize, 15, 30, 45] {
            let ctx: Vec<&image::RgbImage> = vec![&scene.frames[i - 1].rgb, &scene.frames[i].rgb];
            let dy: Vec<image::RgbImage> = [i + 1, i + 3].iter().map(|&j| scene.dynamic_frame(j).rgb).collect();
            out.push(TokenizerSample {
                context: images_to_tensor(&ctx, cfg.context_hw, &Device::Cpu)?,
                dynamic: images_to_tensor(&dy.iter().collect::<Vec<_>>(), cfg.dynamic_hw, &Device::Cpu)?,
            });
        }
        progress.advance(1);
    }
    Ok(out)
}

/// Held-out round trip through the real (hard) quantiser: mean PSNR and SSIM of the context
/// frames and of the dynamic frames (decoded conditioned on the decoded context pair).
pub fn validate(tok: &CompressiveMagvit, samples: &[TokenizerSample]) -> Result<TokenizerValidation> {
    let (mut context, mut dynamic) = (Vec::new(), Vec::new());
    let (mut context_codes, mut dynamic_codes) = (std::collections::HashSet::new(), std::collections::HashSet::new());
    for s in samples {
        let ctx = tok.encode_context(&s.context)?;
        let dy = tok.encode_dynamic(&s.dynamic, &ctx.cond_features)?;
        context_codes.extend(ctx.codes.iter().flatten().copied());
        dynamic_codes.extend(dy.codes.iter().flatten().copied());
        let dec = tok.decode_context(&ctx.codes)?;
        let rec = tok.decode_dynamic(&dy.codes, &dec.cond_features)?;
        let scores = |a: &candle_core::Tensor, b: &candle_core::Tensor| -> Result<Vec<(f64, f64)>> {
            let (a, b) = (tensor_to_images(a)?, tensor_to_images(b)?);
            Ok(a.iter().zip(&b).map(|(x, y)| (crate::metrics::video::psnr(x, y), crate::metrics::video::ssim(x, y))).collect())
        };
        context.extend(scores(&dec.image, &s.context)?);
        dynamic.extend(scores(&rec, &s.dynamic)?);
    }
    let mean =
        |v: &[(f64, f64)], f: fn(&(f64, f64)) -> f64| if v.is_empty() { f64::NAN } else { v.iter().map(f).sum::<f64>() / v.len() as f64 };
    Ok(TokenizerValidation {
        context_frames: context.len(),
        context_psnr: mean(&context, |p| p.0),
        context_ssim: mean(&context, |p| p.1),
        dynamic_frames: dynamic.len(),
        dynamic_psnr: mean(&dynamic, |p| p.0),
        dynamic_ssim: mean(&dynamic, |p| p.1),
        context_codes_used: Some(context_codes.len()),
        dynamic_codes_used: Some(dynamic_codes.len()),
    })
}

/// Trains the MagVIT-v2 tokenizer of `preset` (stage 0) and writes it with its card.
pub fn run(spec: &TrainSpec, preset: &str, progress: &dyn Progress) -> Result<Card> {
    let t0 = std::time::Instant::now();
    let tc = MagvitConfig::preset(preset)
        .with_context(|| format!("unknown tokenizer preset `{preset}` (known: {:?})", MagvitConfig::PRESETS))?;
    progress.begin("data", spec.scene_count(), 0);
    let train_set = tokenizer_samples(&tc, spec.train_seeds, progress)?;
    let val_set = tokenizer_samples(&tc, spec.val_seeds, progress)?;
    progress.finish();
    let mut varmap = VarMap::new();
    let tok = CompressiveMagvit::load(&tc, Parts::Full, seeded_var_builder(&varmap, spec.train.seed, DType::F32, &Device::Cpu))?;
    // The LFQ buffers are constants, not parameters.
    let mut opt = AdamW::new(&varmap, |n| !n.contains("quantize."))?;
    let mut curve = Vec::new();
    if spec.resume {
        curve = resume(spec, &mut varmap, &mut opt)?;
    } else {
        // Fixed LFQ buffers: the codebook (±1 bits) and the powers of two.
        let data = varmap.data().lock().expect("varmap lock");
        for (k, v) in data.iter().filter(|(k, _)| k.contains("quantize.")) {
            let fixed = random_tensors(&[Expected { key: k.clone(), shape: v.dims().to_vec(), dtype: v.dtype() }], 0)?;
            v.set(&fixed[k].to_dtype(v.dtype())?)?;
        }
    }
    let stage_card = |opt: &AdamW, curve: &[_]| {
        card(spec, format!("tokenizer {preset}"), format!("MagVIT-v2 `{preset}` (this checkpoint)"), false, opt, curve, t0)
    };
    // One sample a step (a context pair and two dynamic frames); a resumable checkpoint every
    // `driver::CHECKPOINT_EVERY` steps, as the other stages write.
    let schedule = Schedule { batch: 1, ..Schedule::of(spec, "tokenizer", progress) };
    let indices: Vec<usize> = (0..train_set.len()).collect();
    driver::train(
        &schedule,
        &mut opt,
        &indices,
        &mut curve,
        |opt, i| Ok(tokenizer_step(&tok, opt, &train_set[i[0]], &spec.train)?),
        |log| format!("loss {:.4} (context L1 {:.4}, dynamic L1 {:.4}; LFQ terms the rest)", log.loss, log.frame_loss, log.traj_loss),
        |opt, curve| {
            save(&varmap, opt, None, &spec.out)?;
            write_card(&spec.out, &stage_card(opt, curve))
        },
    )?;
    let val = validate(&tok, &val_set)?;
    save(&varmap, &opt, None, &spec.out)?;
    let val = (val.dynamic_frames > 0).then_some(val);
    let card = Card { val_loss: val.as_ref().map(|v| v.dynamic_psnr), tokenizer_val: val, ..stage_card(&opt, &curve) };
    write_card(&spec.out, &card)?;
    Ok(card)
}
