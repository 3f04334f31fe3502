//! The MagVIT-v2 tokenizer stage (`train --tokenizer-stage`): its loss carries MagVIT-v2's LFQ
//! terms (commitment and the entropy penalty, which reaches the encoders), a run stopped part
//! way resumes from the checkpoint it wrote, its card records the held-out round trip and how
//! many codes the held-out frames used, and one seed gives one file.

use candle_core::{DType, Device, Tensor};
use std::sync::atomic::{AtomicU64, Ordering};
use uniworld_model::progress::{Progress, Silent};
use uniworld_model::tokenizer::{CompressiveMagvit, MagvitConfig, Parts};
use uniworld_model::train::{seeded_var_builder, tokenizer_loss, TokenizerSample, TrainConfig, TrainSpec};
use uniworld_model::vla::Config;

fn spec(out: &std::path::Path, steps: usize, resume: bool) -> TrainSpec {
    TrainSpec {
        train_seeds: (0, 1),
        val_seeds: (1000, 1001),
        resume,
        log_every: 1,
        ..TrainSpec::new(
            Config::preset("small").unwrap(),
            TrainConfig { steps, lr: 1e-3, warmup: 1, ..Default::default() },
            out.to_path_buf(),
        )
    }
}

/// Asks to stop once `after` training steps have been reported.
struct StopAfter {
    after: u64,
    steps: AtomicU64,
}

impl Progress for StopAfter {
    fn advance(&self, units: u64) {
        self.steps.fetch_add(units, Ordering::SeqCst);
    }
    fn begin(&self, _phase: &str, _total: u64, _done: u64) {
        self.steps.store(0, Ordering::SeqCst);
    }
    fn cancelled(&self) -> bool {
        self.steps.load(Ordering::SeqCst) >= self.after
    }
}

#[test]
fn the_entropy_penalty_is_in_the_loss_and_reaches_the_encoders() {
    // The small preset's architecture at a quarter of its frame size (grids 4x8 and 1x2).
    let cfg = MagvitConfig { context_hw: (64, 128), dynamic_hw: (32, 64), ..MagvitConfig::small() };
    let dev = Device::Cpu;
    let varmap = candle_nn::VarMap::new();
    let tok = CompressiveMagvit::load(&cfg, Parts::Full, seeded_var_builder(&varmap, 3, DType::F32, &dev)).unwrap();
    let ((hc, wc), (hd, wd)) = (cfg.context_hw, cfg.dynamic_hw);
    let sample = TokenizerSample {
        context: Tensor::rand(-1f32, 1.0, (2, 3, hc, wc), &dev).unwrap(),
        dynamic: Tensor::rand(-1f32, 1.0, (2, 3, hd, wd), &dev).unwrap(),
    };
    let scalar = |t: &Tensor| t.to_scalar::<f32>().unwrap() as f64;
    let with = tokenizer_loss(&tok, &sample, &TrainConfig::default()).unwrap();
    let without = tokenizer_loss(&tok, &sample, &TrainConfig { entropy_weight: 0.0, ..Default::default() }).unwrap();
    // total = L1s + 0.25 commitment + 0.1 entropy, and the entropy is a real number of nats.
    let parts = scalar(&with.context_l1) + scalar(&with.dynamic_l1) + 0.25 * scalar(&with.commitment);
    assert!((scalar(&with.total) - parts - 0.1 * scalar(&with.entropy)).abs() < 1e-4, "total = L1 + commitment + entropy");
    assert!((scalar(&without.total) - parts).abs() < 1e-4, "weight 0 leaves the entropy out");
    // Per-position entropy ≥ 0 and codebook entropy ≤ log(512) per branch, two branches.
    let e = scalar(&with.entropy);
    assert!(e.is_finite() && e >= -2.0 * 512f64.ln() - 1e-3 && e != 0.0, "entropy term {e}");
    // The penalty alone moves the encoders' output convolutions (nothing downstream of the
    // sign sees it), so its gradient reaches where the codes are made.
    let grads = (with.entropy * 1.0).unwrap().backward().unwrap();
    let data = varmap.data().lock().unwrap();
    for key in ["context_vq_model.encoder.conv_out.weight", "dynamic_vq_model.encoder.conv_out.weight"] {
        let g = grads.get(&data[key]).unwrap_or_else(|| panic!("no entropy gradient on {key}"));
        let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(norm.is_finite() && norm > 0.0, "{key}: entropy gradient norm {norm}");
    }
    assert!(!data.keys().any(|k| k.contains("decoder") && grads.get(&data[k]).is_some()), "the entropy does not reach a decoder");
}

#[test]
fn the_tokenizer_stage_resumes_where_it_stopped_records_its_codes_and_is_reproducible() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tok.safetensors");
    // Stopped before its third step: the checkpoint of two steps is on disk.
    let stop = StopAfter { after: 2, steps: AtomicU64::new(0) };
    let err = uniworld_model::train::tokenizer::run(&spec(&out, 3, false), "small", &stop).unwrap_err();
    assert!(err.to_string().contains("--resume"), "{err}");
    let card = uniworld_model::train::tokenizer::run(&spec(&out, 3, true), "small", &Silent).unwrap();
    assert_eq!(card.steps_done, 3);
    assert_eq!(card.curve.iter().map(|s| s.step).collect::<Vec<_>>(), vec![1, 2, 3], "the curve continues");
    assert!(card.curve.iter().all(|s| s.loss.is_finite() && s.frame_loss > 0.0 && s.traj_loss > 0.0));
    let config = serde_json::to_value(&card).unwrap()["config"].clone();
    assert_eq!(config["entropy_weight"], 0.1, "the card says the LFQ terms it trained with");
    let val = card.tokenizer_val.as_ref().expect("held-out round trip");
    assert_eq!((val.context_frames, val.dynamic_frames), (8, 8));
    assert!(val.context_psnr.is_finite() && val.dynamic_psnr.is_finite());
    for used in [val.context_codes_used, val.dynamic_codes_used] {
        let used = used.expect("codes used are recorded");
        assert!((1..=512).contains(&used), "{used} codes");
    }
    let again = dir.path().join("again.safetensors");
    let twice = dir.path().join("twice.safetensors");
    for f in [&again, &twice] {
        uniworld_model::train::tokenizer::run(&spec(f, 1, false), "small", &Silent).unwrap();
    }
    assert!(std::fs::read(&again).unwrap() == std::fs::read(&twice).unwrap(), "two runs from one seed differ");
}
