//! Depth fixture (fixtures/parity README §4): normalisation, CDE/DDE features, the context and
//! dynamic MLPs, fusion cross-attention and the residual net, in both upstream stages.

use super::tokenizer::fixture_magvit;
use super::{get, load_st, num, read_json, Check, FixtureReport, Recorder, F32_TOL};
use crate::depth::{self, encoder::UNREAD_PREFIXES, DepthConfig, DepthEncoder};
use crate::error::Result;
use crate::weights;
use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use std::collections::HashMap;
use std::path::Path;

/// (B, T, 1, H, W) -> (B*T, 1, H, W).
fn frames(t: &Tensor) -> Result<Tensor> {
    let d = t.dims();
    Ok(t.reshape((d[..d.len() - 3].iter().product::<usize>(), 1, d[d.len() - 2], d[d.len() - 1]))?)
}

pub(super) fn run(json_path: &Path) -> Result<FixtureReport> {
    let dir = json_path.parent().unwrap_or(Path::new("."));
    let j = read_json(json_path)?;
    let f = json_path;
    let c = &j["config"];
    let mut tok = c["tokenizer"].clone();
    tok["context_image_hw"] = c["context_depth_hw"].clone();
    tok["dynamic_image_hw"] = c["dynamic_depth_hw"].clone();
    let cfg = DepthConfig {
        width: num(c, "width_W", f)? as usize,
        heads: num(c, "heads", f)? as usize,
        tokenizer: fixture_magvit(&tok, "context_image_hw", "dynamic_image_hw", f)?,
    };
    let sp = |k: &str| -> Result<i64> {
        j["special_token_ids"][k].as_i64().ok_or_else(|| crate::err!("{}: special_token_ids.{k} missing", f.display()))
    };
    let (soi, eoi, sod, eod) = (sp("<|soi|>")?, sp("<|eoi|>")?, sp("<|sod|>")?, sp("<|eod|>")?);
    let wfile = dir.join(j["files"]["weights"].as_str().unwrap_or("depth_weights.safetensors"));
    let iofile = dir.join(j["files"]["io"].as_str().unwrap_or("depth_io.safetensors"));
    let all = crate::weights::read_tensors(&wfile)?;
    let tensors: HashMap<String, Tensor> =
        all.into_iter().filter_map(|(k, v)| k.strip_prefix("depth_encoder.").map(|k| (k.to_string(), v))).collect();
    let mut rec = Recorder { checks: vec![] };
    let expected = weights::probe(|vb| DepthEncoder::load(&cfg, vb))?;
    match weights::report(&expected, &tensors, &UNREAD_PREFIXES) {
        None => rec.exact("weights: every tensor the depth path reads, no decoders needed", &[true], &[true]),
        Some(r) => rec.checks.push(Check { name: "weights key set and shapes".into(), max_abs_err: None, passed: false, note: r }),
    }
    let model = DepthEncoder::load(&cfg, VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu))?;
    let io = load_st(&iofile)?;
    let t = |k: &str| get(&io, k, &iofile);
    let b = t("input_ids")?.dim(0)?;
    let w = cfg.width;

    for g in ["prev_1s", "prev_2s", "next"] {
        for kind in ["context", "dynamic"] {
            let key = format!("depth_m.{g}.{kind}");
            rec.close(&format!("depth_norm.{g}.{kind}"), &depth::normalize(t(&key)?)?, t(&format!("depth_norm.{g}.{kind}"))?, F32_TOL)?;
        }
    }

    // Past seconds: 2 context frames and 10 dynamic frames conditioned on them, per batch row.
    let mut ctx_tokens = HashMap::new();
    let mut dyn_tokens = HashMap::new();
    for g in ["prev_1s", "prev_2s"] {
        let ctx = t(&format!("depth_m.{g}.context"))?;
        let dynm = t(&format!("depth_m.{g}.dynamic"))?;
        let cde = model.cde(&frames(ctx)?)?;
        rec.close(&format!("cde.{g}"), &cde.feature, t(&format!("cde.{g}"))?, F32_TOL)?;
        let mut dde = Vec::new();
        for r in 0..b {
            let cond: Vec<Tensor> = cde.cond_features.iter().map(|c| c.narrow(0, 2 * r, 2)).collect::<candle_core::Result<_>>()?;
            dde.push(model.dde(&frames(&dynm.i(r)?.unsqueeze(0)?)?, &cond)?);
        }
        let dde = Tensor::cat(&dde, 0)?;
        rec.close(&format!("dde.{g}"), &dde, t(&format!("dde.{g}"))?, F32_TOL)?;
        let ct = model.context_tokens(&cde.feature)?.reshape((b, 2, (), w))?;
        rec.close(&format!("context_mlp.{g}"), &ct, t(&format!("context_mlp.{g}"))?, F32_TOL)?;
        let dt = model.dynamic_tokens(&dde)?.reshape((b, dynm.dim(1)?, (), w))?;
        rec.close(&format!("dynamic_mlp.{g}"), &dt, t(&format!("dynamic_mlp.{g}"))?, F32_TOL)?;
        ctx_tokens.insert(g, ct);
        dyn_tokens.insert(g, dt);
    }

    // Future: one context pair per second; frames 2s..2s+2 conditioned on pair s.
    let next_ctx = t("depth_m.next.context")?; // (B, 4, 2, 1, H, W)
    let next_dyn = t("depth_m.next.dynamic")?; // (B, 9, 1, h, w)
    let seconds = next_ctx.dim(1)?;
    let cde = model.cde(&frames(next_ctx)?)?;
    rec.close("cde.next", &cde.feature, t("cde.next")?, F32_TOL)?;
    let mut dde = Vec::new();
    for r in 0..b {
        for s in 0..seconds {
            let pair = 2 * (r * seconds + s);
            let cond: Vec<Tensor> = cde.cond_features.iter().map(|c| c.narrow(0, pair, 2)).collect::<candle_core::Result<_>>()?;
            dde.push(model.dde(&next_dyn.i(r)?.narrow(0, 2 * s, 3)?, &cond)?);
        }
    }
    let dde = Tensor::cat(&dde, 0)?;
    rec.close("dde.next", &dde, t("dde.next")?, F32_TOL)?;
    let ct = model.context_tokens(&cde.feature)?.reshape((b, seconds, 2, (), w))?.i((.., 0))?;
    rec.close("context_mlp.next", &ct, t("context_mlp.next")?, F32_TOL)?;
    let per_second = model.dynamic_tokens(&dde)?.reshape((b, seconds, 3, (), w))?;
    let mut order = vec![per_second.i((.., 0, 0..1))?];
    for s in 0..seconds {
        order.push(per_second.i((.., s, 1..3))?);
    }
    let dt = Tensor::cat(&order, 1)?;
    rec.close("dynamic_mlp.next", &dt, t("dynamic_mlp.next")?, F32_TOL)?;

    // Depth tokens per interval, in sequence order (training slicing).
    let context_depth = Tensor::cat(&[ctx_tokens["prev_2s"].i((.., 1..2))?, ct.i((.., 1..2))?], 1)?;
    rec.close("fusion.context.depth_tokens", &context_depth, t("fusion.context.depth_tokens")?, F32_TOL)?;
    let dynamic_depth = Tensor::cat(&[dyn_tokens["prev_1s"].i((.., 0..9))?, dyn_tokens["prev_2s"].i((.., 0..9))?, dt.i((.., 0..8))?], 1)?;
    rec.close("fusion.dynamic.depth_tokens", &dynamic_depth, t("fusion.dynamic.depth_tokens")?, F32_TOL)?;

    let ids = t("input_ids")?.to_vec2::<i64>()?;
    let ctx_iv = depth::intervals(&ids[0], soi, eoi);
    let dyn_iv = depth::intervals(&ids[0], sod, eod);
    for (r, row) in ids.iter().enumerate().skip(1) {
        rec.exact(
            &format!("input_ids[{r}] has row 0's intervals"),
            &[depth::intervals(row, soi, eoi) == ctx_iv && depth::intervals(row, sod, eod) == dyn_iv],
            &[true],
        );
    }
    let e0 = t("fusion.input_embeddings")?;
    let fusion = &model.depth_cross_attention_module;
    let fc = fusion.fuse(false, e0, &ctx_iv, &context_depth)?;
    rec.close("fusion.context.cross_attention_output", &fc.cross_attention_output, t("fusion.context.cross_attention_output")?, F32_TOL)?;
    rec.close("fusion.context_stage.output_embeddings", &fc.embeddings, t("fusion.context_stage.output_embeddings")?, F32_TOL)?;
    let fd = fusion.fuse(true, &fc.embeddings, &dyn_iv, &dynamic_depth)?;
    rec.close("fusion.dynamic.cross_attention_output", &fd.cross_attention_output, t("fusion.dynamic.cross_attention_output")?, F32_TOL)?;
    rec.close("fusion.both_stage.output_embeddings", &fd.embeddings, t("fusion.both_stage.output_embeddings")?, F32_TOL)?;

    let h = t("residual.hidden_states")?;
    let res = &model.residual_net;
    for (stage, fused, dynamic) in [("context_stage", &fc.embeddings, false), ("both_stage", &fd.embeddings, true)] {
        for (mode, e) in [("train", fused), ("infer", e0)] {
            let mut out = res.forward(false, h, e, &ctx_iv)?;
            if dynamic {
                out = res.forward(true, &out, e, &dyn_iv)?;
            }
            let key = format!("residual.{stage}.{mode}");
            rec.close(&key, &out, t(&key)?, F32_TOL)?;
        }
    }
    Ok(FixtureReport { kind: "depth".into(), file: json_path.to_path_buf(), checks: rec.checks })
}
