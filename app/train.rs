//! `uniworld train`: builds teacher-forced examples from synthetic scenes (history and future
//! frames tokenised by the session's tokenizer) and trains a preset from scratch or resumes.

use crate::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use crate::pipeline::{self, placeholder_prompts};
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use uniworld_model::depth::DepthMode;
use uniworld_model::train::{self, AdamW, Example, StepLog, TrainConfig, Trainer};
use uniworld_model::vla::sequence::{Sequence, SequenceBuilder, SequenceInputs};
use uniworld_model::vla::{Config, UniWorldVla};
use uniworld_model::world::scene::Scene;

/// A teacher-forced example of `scene`, the sequence it was laid out in, and (with depth) the
/// context depth maps.
pub fn build_example(scene: &Scene, cfg: &Config, codec: &mut FrameCodec, depth: bool) -> Result<(Example, Sequence, Option<Tensor>)> {
    let l = &cfg.layout;
    let mode = if depth { DepthMode::Paper } else { DepthMode::Off };
    let prep = pipeline::prepare(scene, cfg, codec, mode)?;
    let rgb: Vec<image::RgbImage> = prep.dynamic_frames.iter().map(|f| f.rgb.clone()).collect();
    // Slot k holds frame t+0.5k (slot 0 = t) and is labelled with frame t+0.5(k+1); both are
    // tokenised with context pair floor(k/2) (spec §3.1).
    let n = l.actions;
    let future = codec.future_codes(scene, &rgb, cfg, &(0..n).map(|k| (k + 1, k / 2)).collect::<Vec<_>>())?;
    let mut slots = vec![prep.history.current_dynamic.clone()];
    slots.extend(codec.future_codes(scene, &rgb, cfg, &(1..n).map(|k| (k, k / 2)).collect::<Vec<_>>())?);
    let (sys, usr) = placeholder_prompts(cfg);
    let h = &prep.history;
    let seq = SequenceBuilder::new(cfg.tokens(), l)
        .scheme_e(&SequenceInputs { system_prompt: &sys, user_prompt: &usr, prev_1s_dynamic: &h.prev_1s_dynamic, prev_2s_context: &h.prev_2s_context, prev_2s_dynamic: &h.prev_2s_dynamic, current_context: &h.current_context, frame_slots: &slots })
        .map_err(|e| anyhow::anyhow!("building the sequence: {e}"))?;
    let target = SequenceBuilder::new(cfg.tokens(), l)
        .scheme_e(&SequenceInputs { system_prompt: &sys, user_prompt: &usr, prev_1s_dynamic: &h.prev_1s_dynamic, prev_2s_context: &h.prev_2s_context, prev_2s_dynamic: &h.prev_2s_dynamic, current_context: &h.current_context, frame_slots: &future })
        .map_err(|e| anyhow::anyhow!("building the target sequence: {e}"))?;
    let frame_slot_rows: Vec<bool> = {
        let mut v = vec![false; seq.len()];
        for s in seq.segments.iter().filter(|s| s.kind == uniworld_model::vla::sequence::SegmentKind::FrameSlot) {
            v[s.start..s.end()].iter_mut().for_each(|x| *x = true);
        }
        v
    };
    let labels = target.ids.iter().zip(&frame_slot_rows).map(|(&id, &slot)| if slot { id as i64 } else { -100 }).collect();
    let waypoints = std::array::from_fn(|k| {
        let w = scene.meta.waypoints[k];
        [w.x as f32, w.y as f32, w.heading as f32]
    });
    Ok((Example { ids: seq.ids.clone(), labels, ego: prep.ego_feature, waypoints }, seq, prep.context_depth))
}

/// What a checkpoint's card says (written next to it as JSON).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Card {
    pub preset: String,
    pub tokenizer: String,
    pub depth: bool,
    pub train_seeds: String,
    pub val_seeds: String,
    pub config: TrainConfig,
    pub steps_done: usize,
    pub parameters_trained: usize,
    pub first_loss: Option<StepLog>,
    pub final_loss: Option<StepLog>,
    pub val_loss: Option<f64>,
    pub seconds: f64,
    pub curve: Vec<StepLog>,
}

pub struct TrainSpec {
    pub config: Config,
    pub train: TrainConfig,
    pub train_seeds: (u64, u64),
    pub val_seeds: (u64, u64),
    pub tokenizer: TokenizerChoice,
    pub depth: bool,
    pub out: PathBuf,
    pub resume: bool,
    pub log_every: usize,
}

fn seeds_str((a, b): (u64, u64)) -> String {
    format!("{a}..{b}")
}

fn examples(spec: &TrainSpec, codec: &mut FrameCodec, (a, b): (u64, u64), bar: &indicatif::ProgressBar) -> Result<(Vec<Example>, Vec<Option<Tensor>>, Sequence)> {
    let mut out = Vec::new();
    let mut depth = Vec::new();
    let mut seq = None;
    for seed in a..b {
        let scene = uniworld_model::world::generate(seed);
        let (e, s, d) = build_example(&scene, &spec.config, codec, spec.depth)?;
        if seq.as_ref().is_some_and(|q: &Sequence| q.segments != s.segments) {
            bail!("scene seed {seed} lays out differently from the others");
        }
        seq.get_or_insert(s);
        out.push(e);
        depth.push(d);
        bar.inc(1);
    }
    Ok((out, depth, seq.context("no training scenes")?))
}

/// Trains and writes `spec.out`, its optimizer state and its card.
pub fn run(spec: &TrainSpec) -> Result<Card> {
    let t0 = std::time::Instant::now();
    let dev = Device::Cpu;
    let mut codec = FrameCodec::load(&spec.tokenizer, &spec.config, spec.train.seed, DecodeContext::Causal)?;
    let n_scenes = (spec.train_seeds.1 - spec.train_seeds.0) + (spec.val_seeds.1 - spec.val_seeds.0);
    let bar = indicatif::ProgressBar::new(n_scenes);
    bar.set_style(indicatif::ProgressStyle::with_template("data [{bar:30}] {pos}/{len} scenes {elapsed_precise}").expect("valid template").progress_chars("=> "));
    let (train_set, train_depth, seq) = examples(spec, &mut codec, spec.train_seeds, &bar)?;
    let (val_set, val_depth, _) = examples(spec, &mut codec, spec.val_seeds, &bar)?;
    bar.finish_and_clear();
    let mut varmap = VarMap::new();
    let mut cfg = spec.config.clone();
    if !spec.depth {
        cfg.depth = None;
    }
    let mut model = UniWorldVla::load(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    if spec.depth && model.depth_encoder.is_none() {
        // The varmap backend has no tensors to probe: build the depth encoder explicitly.
        let d = cfg.depth.clone().context("this preset has no depth config")?;
        model.depth_encoder = Some(uniworld_model::depth::DepthEncoder::load(&d, VarBuilder::from_varmap(&varmap, DType::F32, &dev).pp("depth_encoder"))?);
    }
    let mut opt = AdamW::new(&varmap, |_| true)?;
    let mut curve: Vec<StepLog> = Vec::new();
    if spec.resume {
        varmap.load(&spec.out).with_context(|| format!("{}: cannot resume", spec.out.display()))?;
        let card: Card = serde_json::from_str(&std::fs::read_to_string(card_path(&spec.out))?).context("reading the card to resume")?;
        let state = candle_core::safetensors::load(train::optim_path(&spec.out), &dev)?;
        opt.load_state(&state, card.steps_done)?;
        curve = card.curve;
    }
    let depth_maps = |maps: &[Option<Tensor>], idx: &[usize]| -> candle_core::Result<Tensor> {
        let t: Vec<Tensor> = idx.iter().map(|&i| model.context_depth_tokens(maps[i].as_ref().ok_or_else(|| candle_core::Error::Msg("no depth maps (built without --depth)".into()))?)).collect::<candle_core::Result<_>>()?;
        Tensor::cat(&t, 0)
    };
    let mut trainer = Trainer::new(&model, seq, &dev)?;
    if spec.depth {
        trainer.context_depth = Some(Box::new(|idx: &[usize]| depth_maps(&train_depth, idx)));
    }
    use rand::{seq::SliceRandom, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(spec.train.seed ^ opt.step as u64);
    let pbar = indicatif::ProgressBar::new(spec.train.steps as u64);
    pbar.set_style(indicatif::ProgressStyle::with_template("train [{bar:30}] {pos}/{len} {msg} {elapsed_precise} (eta {eta})").expect("valid template").progress_chars("=> "));
    pbar.set_position(opt.step as u64);
    let mut order: Vec<usize> = (0..train_set.len()).collect();
    while opt.step < spec.train.steps {
        order.shuffle(&mut rng);
        for chunk in order.chunks(spec.train.batch.max(1)) {
            if opt.step >= spec.train.steps {
                break;
            }
            let batch: Vec<&Example> = chunk.iter().map(|&i| &train_set[i]).collect();
            let log = trainer.step(&mut opt, &batch, chunk, &spec.train)?;
            pbar.set_message(format!("loss {:.3} (frame {:.3}, traj {:.3}) lr {:.1e}", log.loss, log.frame_loss, log.traj_loss, log.lr));
            pbar.inc(1);
            if log.step % spec.log_every.max(1) == 0 || log.step == 1 {
                curve.push(log);
                tracing::info!(step = log.step, loss = log.loss, frame = log.frame_loss, traj = log.traj_loss, "train");
            }
        }
    }
    pbar.finish_and_clear();
    // Validation loss (no gradient) on held-out scenes.
    let val_trainer = {
        let mut v = Trainer::new(&model, trainer.sequence.clone(), &dev)?;
        if spec.depth {
            v.context_depth = Some(Box::new(|idx: &[usize]| depth_maps(&val_depth, idx)));
        }
        v
    };
    let mut val = 0.0;
    for (i, e) in val_set.iter().enumerate() {
        val += val_trainer.loss(&[e], &[i], &spec.train)?.0.to_scalar::<f32>()? as f64;
    }
    let val_loss = (!val_set.is_empty()).then(|| val / val_set.len() as f64);
    train::save(&varmap, &opt, &spec.out)?;
    let (tokenizer, _) = codec.describe();
    let card = Card {
        preset: spec.config.name.clone(),
        tokenizer,
        depth: spec.depth,
        train_seeds: seeds_str(spec.train_seeds),
        val_seeds: seeds_str(spec.val_seeds),
        config: spec.train.clone(),
        steps_done: opt.step,
        parameters_trained: opt.parameters(),
        first_loss: curve.first().copied(),
        final_loss: curve.last().copied(),
        val_loss,
        seconds: t0.elapsed().as_secs_f64(),
        curve,
    };
    std::fs::write(card_path(&spec.out), serde_json::to_string_pretty(&card)?).with_context(|| format!("writing the card of {}", spec.out.display()))?;
    Ok(card)
}

pub fn card_path(ckpt: &Path) -> PathBuf {
    ckpt.with_extension("card.json")
}
