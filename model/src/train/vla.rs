//! The VLA stage (`uniworld train`): teacher-forced examples built from synthetic scenes
//! (history and future frames tokenised by the run's tokenizer, laid out in the run's scheme),
//! trained from scratch, from an earlier stage (`--init`) or resumed, with depth fusion and the
//! paper's stage-1 freeze as options.

use super::adamw::{save, AdamW};
use super::card::{card, resume, write_card, Card};
use super::config::{Example, StepLog};
use super::driver::{self, Schedule};
use super::init::{init_from_checkpoint, refit_head, set_mean_waypoint_bias};
use super::objectives::Trainer;
use super::seeded::seeded_var_builder;
use super::spec::{TrainSpec, DEPTH_TOKENIZER};
use crate::bail;
use crate::depth::DepthMode;
use crate::error::{Context, Result};
use crate::pipeline::codec::{DecodeContext, FrameCodec};
use crate::pipeline::prepare::{build_sequence, prepare};
use crate::progress::Progress;
use crate::vla::sequence::{SegmentKind, Sequence};
use crate::vla::{Config, UniWorldVla};
use crate::world::scene::Scene;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

/// A teacher-forced example of `scene`, the sequence it was laid out in, and (with depth) the
/// context depth maps.
pub fn build_example(scene: &Scene, cfg: &Config, codec: &mut FrameCodec, depth: bool) -> Result<(Example, Sequence, Option<Tensor>)> {
    let mode = if depth { DepthMode::Paper } else { DepthMode::Off };
    let prep = prepare(scene, cfg, codec, mode)?;
    let rgb: Vec<image::RgbImage> = prep.dynamic_frames.iter().map(|f| f.rgb.clone()).collect();
    // Slot k holds the frame at its step's input time (slot 0 = t) and is labelled with the
    // step's frame; both are tokenised with the context pair of the input's second (spec §3.1,
    // scheme E: pair floor(k/2)).
    let plan = cfg.plan();
    let second = |input: u32| (input / 10) as usize;
    let future = codec.future_codes(scene, &rgb, cfg, &plan.iter().map(|p| (p.frame, second(p.input))).collect::<Vec<_>>())?;
    let mut slots = vec![prep.history.current_dynamic.clone()];
    slots.extend(crate::pipeline::prepare::ground_truth_slot_codes(scene, cfg, codec, &prep)?);
    let seq = build_sequence(cfg, &prep.history, &slots)?;
    let target = build_sequence(cfg, &prep.history, &future).context("the target sequence")?;
    let frame_slot_rows: Vec<bool> = {
        let mut v = vec![false; seq.len()];
        for s in seq.segments.iter().filter(|s| s.kind == SegmentKind::FrameSlot) {
            v[s.start..s.end()].iter_mut().for_each(|x| *x = true);
        }
        v
    };
    let labels = target.ids.iter().zip(&frame_slot_rows).map(|(&id, &slot)| if slot { id as i64 } else { -100 }).collect();
    // The ground-truth pose at each action query's time (scheme E: the 8 NAVSIM waypoints).
    let waypoints = cfg
        .scheme
        .query_tenths(cfg.layout.actions)
        .into_iter()
        .map(|t| {
            let w = scene
                .meta
                .future_trajectory
                .get(t as usize - 1)
                .with_context(|| format!("scene `{}`: no ground-truth pose at t+{:.1} s", scene.meta.name, t as f64 / 10.0))?;
            Ok([w.x as f32, w.y as f32, w.heading as f32])
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((Example { ids: seq.ids.clone(), labels, ego: prep.ego_feature, waypoints }, seq, prep.context_depth))
}

fn examples(
    spec: &TrainSpec,
    codec: &mut FrameCodec,
    (a, b): (u64, u64),
    progress: &dyn Progress,
) -> Result<(Vec<Example>, Vec<Option<Tensor>>, Sequence)> {
    let mut out = Vec::new();
    let mut depth = Vec::new();
    let mut seq = None;
    for seed in a..b {
        let scene = crate::world::generate(seed);
        let (e, s, d) = build_example(&scene, &spec.config, codec, spec.depth)?;
        if seq.as_ref().is_some_and(|q: &Sequence| q.segments != s.segments) {
            bail!("scene seed {seed} lays out differently from the others");
        }
        seq.get_or_insert(s);
        out.push(e);
        depth.push(d);
        progress.advance(1);
    }
    Ok((out, depth, seq.context("no training scenes")?))
}

/// Trains and writes `spec.out`, its optimizer state and its card.
pub fn run(spec: &TrainSpec, progress: &dyn Progress) -> Result<Card> {
    let t0 = std::time::Instant::now();
    let dev = Device::Cpu;
    let mut codec = FrameCodec::load(&spec.tokenizer, &spec.config, spec.train.seed, DecodeContext::Causal)?;
    let n_scenes = spec.scene_count();
    progress.begin("data", n_scenes, 0);
    let (train_set, train_depth, seq) = examples(spec, &mut codec, spec.train_seeds, progress)?;
    let (val_set, val_depth, _) = examples(spec, &mut codec, spec.val_seeds, progress)?;
    progress.finish();
    let mut varmap = VarMap::new();
    let mut cfg = spec.config.clone();
    if !spec.depth {
        cfg.depth = None;
    }
    let vb = seeded_var_builder(&varmap, spec.train.seed, DType::F32, &dev);
    let mut model = UniWorldVla::load(&cfg, vb.clone())?;
    if spec.depth && model.depth_encoder.is_none() {
        // The varmap backend has no tensors to probe: build the depth encoder explicitly.
        let d = cfg.depth.clone().context("this preset has no depth config")?;
        model.depth_encoder = Some(crate::depth::DepthEncoder::load(&d, vb.pp("depth_encoder"))?);
    }
    if let Some(init) = &spec.init {
        init_from_checkpoint(&varmap, &model, &cfg, &spec.config.name, init)?;
    }
    if spec.train.init_head_bias && spec.init.is_none() {
        set_mean_waypoint_bias(&varmap, &model, &train_set)?;
    }
    if spec.freeze_backbone && !spec.depth {
        bail!("--freeze-backbone trains only the depth encoder: it needs --depth");
    }
    let mut opt = AdamW::new(&varmap, |name| {
        (!spec.freeze_backbone || name.starts_with("depth_encoder.")) && (spec.train_depth_tokenizer || !name.starts_with(DEPTH_TOKENIZER))
    })?;
    let mut curve: Vec<StepLog> = Vec::new();
    if spec.resume {
        curve = resume(spec, &mut varmap, &mut opt)?;
    }
    // A frozen depth MagVIT gives the same CDE feature at every step: compute it once.
    let cde_once = |maps: &[Option<Tensor>]| -> Result<Vec<Option<Tensor>>> {
        if spec.train_depth_tokenizer {
            return Ok(maps.to_vec());
        }
        maps.iter().map(|m| m.as_ref().map(|m| Ok(model.context_depth_cde(m)?.detach())).transpose()).collect()
    };
    let (train_depth, val_depth) = if spec.depth { (cde_once(&train_depth)?, cde_once(&val_depth)?) } else { (train_depth, val_depth) };
    let depth_maps = |maps: &[Option<Tensor>], idx: &[usize]| -> candle_core::Result<Tensor> {
        let t: Vec<Tensor> = idx
            .iter()
            .map(|&i| {
                let m = maps[i].as_ref().ok_or_else(|| candle_core::Error::Msg("no depth maps (built without --depth)".into()))?;
                if spec.train_depth_tokenizer {
                    model.context_depth_tokens(m)
                } else {
                    model.context_depth_tokens_from_cde(m)
                }
            })
            .collect::<candle_core::Result<_>>()?;
        Tensor::cat(&t, 0)
    };
    let mut trainer = Trainer::new(&model, seq, &dev)?;
    if spec.depth {
        trainer.context_depth = Some(Box::new(|idx: &[usize]| depth_maps(&train_depth, idx)));
    }
    let schedule = Schedule::of(spec, "train", progress);
    let indices: Vec<usize> = (0..train_set.len()).collect();
    driver::train(
        &schedule,
        &mut opt,
        &indices,
        &mut curve,
        |opt, chunk| {
            let batch: Vec<&Example> = chunk.iter().map(|&i| &train_set[i]).collect();
            Ok(trainer.step(opt, &batch, chunk, &spec.train)?)
        },
        |log| format!("loss {:.3} (frame {:.3}, traj {:.3}) lr {:.1e}", log.loss, log.frame_loss, log.traj_loss, log.lr),
        |opt, curve| {
            save(&varmap, opt, Some(&model.config), &spec.out)?;
            write_card(&spec.out, &partial_card(spec, &codec, opt, curve, t0))
        },
    )?;
    let head_refit = if spec.refit_head { Some(refit_head(&varmap, &model, &trainer, &train_set)?) } else { None };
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
        val += val_trainer.loss(&[e], &[i], &spec.train, None)?.0.to_scalar::<f32>()? as f64;
    }
    let val_loss = (!val_set.is_empty()).then(|| val / val_set.len() as f64);
    save(&varmap, &opt, Some(&model.config), &spec.out)?;
    let card = Card { val_loss, head_refit, ..partial_card(spec, &codec, &opt, &curve, t0) };
    write_card(&spec.out, &card)?;
    Ok(card)
}

fn partial_card(spec: &TrainSpec, codec: &FrameCodec, opt: &AdamW, curve: &[StepLog], t0: std::time::Instant) -> Card {
    card(spec, spec.config.name.clone(), codec.describe().0, spec.depth, opt, curve, t0)
}
