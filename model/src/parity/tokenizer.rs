//! Tokenizer fixture (fixtures/parity README §3): codes, latents, encoder features, decoder
//! outputs and reconstructions of the dual-branch MagVIT-v2 on a tiny random config.

use super::{get, load_st, num, read_json, Check, FixtureReport, Recorder, F32_TOL};
use crate::error::Result;
use crate::tokenizer::{CompressiveMagvit, MagvitConfig, Parts};
use crate::weights;
use candle_core::{DType, Device, IndexOp};
use candle_nn::VarBuilder;
use serde_json::Value;
use std::path::Path;

fn usizes(v: &Value, key: &str, file: &Path) -> Result<Vec<usize>> {
    v.get(key)
        .and_then(|a| a.as_array())
        .map(|a| a.iter().filter_map(|x| x.as_u64().map(|x| x as usize)).collect())
        .ok_or_else(|| crate::err!("{}: field `{key}` missing or not a list", file.display()))
}

fn hw(v: &Value, key: &str, file: &Path) -> Result<(usize, usize)> {
    match usizes(v, key, file)?.as_slice() {
        [h, w] => Ok((*h, *w)),
        other => Err(crate::err!("{}: field `{key}` should be [h, w], found {other:?}", file.display())),
    }
}

/// A tokenizer config from a fixture's `config` object; image sizes under the given keys.
/// Decoder thresholds default to the encoder's where a depth-only fixture omits them.
pub(crate) fn fixture_magvit(c: &Value, context_key: &str, dynamic_key: &str, file: &Path) -> Result<MagvitConfig> {
    let blocks = usizes(c, "num_res_blocks", file)?;
    let context_hw = hw(c, context_key, file)?;
    let dynamic_hw = hw(c, dynamic_key, file)?;
    let enc_att = num(c, "context_encoder_max_att_resolution", file)? as usize;
    let opt = |path: &str| -> Option<usize> { path.split('.').try_fold(c, |v, p| v.get(p)).and_then(|v| v.as_u64()).map(|v| v as usize) };
    let cfg = MagvitConfig {
        name: "fixture".into(),
        ch: num(c, "ch", file)? as usize,
        encoder_ch_mult: usizes(c, "encoder_ch_mult", file)?,
        encoder_num_res_blocks: blocks.clone(),
        decoder_ch_mult: usizes(c, "decoder_ch_mult", file)?,
        decoder_num_res_blocks: blocks,
        z_channels: num(c, "z_channels", file)? as usize,
        patch_size: num(c, "patch_size", file)? as usize,
        dy_quant_hidden: num(c, "dy_quant_mlp_hidden", file)? as usize,
        context_hw,
        dynamic_hw,
        context_encoder_max_att: enc_att,
        context_decoder_max_att: opt("context_decoder_max_att_resolution").unwrap_or(enc_att),
        cond_encoder_max_att: opt("conditional_encoder.max_att_resolution").unwrap_or(dynamic_hw.0 / 16),
        cond_decoder_max_att: opt("conditional_decoder.max_att_resolution").unwrap_or(dynamic_hw.0 / 8),
    };
    cfg.validate().map_err(|e| crate::err!("{}: {e}", file.display()))?;
    Ok(cfg)
}

/// Wraps each frame's codes as `open codes+offset close`, frames concatenated.
fn wrap(codes: &[Vec<u32>], open: i64, close: i64, offset: i64) -> Vec<i64> {
    codes.iter().flat_map(|f| std::iter::once(open).chain(f.iter().map(|&c| c as i64 + offset)).chain(std::iter::once(close))).collect()
}

/// Splits ids at `open`..`close` into frames of codes (id - offset, clamped to the codebook).
fn unwrap(ids: &[i64], open: i64, close: i64, offset: i64, codebook: i64) -> Vec<Vec<u32>> {
    let mut frames = Vec::new();
    let mut cur: Option<Vec<u32>> = None;
    for &id in ids {
        if id == open {
            cur = Some(Vec::new());
        } else if id == close {
            frames.extend(cur.take());
        } else if let Some(f) = cur.as_mut() {
            f.push((id - offset).clamp(0, codebook - 1) as u32);
        }
    }
    frames
}

pub(super) fn run(json_path: &Path) -> Result<FixtureReport> {
    let dir = json_path.parent().unwrap_or(Path::new("."));
    let j = read_json(json_path)?;
    let f = json_path;
    let cfg = fixture_magvit(&j["config"], "context_image_hw", "dynamic_image_hw", f)?;
    let sp = |k: &str| -> Result<i64> {
        j["special_token_ids"][k].as_i64().ok_or_else(|| crate::err!("{}: special_token_ids.{k} missing", f.display()))
    };
    let (soi, eoi, sod, eod) = (sp("<|soi|>")?, sp("<|eoi|>")?, sp("<|sod|>")?, sp("<|eod|>")?);
    let wfile = dir.join("tokenizer_weights.safetensors");
    let iofile = dir.join("tokenizer_io.safetensors");
    let tensors = crate::weights::read_tensors(&wfile)?;
    let mut rec = Recorder { checks: vec![] };
    let expected = weights::probe(|vb| CompressiveMagvit::load(&cfg, Parts::Full, vb))?;
    match weights::report(&expected, &tensors, &[]) {
        None => rec.exact("weights key set and shapes", &[expected.len()], &[tensors.len()]),
        Some(r) => rec.checks.push(Check { name: "weights key set and shapes".into(), max_abs_err: None, passed: false, note: r }),
    }
    let model = CompressiveMagvit::load(&cfg, Parts::Full, VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu))?;
    let io = load_st(&iofile)?;
    let codebook = cfg.codebook_size() as i64;

    let ctx_px = get(&io, "context_pixels", &iofile)?.i(0)?;
    let ctx = model.encode_context(&ctx_px)?;
    rec.close("context_latent_prequant", &ctx.latent, get(&io, "context_latent_prequant", &iofile)?, F32_TOL)?;
    rec.close("context_encoder_feature", &ctx.feature, get(&io, "context_encoder_feature", &iofile)?, F32_TOL)?;
    rec.exact("context_ids", &wrap(&ctx.codes, soi, eoi, 0), &get(&io, "context_ids", &iofile)?.i(0)?.to_vec1::<i64>()?);

    let dyn_px = get(&io, "dynamic_pixels", &iofile)?.i(0)?;
    let dy = model.encode_dynamic(&dyn_px, &ctx.cond_features)?;
    rec.close("dynamic_latent_prequant", &dy.latent, get(&io, "dynamic_latent_prequant", &iofile)?, F32_TOL)?;
    rec.close("dynamic_encoder_feature", &dy.feature, get(&io, "dynamic_encoder_feature", &iofile)?, F32_TOL)?;
    let t = dy.codes.len();
    rec.exact(
        "dynamic_ids (frames 0..T-1)",
        &wrap(&dy.codes[..t - 1], sod, eod, codebook),
        &get(&io, "dynamic_ids", &iofile)?.i(0)?.to_vec1::<i64>()?,
    );
    rec.exact(
        "dynamic_labels (frames 1..T)",
        &wrap(&dy.codes[1..], sod, eod, codebook),
        &get(&io, "dynamic_labels", &iofile)?.i(0)?.to_vec1::<i64>()?,
    );

    let ctx_ids = get(&io, "context_ids", &iofile)?.i(0)?.to_vec1::<i64>()?;
    let dyn_ids = get(&io, "decode_dynamic_ids", &iofile)?.i(0)?.to_vec1::<i64>()?;
    let ctx_codes = unwrap(&ctx_ids, soi, eoi, 0, codebook);
    let dyn_codes = unwrap(&dyn_ids, sod, eod, codebook, codebook);
    let dec = model.decode_context(&ctx_codes)?;
    rec.close("context_decoder_output", &dec.image, get(&io, "context_decoder_output", &iofile)?, F32_TOL)?;
    let recon = model.reconstruct(&ctx_codes, &dyn_codes)?.unsqueeze(0)?;
    rec.close("reconstruction", &recon, get(&io, "reconstruction", &iofile)?, F32_TOL)?;
    Ok(FixtureReport { kind: "tokenizer".into(), file: json_path.to_path_buf(), checks: rec.checks })
}
