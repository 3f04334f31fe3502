//! `uniworld train`: builds teacher-forced examples from synthetic scenes (history and future
//! frames tokenised by the session's tokenizer) and trains a preset from scratch or resumes.

use crate::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use crate::pipeline::{self, placeholder_prompts};
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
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
    // Slot k holds the frame at its step's input time (slot 0 = t) and is labelled with the
    // step's frame; both are tokenised with the context pair of the input's second (spec §3.1,
    // scheme E: pair floor(k/2)).
    let plan = cfg.plan();
    let second = |input: u32| (input / 10) as usize;
    let future = codec.future_codes(scene, &rgb, cfg, &plan.iter().map(|p| (p.frame, second(p.input))).collect::<Vec<_>>())?;
    let mut slots = vec![prep.history.current_dynamic.clone()];
    slots.extend(codec.future_codes(scene, &rgb, cfg, &plan[1..].iter().map(|p| (p.input, second(p.input))).collect::<Vec<_>>())?);
    let (sys, usr) = placeholder_prompts(cfg);
    let h = &prep.history;
    let seq = SequenceBuilder::new(cfg.tokens(), l)
        .build(cfg.scheme, &SequenceInputs { system_prompt: &sys, user_prompt: &usr, prev_1s_dynamic: &h.prev_1s_dynamic, prev_2s_context: &h.prev_2s_context, prev_2s_dynamic: &h.prev_2s_dynamic, current_context: &h.current_context, frame_slots: &slots })
        .map_err(|e| anyhow::anyhow!("building the sequence: {e}"))?;
    let target = SequenceBuilder::new(cfg.tokens(), l)
        .build(cfg.scheme, &SequenceInputs { system_prompt: &sys, user_prompt: &usr, prev_1s_dynamic: &h.prev_1s_dynamic, prev_2s_context: &h.prev_2s_context, prev_2s_dynamic: &h.prev_2s_dynamic, current_context: &h.current_context, frame_slots: &future })
        .map_err(|e| anyhow::anyhow!("building the target sequence: {e}"))?;
    let frame_slot_rows: Vec<bool> = {
        let mut v = vec![false; seq.len()];
        for s in seq.segments.iter().filter(|s| s.kind == uniworld_model::vla::sequence::SegmentKind::FrameSlot) {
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
            let w = scene.meta.future_trajectory.get(t as usize - 1).with_context(|| format!("scene `{}`: no ground-truth pose at t+{:.1} s", scene.meta.name, t as f64 / 10.0))?;
            Ok([w.x as f32, w.y as f32, w.heading as f32])
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((Example { ids: seq.ids.clone(), labels, ego: prep.ego_feature, waypoints }, seq, prep.context_depth))
}

/// What a checkpoint's card says (written next to it as JSON).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Card {
    pub preset: String,
    /// The generation scheme the sequences were laid out in (cards before schemes: E).
    #[serde(default)]
    pub scheme: uniworld_model::vla::sequence::Scheme,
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
    /// What did not train: parameter-name prefixes (or "all but …").
    #[serde(default)]
    pub frozen: Vec<String>,
    /// The checkpoint the run started from (`--init`).
    #[serde(default)]
    pub init: Option<String>,
    /// That checkpoint's own card, when it had one (so one card tells every stage).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_card: Option<Box<Card>>,
    /// The closed-form refit of the output layer (`--refit-head`), when it ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head_refit: Option<HeadRefit>,
    /// A patch decoder's held-out PSNR per horizon (`train --patch-decoder`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decoder_val: Option<crate::train_decoder::DecoderValidation>,
    pub curve: Vec<StepLog>,
}

/// What `--refit-head` did: ridge regression of `pred_trajectory` on the teacher-forced head
/// features of the training scenes (row of waypoint k weighted 1/(k+1)^2); teacher-forced
/// training-set waypoint L1 (unweighted) before and after.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HeadRefit {
    pub scenes: usize,
    pub rows: usize,
    pub ridge: f64,
    pub l1_before: f64,
    pub l1_after: f64,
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
    /// Stage 1 of the paper: train only `depth_encoder.*` (the backbone and heads frozen).
    pub freeze_backbone: bool,
    /// Start from the tensors of this checkpoint that exist in it (e.g. a trained no-depth
    /// model under a depth model); the others keep their fresh initialisation.
    pub init: Option<PathBuf>,
    /// Also train the depth MagVIT (CDE/DDE). Off: it stays frozen, as in upstream's released
    /// stage (everything but `depth_encoder.magvit_dual_encoder`) and the paper's stage 2.
    pub train_depth_tokenizer: bool,
    /// After the steps, refit the action head's output layer in closed form (`refit_head`).
    pub refit_head: bool,
}

impl TrainSpec {
    /// A spec for `config` writing `out`, everything else at the CLI's defaults (seeds 0..100,
    /// validation 1000..1010, the placeholder tokenizer, no depth, a fresh start).
    pub fn new(config: Config, train: TrainConfig, out: PathBuf) -> Self {
        Self { config, train, train_seeds: (0, 100), val_seeds: (1000, 1010), tokenizer: TokenizerChoice::Placeholder, depth: false, out, resume: false, log_every: 10, freeze_backbone: false, init: None, train_depth_tokenizer: false, refit_head: false }
    }
}

/// The depth MagVIT's parameters (frozen unless `train_depth_tokenizer`).
pub const DEPTH_TOKENIZER: &str = "depth_encoder.magvit_dual_encoder.";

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
    let bar = data_bar(n_scenes);
    let (train_set, train_depth, seq) = examples(spec, &mut codec, spec.train_seeds, &bar)?;
    let (val_set, val_depth, _) = examples(spec, &mut codec, spec.val_seeds, &bar)?;
    bar.finish_and_clear();
    let mut varmap = VarMap::new();
    let mut cfg = spec.config.clone();
    if !spec.depth {
        cfg.depth = None;
    }
    let vb = train::seeded_var_builder(&varmap, spec.train.seed, DType::F32, &dev);
    let mut model = UniWorldVla::load(&cfg, vb.clone())?;
    if spec.depth && model.depth_encoder.is_none() {
        // The varmap backend has no tensors to probe: build the depth encoder explicitly.
        let d = cfg.depth.clone().context("this preset has no depth config")?;
        model.depth_encoder = Some(uniworld_model::depth::DepthEncoder::load(&d, vb.pp("depth_encoder"))?);
    }
    if let Some(init) = &spec.init {
        let tensors = uniworld_model::vla::checkpoint::read_tensors(init)?;
        let data = varmap.data().lock().expect("varmap lock");
        let mut loaded = 0;
        let init_scheme = uniworld_model::vla::checkpoint::recorded_scheme(init)?.unwrap_or_default();
        for (name, var) in data.iter() {
            if let Some(t) = tensors.get(name) {
                if name == "action_queries.weight" && init_scheme != cfg.scheme && t.dims()[1..] == var.dims()[1..] {
                    // Another scheme's queries: each of ours starts from the one that predicted
                    // the nearest waypoint time there.
                    let theirs = init_scheme.query_tenths(cfg.layout.actions);
                    let mut rows: Vec<u32> = model.query_tenths().iter().map(|&ours| (0..theirs.len()).min_by_key(|&j| theirs[j].abs_diff(ours)).unwrap_or(0) as u32).collect();
                    rows.resize(var.dims()[0], 0);
                    if rows.iter().any(|&r| r as usize >= t.dims()[0]) {
                        bail!("{}: `{name}` has {} rows, scheme {init_scheme} needs {}", init.display(), t.dims()[0], theirs.len());
                    }
                    var.set(&t.index_select(&Tensor::new(rows.as_slice(), t.device())?, 0)?.to_dtype(var.dtype())?)?;
                    loaded += 1;
                    tracing::info!("action queries mapped from scheme {init_scheme} to {} by nearest waypoint time", cfg.scheme);
                    continue;
                }
                if t.dims() != var.dims() {
                    bail!("{}: `{name}` is {:?}, the model expects {:?}", init.display(), t.dims(), var.dims());
                }
                var.set(&t.to_dtype(var.dtype())?)?;
                loaded += 1;
            }
        }
        if loaded == 0 {
            bail!("{}: none of its tensors belong to preset `{}`", init.display(), spec.config.name);
        }
        tracing::info!(loaded, of = data.len(), "initialised from {}", init.display());
    }
    if spec.train.init_head_bias && spec.init.is_none() {
        set_mean_waypoint_bias(&varmap, &model, &train_set)?;
    }
    if spec.freeze_backbone && !spec.depth {
        bail!("--freeze-backbone trains only the depth encoder: it needs --depth");
    }
    let mut opt = AdamW::new(&varmap, |name| (!spec.freeze_backbone || name.starts_with("depth_encoder.")) && (spec.train_depth_tokenizer || !name.starts_with(DEPTH_TOKENIZER)))?;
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
    use rand::{seq::SliceRandom, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(spec.train.seed ^ opt.step as u64);
    let pbar = train_bar(spec.train.steps, opt.step);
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
            // A resumable checkpoint every 100 steps, so a long run survives an interruption.
            if log.step % 100 == 0 && log.step < spec.train.steps {
                train::save(&varmap, &opt, Some(&model.config), &spec.out)?;
                write_card(&spec.out, &partial_card(spec, &codec, &opt, &curve, t0))?;
            }
        }
    }
    pbar.finish_and_clear();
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
        val += val_trainer.loss(&[e], &[i], &spec.train)?.0.to_scalar::<f32>()? as f64;
    }
    let val_loss = (!val_set.is_empty()).then(|| val / val_set.len() as f64);
    train::save(&varmap, &opt, Some(&model.config), &spec.out)?;
    let card = Card { val_loss, head_refit, ..partial_card(spec, &codec, &opt, &curve, t0) };
    write_card(&spec.out, &card)?;
    Ok(card)
}

/// Refits `pred_trajectory` (the action head's last, linear layer) by weighted ridge regression:
/// the teacher-forced features it reads (`ActionHead::features`, every query of every training
/// scene) against the waypoint minus the prior, row k weighted 1/(k+1)^2. Adam moves each weight by about lr per step,
/// so on a CPU budget the zero-initialised layer lags far behind what its input already holds
/// (a probe after 100 steps: 0.16/0.59/1.59/3.28 m at 1-4 s vs the head's 0.29/0.99/2.30/4.41);
/// the least-squares optimum of a linear layer is one solve away.
fn refit_head(varmap: &VarMap, model: &UniWorldVla, trainer: &Trainer, set: &[Example]) -> Result<HeadRefit> {
    const RIDGE: f64 = 0.3;
    let mut rows: Vec<Vec<f64>> = Vec::new();
    let mut row_weights: Vec<f64> = Vec::new();
    let mut targets: Vec<[f64; 3]> = Vec::new();
    let mut before = 0.0;
    let times = model.query_tenths();
    for (i, e) in set.iter().enumerate() {
        let hidden = trainer.query_hidden(&[e], &[i])?.detach();
        let feats = model.action_head.features(&hidden)?.squeeze(0)?.to_vec2::<f32>()?;
        let ego = Tensor::new(&e.ego, model.device())?.unsqueeze(0)?;
        let prior = prior_rows(model, &ego, &times)?;
        let head = model.action_head.forward(&hidden)?.squeeze(0)?.to_vec2::<f32>()?;
        for (k, &t) in times.iter().enumerate() {
            let mut r: Vec<f64> = feats[k].iter().map(|&v| v as f64).collect();
            r.push(1.0);
            rows.push(r);
            // Residuals grow ~quadratically with the horizon: weight (0.5 s / τ)^2 (scheme E's
            // waypoint k: 1/(k+1)^2) so every horizon's error counts relative to its own scale
            // (unweighted, 4 s dominates and 0.5-1 s get worse than constant velocity on
            // held-out scenes).
            row_weights.push((5.0 / t as f64).powi(2));
            targets.push(std::array::from_fn(|d| (e.waypoints[k][d] - prior[k][d]) as f64));
            before += (0..3).map(|d| (head[k][d] as f64 - targets.last().expect("pushed")[d]).abs()).sum::<f64>();
        }
    }
    let (n, f) = (rows.len(), rows.first().map(|r| r.len()).context("no training rows to refit on")?);
    let x = nalgebra::DMatrix::from_fn(n, f, |i, j| rows[i][j]);
    let y = nalgebra::DMatrix::from_fn(n, 3, |i, j| targets[i][j]);
    let xw = nalgebra::DMatrix::from_fn(n, f, |i, j| rows[i][j] * row_weights[i]);
    let mut gram = xw.transpose() * &x;
    for j in 0..f - 1 {
        gram[(j, j)] += RIDGE; // the bias column is not shrunk
    }
    let w = gram.cholesky().context("refit: the feature Gram matrix is not positive definite")?.solve(&(xw.transpose() * &y)); // (f, 3)
    let after = (&x * &w - &y).abs().sum();
    let weight: Vec<f32> = (0..3).flat_map(|d| (0..f - 1).map(move |j| (d, j))).map(|(d, j)| w[(j, d)] as f32).collect();
    let bias: Vec<f32> = (0..3).map(|d| w[(f - 1, d)] as f32).collect();
    let data = varmap.data().lock().expect("varmap lock");
    let var = |name: &str| data.get(name).with_context(|| format!("refit: the model has no `{name}`"));
    var("pred_trajectory.weight")?.set(&Tensor::from_vec(weight, (3, f - 1), model.device())?)?;
    var("pred_trajectory.bias")?.set(&Tensor::from_vec(bias, 3, model.device())?)?;
    let refit = HeadRefit { scenes: set.len(), rows: n, ridge: RIDGE, l1_before: before / (3 * n) as f64, l1_after: after / (3 * n) as f64 };
    tracing::info!(l1_before = refit.l1_before, l1_after = refit.l1_after, rows = n, "refit pred_trajectory");
    Ok(refit)
}

/// The model's waypoint prior at `times` for one ego status (1, 8): a row per time, zeros
/// where the model has none.
fn prior_rows(model: &UniWorldVla, ego: &Tensor, times: &[u32]) -> Result<Vec<Vec<f32>>> {
    Ok(match model.waypoint_prior(ego, times)? {
        Some(p) => p.squeeze(0)?.to_vec2::<f32>()?,
        None => vec![vec![0.0; 3]; times.len()],
    })
}

/// `pred_trajectory.bias` = the mean (x, y, heading) of what the head must output over every
/// training waypoint (the waypoint minus the model's prior), and a zero `pred_trajectory.weight`,
/// so the head starts at that average.
fn set_mean_waypoint_bias(varmap: &VarMap, model: &UniWorldVla, set: &[Example]) -> Result<()> {
    let mut sum = [0f64; 3];
    let times = model.query_tenths();
    for e in set {
        let ego = Tensor::new(&e.ego, model.device())?.unsqueeze(0)?;
        let prior = prior_rows(model, &ego, &times)?;
        for (w, p) in e.waypoints.iter().zip(&prior) {
            (0..3).for_each(|c| sum[c] += (w[c] - p[c]) as f64);
        }
    }
    let n = (set.len() * times.len()).max(1) as f64;
    let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    let data = varmap.data().lock().expect("varmap lock");
    let bias = data.get("pred_trajectory.bias").context("the model has no `pred_trajectory.bias`")?;
    bias.set(&Tensor::new(mean.as_slice(), bias.device())?.to_dtype(bias.dtype())?)?;
    // A zero output layer: the first prediction is exactly prior + mean, not prior + noise.
    let weight = data.get("pred_trajectory.weight").context("the model has no `pred_trajectory.weight`")?;
    weight.set(&weight.zeros_like()?)?;
    Ok(())
}

fn partial_card(spec: &TrainSpec, codec: &FrameCodec, opt: &AdamW, curve: &[StepLog], t0: std::time::Instant) -> Card {
    card(spec, spec.config.name.clone(), codec.describe().0, spec.depth, opt, curve, t0)
}

/// A card of the run so far (`val_loss` filled in by the caller at the end).
pub(crate) fn card(spec: &TrainSpec, preset: String, tokenizer: String, depth: bool, opt: &AdamW, curve: &[StepLog], t0: std::time::Instant) -> Card {
    Card {
        preset,
        scheme: spec.config.scheme,
        tokenizer,
        depth,
        train_seeds: seeds_str(spec.train_seeds),
        val_seeds: seeds_str(spec.val_seeds),
        config: spec.train.clone(),
        steps_done: opt.step,
        parameters_trained: opt.parameters(),
        first_loss: curve.first().copied(),
        final_loss: curve.last().copied(),
        val_loss: None,
        seconds: t0.elapsed().as_secs_f64(),
        frozen: frozen_parts(spec),
        init: spec.init.as_ref().map(|p| p.display().to_string()),
        init_card: spec.init.as_ref().and_then(|p| std::fs::read_to_string(card_path(p)).ok()).and_then(|t| serde_json::from_str(&t).ok()).map(Box::new),
        head_refit: None,
        decoder_val: None,
        curve: curve.to_vec(),
    }
}

fn frozen_parts(spec: &TrainSpec) -> Vec<String> {
    let mut v = Vec::new();
    if spec.freeze_backbone {
        v.push("all but depth_encoder.".to_string());
    }
    if spec.depth && !spec.train_depth_tokenizer {
        v.push(DEPTH_TOKENIZER.to_string());
    }
    v
}

/// Continues the run written at `spec.out`: its weights into `varmap` (in place, so modules
/// built over it see them), its optimizer moments and step into `opt`; returns its card's curve.
pub(crate) fn resume(spec: &TrainSpec, varmap: &mut VarMap, opt: &mut AdamW) -> Result<Vec<StepLog>> {
    varmap.load(&spec.out).with_context(|| format!("{}: cannot resume", spec.out.display()))?;
    let card: Card = serde_json::from_str(&std::fs::read_to_string(card_path(&spec.out))?).context("reading the card to resume")?;
    opt.load_state(&candle_core::safetensors::load(train::optim_path(&spec.out), &Device::Cpu)?, card.steps_done)?;
    Ok(card.curve)
}

/// The progress bar of building `scenes` training scenes.
pub(crate) fn data_bar(scenes: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(scenes);
    bar.set_style(indicatif::ProgressStyle::with_template("data [{bar:30}] {pos}/{len} scenes {elapsed_precise}").expect("valid template").progress_chars("=> "));
    bar
}

/// The progress bar of `steps` optimizer steps, `done` of them already.
pub(crate) fn train_bar(steps: usize, done: usize) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(steps as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("train [{bar:30}] {pos}/{len} {msg} {elapsed_precise} (eta {eta})").expect("valid template").progress_chars("=> "));
    bar.set_position(done as u64);
    bar
}

pub(crate) fn write_card(ckpt: &Path, card: &Card) -> Result<()> {
    std::fs::write(card_path(ckpt), serde_json::to_string_pretty(card)?).with_context(|| format!("writing the card of {}", ckpt.display()))
}

pub fn card_path(ckpt: &Path) -> PathBuf {
    ckpt.with_extension("card.json")
}

/// Tokenizer-stage samples of synthetic scenes: for several times i in each scene, the pair
/// (i-1, i) at the context size and frames i+1, i+3 at the dynamic size.
fn tokenizer_samples(cfg: &uniworld_model::tokenizer::MagvitConfig, (a, b): (u64, u64), bar: &indicatif::ProgressBar) -> Result<Vec<uniworld_model::train::TokenizerSample>> {
    use uniworld_model::tokenizer::resize::images_to_tensor;
    let mut out = Vec::new();
    for seed in a..b {
        let scene = uniworld_model::world::generate(seed);
        for i in [1usize, 15, 30, 45] {
            let ctx: Vec<&image::RgbImage> = vec![&scene.frames[i - 1].rgb, &scene.frames[i].rgb];
            let dy: Vec<image::RgbImage> = [i + 1, i + 3].iter().map(|&j| scene.dynamic_frame(j).rgb).collect();
            out.push(uniworld_model::train::TokenizerSample {
                context: images_to_tensor(&ctx, cfg.context_hw, &Device::Cpu)?,
                dynamic: images_to_tensor(&dy.iter().collect::<Vec<_>>(), cfg.dynamic_hw, &Device::Cpu)?,
            });
        }
        bar.inc(1);
    }
    Ok(out)
}

/// Trains the MagVIT-v2 tokenizer of `preset` (stage 0) and writes it with its card; the
/// card's `val_loss` holds the held-out reconstruction PSNR (dB) of the round trip.
pub fn run_tokenizer(spec: &TrainSpec, preset: &str) -> Result<Card> {
    use uniworld_model::tokenizer::{CompressiveMagvit, MagvitConfig, Parts};
    let t0 = std::time::Instant::now();
    let tc = MagvitConfig::preset(preset).with_context(|| format!("unknown tokenizer preset `{preset}` (known: {:?})", MagvitConfig::PRESETS))?;
    let bar = indicatif::ProgressBar::new((spec.train_seeds.1 - spec.train_seeds.0) + (spec.val_seeds.1 - spec.val_seeds.0));
    let train_set = tokenizer_samples(&tc, spec.train_seeds, &bar)?;
    let val_set = tokenizer_samples(&tc, spec.val_seeds, &bar)?;
    bar.finish_and_clear();
    let mut varmap = VarMap::new();
    let tok = CompressiveMagvit::load(&tc, Parts::Full, train::seeded_var_builder(&varmap, spec.train.seed, DType::F32, &Device::Cpu))?;
    // The LFQ buffers are constants, not parameters.
    let mut opt = AdamW::new(&varmap, |n| !n.contains("quantize."))?;
    let mut curve = Vec::new();
    if spec.resume {
        curve = resume(spec, &mut varmap, &mut opt)?;
    } else {
        // Fixed LFQ buffers: the codebook (±1 bits) and the powers of two.
        let data = varmap.data().lock().expect("varmap lock");
        for (k, v) in data.iter().filter(|(k, _)| k.contains("quantize.")) {
            let fixed = uniworld_model::weights::random_tensors(&[uniworld_model::weights::Expected { key: k.clone(), shape: v.dims().to_vec(), dtype: v.dtype() }], 0)?;
            v.set(&fixed[k].to_dtype(v.dtype())?)?;
        }
    }
    use rand::{seq::SliceRandom, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(spec.train.seed ^ opt.step as u64);
    let mut order: Vec<usize> = (0..train_set.len()).collect();
    let pbar = indicatif::ProgressBar::new(spec.train.steps as u64);
    pbar.set_position(opt.step as u64);
    while opt.step < spec.train.steps {
        order.shuffle(&mut rng);
        for &i in &order {
            if opt.step >= spec.train.steps {
                break;
            }
            let log = uniworld_model::train::tokenizer_step(&tok, &mut opt, &train_set[i], &spec.train)?;
            pbar.set_message(format!("loss {:.4} (context L1 {:.4}, dynamic L1 {:.4})", log.loss, log.frame_loss, log.traj_loss));
            pbar.inc(1);
            if log.step % spec.log_every.max(1) == 0 || log.step == 1 {
                curve.push(log);
                tracing::info!(step = log.step, loss = log.loss, "tokenizer");
            }
        }
    }
    pbar.finish_and_clear();
    // Held-out round trip through the real (hard) quantiser: mean PSNR of the dynamic frames.
    let mut psnr = Vec::new();
    for s in &val_set {
        let ctx = tok.encode_context(&s.context)?;
        let dy = tok.encode_dynamic(&s.dynamic, &ctx.cond_features)?;
        let dec = tok.decode_context(&ctx.codes)?;
        let rec = tok.decode_dynamic(&dy.codes, &dec.cond_features)?;
        let (a, b) = (uniworld_model::tokenizer::resize::tensor_to_images(&rec)?, uniworld_model::tokenizer::resize::tensor_to_images(&s.dynamic)?);
        psnr.extend(a.iter().zip(&b).map(|(x, y)| uniworld_model::metrics::video::psnr(x, y)));
    }
    train::save(&varmap, &opt, None, &spec.out)?;
    let card = Card {
        val_loss: (!psnr.is_empty()).then(|| psnr.iter().sum::<f64>() / psnr.len() as f64),
        ..card(spec, format!("tokenizer {preset}"), format!("MagVIT-v2 `{preset}` (this checkpoint)"), false, &opt, &curve, t0)
    };
    write_card(&spec.out, &card)?;
    Ok(card)
}
