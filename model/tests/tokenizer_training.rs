//! The MagVIT-v2 trains on the project's kernels (issue 28 part 4): the whole tokenizer's
//! gradients through the conv and GroupNorm backward equal those of candle's ops, and AdamW
//! steps on them lower the loss. One test in its own binary: it flips the process-wide kernel
//! switch, which no other test may see.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use uniworld_model::kernels::{switch, Kernels};
use uniworld_model::tokenizer::resize::images_to_tensor;
use uniworld_model::tokenizer::{CompressiveMagvit, MagvitConfig, Parts};
use uniworld_model::train::{seeded_var_builder, tokenizer_loss, tokenizer_step, AdamW, TokenizerSample, TrainConfig};

/// Every trained parameter's gradient of the tokenizer loss on `sample`, by name.
fn gradients(tok: &CompressiveMagvit, varmap: &VarMap, sample: &TokenizerSample) -> Vec<(String, Tensor)> {
    let grads = tokenizer_loss(tok, sample, &reconstruction_only()).unwrap().total.backward().unwrap();
    let data = varmap.data().lock().unwrap();
    let mut out: Vec<(String, Tensor)> =
        data.iter().filter(|(k, _)| !k.contains("quantize.")).filter_map(|(k, v)| grads.get(v).map(|g| (k.clone(), g.clone()))).collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// The conv kernels' test: reconstruction and commitment (the entropy penalty's temperature
/// of 0.01 would magnify last-digit differences of the latents near 0).
fn reconstruction_only() -> TrainConfig {
    TrainConfig { entropy_weight: 0.0, ..TrainConfig::default() }
}

fn norm(t: &Tensor) -> f32 {
    t.sqr().unwrap().sum_all().unwrap().sqrt().unwrap().to_scalar::<f32>().unwrap()
}

#[test]
fn tokenizer_gradients_on_the_kernels_match_candles_and_training_descends() {
    // The small preset's architecture at a quarter of its frame size (grids 4x8 and 1x2).
    let cfg = MagvitConfig { context_hw: (64, 128), dynamic_hw: (32, 64), ..MagvitConfig::small() };
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let tok = CompressiveMagvit::load(&cfg, Parts::Full, seeded_var_builder(&varmap, 3, DType::F32, &dev)).unwrap();
    let scene = uniworld_model::world::generate(5);
    let sample = TokenizerSample {
        context: images_to_tensor(&[&scene.frames[3].rgb, &scene.frames[4].rgb], cfg.context_hw, &dev).unwrap(),
        dynamic: images_to_tensor(&[&scene.frames[5].rgb, &scene.frames[7].rgb], cfg.dynamic_hw, &dev).unwrap(),
    };

    switch::select(Kernels::ALL);
    let on = gradients(&tok, &varmap, &sample);
    switch::select(Kernels { conv: false, ..Kernels::ALL });
    let off = gradients(&tok, &varmap, &sample);
    switch::select(Kernels::ALL);
    assert_eq!(on.len(), off.len());
    assert!(on.len() > 100, "gradients for the conv, norm and linear parameters ({} found)", on.len());
    // Per tensor, within 1e-3 of its own size, or of the whole gradient's for tensors whose
    // true gradient is ~0 (a conv bias followed by a GroupNorm of one channel per group).
    let total = off.iter().map(|(_, g)| norm(g).powi(2)).sum::<f32>().sqrt();
    assert!(total.is_finite() && total > 0.0, "gradient norm {total}");
    let mut significant = 0;
    for ((name, a), (_, b)) in on.iter().zip(&off) {
        let (diff, scale) = (norm(&(a - b).unwrap()), norm(b));
        assert!(diff <= 1e-3 * scale + 1e-5 * total, "{name}: |kernel − candle| = {diff}, |candle| = {scale}, whole {total}");
        significant += (scale > 1e-3 * total) as usize;
    }
    assert!(significant * 2 >= on.len(), "most gradients are not ~0 ({significant} of {})", on.len());

    // A few AdamW steps on the kernels' gradients lower the loss on that sample.
    let mut opt = AdamW::new(&varmap, |n| !n.contains("quantize.")).unwrap();
    let train = TrainConfig { lr: 1e-3, warmup: 0, ..reconstruction_only() };
    let first = tokenizer_step(&tok, &mut opt, &sample, &train).unwrap().loss;
    let mut last = first;
    for _ in 0..5 {
        last = tokenizer_step(&tok, &mut opt, &sample, &train).unwrap().loss;
    }
    assert!(last < 0.9 * first, "loss {first} -> {last} after 6 steps");
}
