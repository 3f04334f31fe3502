//! Parity checks against golden tensors from the upstream PyTorch code
//! (../shared/fixtures/parity format: `KIND.json` sidecars next to `KIND_*.safetensors`).

use crate::bail;
use crate::error::{Context, Result};
use crate::vla::config::{Config, LayoutConfig, PhiConfig, VocabConfig};
use crate::vla::losses;
use crate::vla::mask::{AllowedMask, MaskVariant};
use crate::vla::phi::Capture;
use crate::vla::rollout::{Rollout, RolloutOptions};
use crate::vla::sequence::{SegmentKind, Sequence, SequenceBuilder, SequenceInputs};
use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use serde_json::Value;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Fixture kinds this build can check.
pub const KINDS: [&str; 5] = ["backbone", "mask", "losses", "tokenizer", "depth"];

mod depth;
pub mod pdm;
mod tokenizer;

/// One compared quantity.
#[derive(Debug, Clone)]
pub struct Check {
    pub name: String,
    /// Max abs error for float tensors; `None` for exact (integer) comparisons.
    pub max_abs_err: Option<f64>,
    pub passed: bool,
    pub note: String,
}

#[derive(Debug, Clone)]
pub struct FixtureReport {
    pub kind: String,
    pub file: PathBuf,
    pub checks: Vec<Check>,
}

impl FixtureReport {
    pub fn passed(&self) -> bool {
        !self.checks.is_empty() && self.checks.iter().all(|c| c.passed)
    }
}

/// Tolerances (README: atol = rtol = 1e-4 for f32, 1e-5 for losses).
#[derive(Debug, Clone, Copy)]
pub struct Tolerance {
    pub atol: f64,
    pub rtol: f64,
}

const F32_TOL: Tolerance = Tolerance { atol: 1e-4, rtol: 1e-4 };
const LOSS_TOL: Tolerance = Tolerance { atol: 1e-5, rtol: 1e-5 };

struct Recorder {
    checks: Vec<Check>,
}

impl Recorder {
    fn close(&mut self, name: &str, got: &Tensor, want: &Tensor, tol: Tolerance) -> Result<()> {
        let got = got.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let want = want.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        if got.len() != want.len() {
            self.checks.push(Check {
                name: name.into(),
                max_abs_err: None,
                passed: false,
                note: format!("{} values, expected {}", got.len(), want.len()),
            });
            return Ok(());
        }
        let mut max = 0f64;
        let mut ok = true;
        for (g, w) in got.iter().zip(&want) {
            let d = (*g as f64 - *w as f64).abs();
            max = max.max(d);
            ok &= d <= tol.atol + tol.rtol * (*w as f64).abs() && g.is_finite();
        }
        self.checks.push(Check { name: name.into(), max_abs_err: Some(max), passed: ok, note: String::new() });
        Ok(())
    }

    fn exact<T: PartialEq + std::fmt::Debug>(&mut self, name: &str, got: &[T], want: &[T]) {
        let mismatches = got.iter().zip(want).filter(|(a, b)| a != b).count() + got.len().abs_diff(want.len());
        let note = if mismatches == 0 {
            String::new()
        } else {
            let first = got.iter().zip(want).position(|(a, b)| a != b).unwrap_or(got.len().min(want.len()));
            format!("{mismatches} mismatches, first at {first}: got {:?}, expected {:?}", got.get(first), want.get(first))
        };
        self.checks.push(Check { name: name.into(), max_abs_err: None, passed: mismatches == 0, note });
    }

    fn scalar(&mut self, name: &str, got: f64, want: f64, tol: Tolerance) {
        let d = (got - want).abs();
        self.checks.push(Check {
            name: name.into(),
            max_abs_err: Some(d),
            passed: d <= tol.atol + tol.rtol * want.abs(),
            note: format!("{got:.7} vs {want:.7}"),
        });
    }
}

fn read_json(path: &Path) -> Result<Value> {
    let text = crate::files::read_text(path, crate::files::MAX_RESULTS_JSON, "fixture")?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

fn load_st(path: &Path) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, &Device::Cpu).with_context(|| format!("reading {}", path.display()))
}

fn get<'a>(t: &'a HashMap<String, Tensor>, key: &str, file: &Path) -> Result<&'a Tensor> {
    t.get(key).ok_or_else(|| crate::err!("{}: tensor `{key}` missing", file.display()))
}

fn num(v: &Value, path: &str, file: &Path) -> Result<f64> {
    let mut cur = v;
    for part in path.split('.') {
        cur = cur.get(part).ok_or_else(|| crate::err!("{}: field `{path}` missing", file.display()))?;
    }
    cur.as_f64().ok_or_else(|| crate::err!("{}: field `{path}` is not a number", file.display()))
}

/// Runs every selected fixture found in `dir`.
pub fn run_dir(dir: &Path, only: Option<&[String]>) -> Result<Vec<FixtureReport>> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading fixture folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    entries.sort();
    let mut reports = Vec::new();
    for json in entries {
        let stem = json.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
        let Some(kind) = KINDS.iter().chain(&pdm::KINDS).find(|k| stem.starts_with(*k)) else { continue };
        if only.is_some_and(|o| !o.iter().any(|k| k == kind)) {
            continue;
        }
        let report = match *kind {
            "backbone" => backbone(&json),
            "mask" => mask(&json),
            "losses" => losses_fixture(&json),
            "tokenizer" => tokenizer::run(&json),
            "depth" => depth::run(&json),
            pdm_kind => pdm::run(pdm_kind, &json),
        };
        reports.push(report.unwrap_or_else(|e| FixtureReport {
            kind: kind.to_string(),
            file: json.clone(),
            checks: vec![Check { name: "load".into(), max_abs_err: None, passed: false, note: format!("{e:#}") }],
        }));
    }
    if reports.is_empty() {
        bail!(
            "{}: no fixtures of kinds {:?} found",
            dir.display(),
            only.map(|o| o.to_vec()).unwrap_or(KINDS.iter().chain(&pdm::KINDS).map(|s| s.to_string()).collect())
        );
    }
    Ok(reports)
}

/// Layout + vocabulary from a fixture's counts.
fn fixture_config(text_vocab: u32, endoftext: u32, codebook: u32, dynamic: u32, layout: LayoutConfig, phi: PhiConfig) -> Config {
    Config {
        name: "fixture".into(),
        phi,
        vocab: VocabConfig { text_vocab, endoftext_id: endoftext, codebook_size: codebook, dynamic_size: dynamic },
        layout,
        ego_dim: 8,
        waypoint_dim: 3,
        action_queries: 8,
        depth: None,
        waypoint_prior: crate::vla::config::WaypointPrior::None,
        ego_in_action_queries: false,
        scheme: crate::vla::scheme::Scheme::E,
    }
}

/// Reads the codes and prompt ids of a fixture row back out of its ids, using our layout's
/// positions, and rebuilds the sequence with our builder.
fn rebuild(cfg: &Config, ids: &[i64]) -> Result<Sequence> {
    let t = cfg.tokens();
    let l = &cfg.layout;
    // A skeleton with zero codes tells us where everything sits.
    let zeros_d = vec![0u32; l.dynamic_tokens];
    let zeros_c = vec![0u32; l.context_tokens];
    let sys = vec![0u32; l.system_prompt_len];
    let usr = vec![0u32; l.user_prompt_len];
    let p1 = vec![zeros_d.clone(); l.prev_1s_dynamic_frames];
    let p2 = vec![zeros_d.clone(); l.prev_2s_dynamic_frames];
    let slots = vec![zeros_d.clone(); l.actions];
    let skeleton = SequenceBuilder::new(t, l)
        .scheme_e(&SequenceInputs {
            system_prompt: &sys,
            user_prompt: &usr,
            prev_1s_dynamic: &p1,
            prev_2s_context: &zeros_c,
            prev_2s_dynamic: &p2,
            current_context: &zeros_c,
            frame_slots: &slots,
        })
        .map_err(crate::error::Error::msg)?;
    if skeleton.len() != ids.len() {
        bail!("layout gives {} positions, fixture has {}", skeleton.len(), ids.len());
    }
    let inner = |s: &crate::vla::sequence::Segment| &ids[s.start + 1..s.end() - 1];
    let dyn_codes = |s| inner(s).iter().map(|&id| (id - t.dynamic_id(0) as i64).max(0) as u32).collect::<Vec<_>>();
    let ctx_codes =
        |s| inner(s).iter().map(|&id| if id == 0 { 0 } else { (id - t.tokenizer_len() as i64).max(0) as u32 }).collect::<Vec<_>>();
    let segs = &skeleton.segments;
    let text = |k: SegmentKind| -> Vec<u32> {
        let s = segs.iter().find(|s| s.kind == k).expect("segment");
        ids[s.start..s.end()].iter().map(|&v| v as u32).collect()
    };
    let dyn_frames: Vec<Vec<u32>> = segs.iter().filter(|s| s.kind == SegmentKind::DynamicFrame).map(dyn_codes).collect();
    let ctx: Vec<Vec<u32>> = segs.iter().filter(|s| s.kind == SegmentKind::ContextFrame).map(ctx_codes).collect();
    let slot_codes: Vec<Vec<u32>> = segs.iter().filter(|s| s.kind == SegmentKind::FrameSlot).map(dyn_codes).collect();
    let (p1, p2) = dyn_frames.split_at(l.prev_1s_dynamic_frames);
    SequenceBuilder::new(t, l)
        .scheme_e(&SequenceInputs {
            system_prompt: &text(SegmentKind::SystemPrompt),
            user_prompt: &text(SegmentKind::UserPrompt),
            prev_1s_dynamic: p1,
            prev_2s_context: &ctx[0],
            prev_2s_dynamic: p2,
            current_context: &ctx[1],
            frame_slots: &slot_codes,
        })
        .map_err(crate::error::Error::msg)
}

fn backbone(json_path: &Path) -> Result<FixtureReport> {
    let dir = json_path.parent().unwrap_or(Path::new("."));
    let j = read_json(json_path)?;
    let f = json_path;
    let pc = &j["phi_config"];
    let phi = PhiConfig {
        hidden_size: num(pc, "hidden_size", f)? as usize,
        intermediate_size: num(pc, "intermediate_size", f)? as usize,
        num_hidden_layers: num(pc, "num_hidden_layers", f)? as usize,
        num_attention_heads: num(pc, "num_attention_heads", f)? as usize,
        partial_rotary_factor: num(pc, "partial_rotary_factor", f)?,
        rope_theta: num(pc, "rope_theta", f)?,
        layer_norm_eps: num(pc, "layer_norm_eps", f)?,
        qk_layernorm: true, // forced on upstream
        max_position_embeddings: num(pc, "max_position_embeddings", f)? as usize,
    };
    let lay = &j["layout"];
    let n1 = num(lay, "n_prev1s_dynamic_frames", f)? as usize;
    let n2 = num(lay, "n_prev2s_dynamic_frames", f)? as usize;
    let ctx_tokens = num(lay, "context_tokens_per_frame", f)? as usize;
    let dyn_tokens = num(lay, "dynamic_tokens_per_frame", f)? as usize;
    let actions = num(lay, "action_num", f)? as usize;
    let ego_pos = num(lay, "ego_placeholder_position", f)? as usize;
    let sots: Vec<usize> = lay["sot_positions"]
        .as_array()
        .ok_or_else(|| crate::err!("{}: layout.sot_positions missing", f.display()))?
        .iter()
        .filter_map(|v| v.as_u64())
        .map(|v| v as usize)
        .collect();
    let sys_len = ego_pos - (2 + (dyn_tokens + 2) * (n1 + n2) + 2 * (ctx_tokens + 2));
    let layout = LayoutConfig {
        system_prompt_len: sys_len,
        user_prompt_len: sots[1] - sots[0] - 1,
        prev_1s_dynamic_frames: n1,
        prev_2s_dynamic_frames: n2,
        context_tokens: ctx_tokens,
        dynamic_tokens: dyn_tokens,
        actions,
        context_grid: (0, 0),
        dynamic_grid: (0, 0),
    };
    let ctor = &j["showo_ctor"];
    let sot =
        j["special_token_ids"]["<|sot|>"].as_u64().ok_or_else(|| crate::err!("{}: special_token_ids.<|sot|> missing", f.display()))? as u32;
    let cfg = fixture_config(
        num(ctor, "llm_vocab_size", f)? as u32,
        sot,
        num(ctor, "codebook_size", f)? as u32,
        num(&j["resize_dynamic_size"], "dynamic_size", f)? as u32,
        layout,
        phi,
    );
    let mut rec = Recorder { checks: vec![] };
    let t = cfg.tokens();
    let specials: Vec<(String, u32)> = j["special_token_ids"]
        .as_object()
        .map(|o| o.iter().filter_map(|(k, v)| v.as_u64().map(|v| (k.clone(), v as u32))).collect())
        .unwrap_or_default();
    use crate::vla::tokens::Special::*;
    let ours = [
        ("<|soi|>", Soi),
        ("<|eoi|>", Eoi),
        ("<|sod|>", Sod),
        ("<|eod|>", Eod),
        ("<|mmu|>", Mmu),
        ("<|t2d|>", T2d),
        ("<|act|>", Act),
        ("<|pad|>", Pad),
    ];
    let mut got = vec![];
    let mut want = vec![];
    for (name, s) in ours {
        if let Some((_, v)) = specials.iter().find(|(k, _)| k == name) {
            got.push(t.special(s));
            want.push(*v);
        }
    }
    rec.exact("special token ids", &got, &want);
    rec.exact("total vocab rows", &[t.total_rows() as usize], &[num(&j, "total_vocab_rows", f)? as usize]);

    let wfile = dir.join(j["weights_file"].as_str().unwrap_or("backbone_weights.safetensors"));
    let iofile = dir.join(j["io_file"].as_str().unwrap_or("backbone_io.safetensors"));
    let weights = crate::weights::read_tensors(&wfile)?;
    let model = crate::vla::checkpoint::load_model_from(weights, &wfile, &cfg, DType::F32, &Device::Cpu)?;
    let io = load_st(&iofile)?;
    let ids_t = get(&io, "input_ids", &iofile)?;
    let ids: Vec<Vec<i64>> = ids_t.to_vec2::<i64>()?;
    let b = ids.len();
    let seqs: Vec<Sequence> = ids.iter().map(|row| rebuild(&cfg, row)).collect::<Result<_>>()?;
    for (r, (s, row)) in seqs.iter().zip(&ids).enumerate() {
        rec.exact(&format!("input_ids[{r}] (sequence builder)"), &s.ids.iter().map(|&v| v as i64).collect::<Vec<_>>(), row);
    }
    let seq = &seqs[0];
    let mask = AllowedMask::build(&seq.segments, MaskVariant::Training);
    let want_mask = get(&io, "attention_allowed", &iofile)?;
    for r in 0..b {
        let w: Vec<u8> = want_mask.i((r, 0))?.flatten_all()?.to_vec1::<u8>()?;
        let g: Vec<u8> = mask.allowed.iter().map(|&a| a as u8).collect();
        rec.exact(&format!("attention_allowed[{r}]"), &g, &w);
    }
    let dev = Device::Cpu;
    let ids_u = ids_t.to_dtype(DType::U32)?;
    let ego = get(&io, "ego_status", &iofile)?;
    let embeds = model.input_embeddings(&ids_u, seq, ego)?;
    rec.close("train.inputs_embeds", &embeds, get(&io, "train.inputs_embeds", &iofile)?, F32_TOL)?;
    let add = mask.additive(seq.len(), seq.len(), &dev)?;
    let out = model.forward(&embeds, Some(&add), None, Capture::None)?;
    rec.close("train.hidden_states", &out.hidden, get(&io, "train.hidden_states", &iofile)?, F32_TOL)?;
    let logits = model.logits(&out.hidden)?;
    rec.close("train.logits", &logits, get(&io, "train.logits", &iofile)?, F32_TOL)?;
    let act: Vec<usize> = seq.action_query_positions();
    rec.exact(
        "train.act_index",
        &act.iter().map(|&v| v as i64).collect::<Vec<_>>(),
        &get(&io, "train.act_index", &iofile)?.to_vec1::<i64>()?,
    );
    let act_t = Tensor::from_vec(act.iter().map(|&v| v as u32).collect::<Vec<_>>(), act.len(), &dev)?;
    let wp = model.waypoints(&out.hidden.index_select(&act_t, 1)?)?;
    rec.close("train.waypoints", &wp, get(&io, "train.waypoints", &iofile)?, F32_TOL)?;
    let labels = get(&io, "labels", &iofile)?.to_vec2::<i64>()?;
    let positions = losses::frame_positions(&ids[0], t.sot() as i64, t.special(Sod) as i64, t.special(Eod) as i64);
    let ld = losses::dynamic_weighted_loss(&logits, &labels, &ids, &positions, 1.0, 0.4)?;
    rec.scalar(
        "train.loss_dynamic",
        ld as f64,
        get(&io, "train.loss_dynamic", &iofile)?.flatten_all()?.to_vec1::<f32>()?[0] as f64,
        LOSS_TOL,
    );
    let gt = get(&io, "gt_trajectory", &iofile)?;
    let lt = losses::trajectory_l1(&wp, gt)?.to_scalar::<f32>()?;
    rec.scalar("train.loss_tj", lt as f64, get(&io, "train.loss_tj", &iofile)?.flatten_all()?.to_vec1::<f32>()?[0] as f64, LOSS_TOL);

    // Generation with the KV cache, pass by pass.
    let prefix_len = get(&io, "gen.prefix_len", &iofile)?.flatten_all()?.to_vec1::<i64>()?[0] as usize;
    rec.exact("gen.prefix_len", &[seq.prefix_len()], &[prefix_len]);
    let mut roll = Rollout::prefill(&model, seq, &ids_u, ego, RolloutOptions { trace: true, ..Default::default() })?;
    let mut steps = Vec::new();
    while !roll.is_done() {
        steps.push(roll.step()?);
    }
    let tr0 = &roll.traces[0];
    rec.close("gen.step00.inputs_embeds", &tr0.embeds, get(&io, "gen.step00.inputs_embeds", &iofile)?, F32_TOL)?;
    rec.close("gen.step00.hidden_states_last30", &tr0.hidden, get(&io, "gen.step00.hidden_states_last30", &iofile)?, F32_TOL)?;
    rec.close("gen.step00.logits_last30", &tr0.logits, get(&io, "gen.step00.logits_last30", &iofile)?, F32_TOL)?;
    for (n, tr) in roll.traces.iter().enumerate().skip(1) {
        let p = format!("gen.step{n:02}");
        for (name, got) in [("inputs_embeds", &tr.embeds), ("hidden_states", &tr.hidden), ("logits", &tr.logits)] {
            let key = format!("{p}.{name}");
            match io.get(&key) {
                Some(want) => rec.close(&key, got, want, F32_TOL)?,
                None => rec.checks.push(Check { name: key, max_abs_err: None, passed: false, note: "missing in fixture".into() }),
            }
        }
    }
    let frames_want = get(&io, "gen.frames", &iofile)?.to_vec2::<i64>()?;
    for (r, want) in frames_want.iter().enumerate().take(b) {
        let got: Vec<i64> = steps.iter().flat_map(|s| s.frame_ids[r].iter().map(|&v| v as i64)).collect();
        rec.exact(&format!("gen.frames[{r}]"), &got, want);
    }
    let wps: Vec<f32> = (0..b).flat_map(|r| steps.iter().flat_map(move |s| s.waypoints[r].iter().flatten().copied())).collect();
    let wps = Tensor::from_vec(wps, (b, actions, 3), &dev)?;
    rec.close("gen.waypoints", &wps, get(&io, "gen.waypoints", &iofile)?, F32_TOL)?;
    Ok(FixtureReport { kind: "backbone".into(), file: json_path.to_path_buf(), checks: rec.checks })
}

fn mask(json_path: &Path) -> Result<FixtureReport> {
    let dir = json_path.parent().unwrap_or(Path::new("."));
    let j = read_json(json_path)?;
    let f = json_path;
    let st = dir.join(format!("{}.safetensors", json_path.file_stem().and_then(|s| s.to_str()).unwrap_or("mask_real")));
    let io = load_st(&st)?;
    let specials = &j["special_token_ids"];
    let pad = specials["<|pad|>"].as_u64().ok_or_else(|| crate::err!("{}: special_token_ids.<|pad|> missing", f.display()))? as u32;
    let sot = specials["<|sot|>"].as_u64().ok_or_else(|| crate::err!("{}: special_token_ids.<|sot|> missing", f.display()))? as u32;
    let layout = LayoutConfig {
        system_prompt_len: num(&j, "n_system_prompt_tokens", f)? as usize,
        user_prompt_len: num(&j, "n_conversation_tokens", f)? as usize,
        prev_1s_dynamic_frames: num(&j, "n_prev1s_dynamic_frames", f)? as usize,
        prev_2s_dynamic_frames: num(&j, "n_prev2s_dynamic_frames", f)? as usize,
        context_tokens: num(&j, "context_tokens_per_frame", f)? as usize,
        dynamic_tokens: num(&j, "dynamic_tokens_per_frame", f)? as usize,
        actions: num(&j, "action_num", f)? as usize,
        context_grid: (0, 0),
        dynamic_grid: (0, 0),
    };
    let real = Config::uniworld_vla();
    let cfg = fixture_config(pad, sot, real.vocab.codebook_size, real.vocab.dynamic_size, layout, real.phi.clone());
    let mut rec = Recorder { checks: vec![] };
    let ids = get(&io, "input_ids", &st)?.to_vec2::<i64>()?;
    let seq = rebuild(&cfg, &ids[0])?;
    rec.exact("input_ids (sequence builder)", &seq.ids.iter().map(|&v| v as i64).collect::<Vec<_>>(), &ids[0]);
    rec.exact("L", &[seq.len()], &[num(&j, "L", f)? as usize]);
    let m = AllowedMask::build(&seq.segments, MaskVariant::Training);
    let packed = get(&io, "allowed_packed", &st)?.flatten_all()?.to_vec1::<u8>()?;
    rec.exact("allowed_packed (bit for bit)", &m.packed(), &packed);
    let counts = get(&io, "allowed_row_counts", &st)?.to_vec1::<i64>()?;
    rec.exact("allowed_row_counts", &m.row_counts().iter().map(|&c| c as i64).collect::<Vec<_>>(), &counts);
    if let Some(p) = j.get("inference_prefix_len").and_then(|v| v.as_u64()) {
        rec.exact("inference prefix length", &[seq.prefix_len()], &[p as usize]);
    }
    // Segment boundaries of image blocks as the fixture lists them.
    if let Some(segs) = j["segments"].as_array() {
        let want: Vec<(u64, u64)> =
            segs.iter().filter(|s| s["kind"] == "image_block").filter_map(|s| Some((s["start"].as_u64()?, s["end"].as_u64()?))).collect();
        let got: Vec<(u64, u64)> =
            seq.segments.iter().filter(|s| s.kind.is_image_block()).map(|s| (s.start as u64, (s.end() - 1) as u64)).collect();
        rec.exact("image-block segments", &got, &want);
    }
    Ok(FixtureReport { kind: "mask".into(), file: json_path.to_path_buf(), checks: rec.checks })
}

fn losses_fixture(json_path: &Path) -> Result<FixtureReport> {
    let dir = json_path.parent().unwrap_or(Path::new("."));
    let j = read_json(json_path)?;
    let f = json_path;
    let st = dir.join(format!("{}.safetensors", json_path.file_stem().and_then(|s| s.to_str()).unwrap_or("losses")));
    let io = load_st(&st)?;
    let sp = |k: &str| -> Result<i64> {
        j["special_token_ids"][k].as_i64().ok_or_else(|| crate::err!("{}: special_token_ids.{k} missing", f.display()))
    };
    let (sot, act, sod, eod) = (sp("<|sot|>")?, sp("<|act|>")?, sp("<|sod|>")?, sp("<|eod|>")?);
    let alpha = num(&j, "alpha_coffe", f)? as f32;
    let beta = num(&j, "beta_coffe", f)? as f32;
    let h = num(&j, "H", f)? as usize;
    let a = num(&j, "action_len", f)? as usize;
    let ids = get(&io, "input_ids", &st)?.to_vec2::<i64>()?;
    let labels = get(&io, "labels", &st)?.to_vec2::<i64>()?;
    let logits = get(&io, "logits", &st)?;
    let hidden = get(&io, "hidden_states", &st)?;
    let mut rec = Recorder { checks: vec![] };
    let positions = losses::frame_positions(&ids[0], sot, sod, eod);
    if let Some(want) = j["frame_ids"].as_array() {
        rec.exact(
            "frame positions",
            &positions.iter().map(|&p| p as i64).collect::<Vec<_>>(),
            &want.iter().filter_map(|v| v.as_i64()).collect::<Vec<_>>(),
        );
    }
    let scalar = |k: &str| -> Result<f64> { Ok(get(&io, k, &st)?.flatten_all()?.to_vec1::<f32>()?[0] as f64) };
    rec.scalar(
        "loss_dynamic_weighted",
        losses::dynamic_weighted_loss(logits, &labels, &ids, &positions, alpha, beta)? as f64,
        scalar("expected.loss_dynamic_weighted")?,
        LOSS_TOL,
    );
    rec.scalar(
        "loss_dynamic_plain",
        losses::plain_frame_loss(logits, &labels, &positions)? as f64,
        scalar("expected.loss_dynamic_plain")?,
        LOSS_TOL,
    );
    // Action head on the middle <|act|> of each triple.
    let heads: HashMap<String, Tensor> =
        io.iter().filter_map(|(k, v)| k.strip_prefix("heads.").map(|k| (k.to_string(), v.clone()))).collect();
    let mut cfg = Config::tiny();
    cfg.phi.hidden_size = h;
    cfg.layout.actions = a;
    let vb = VarBuilder::from_tensors(heads, DType::F32, &Device::Cpu);
    let head = crate::vla::model::ActionHead::load(&cfg, vb)?;
    let mut wps = Vec::new();
    for (r, row) in ids.iter().enumerate() {
        let mids: Vec<u32> =
            (1..row.len() - 1).filter(|&p| row[p - 1] == act && row[p] == act && row[p + 1] == act).map(|p| p as u32).collect();
        let idx = Tensor::from_vec(mids.clone(), mids.len(), &Device::Cpu)?;
        wps.push(head.forward(&hidden.i(r)?.index_select(&idx, 0)?)?);
    }
    let wps = Tensor::stack(&wps, 0)?;
    rec.close("waypoints", &wps, get(&io, "expected.waypoints", &st)?, F32_TOL)?;
    rec.scalar(
        "loss_tj",
        losses::trajectory_l1(&wps, get(&io, "gt_trajectory", &st)?)?.to_scalar::<f32>()? as f64,
        scalar("expected.loss_tj")?,
        LOSS_TOL,
    );
    let g = losses::token_weighted_group_loss(logits, &labels, &ids, sod, eod, 1.0, 0.4)?;
    let per = Tensor::from_vec(g.per_token.concat(), (ids.len(), ids[0].len()), &Device::Cpu)?;
    rec.close("twce_per_token_weighted_loss", &per, get(&io, "expected.twce_per_token_weighted_loss", &st)?, LOSS_TOL)?;
    rec.scalar("twce_group_loss", g.group_loss as f64, scalar("expected.twce_group_loss")?, LOSS_TOL);
    if let Some(n) = j["twce_group_info"]["total_tokens"].as_u64() {
        rec.exact("twce total_tokens", &[g.total_tokens], &[n as usize]);
    }
    Ok(FixtureReport { kind: "losses".into(), file: json_path.to_path_buf(), checks: rec.checks })
}

/// Console table of reports.
pub fn format_reports(reports: &[FixtureReport]) -> String {
    let mut out = String::new();
    for r in reports {
        out.push_str(&format!("[{}] {} — {}\n", if r.passed() { "PASS" } else { "FAIL" }, r.kind, r.file.display()));
        for c in &r.checks {
            let err = c.max_abs_err.map(|e| format!("max abs err {e:.2e}")).unwrap_or_else(|| "exact".into());
            out.push_str(&format!("    {} {:<44} {:<22} {}\n", if c.passed { "ok  " } else { "FAIL" }, c.name, err, c.note));
        }
    }
    out
}
