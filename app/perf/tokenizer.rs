//! `uniworld bench --tokenizer PRESET`: encode and decode time per frame of the MagVIT-v2 at
//! both resolutions (random weights), and the depth path's CDE + fusion, in one run.

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::time::Instant;
use uniworld_model::tokenizer::{CompressiveMagvit, MagvitConfig, Parts};
use uniworld_model::weights;

/// Median seconds of `reps` runs of `f` (after one warm-up).
fn median(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f().map(|_| s.elapsed().as_secs_f64())
        })
        .collect::<Result<_>>()?;
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

pub fn run(preset: &str, reps: usize) -> Result<String> {
    let cfg = MagvitConfig::preset(preset)
        .ok_or_else(|| anyhow::anyhow!("unknown tokenizer preset `{preset}` (known: {:?})", MagvitConfig::PRESETS))?;
    let t0 = Instant::now();
    let expected = weights::probe(|vb| CompressiveMagvit::load(&cfg, Parts::Full, vb))?;
    let params: usize = expected.iter().map(|e| e.shape.iter().product::<usize>()).sum();
    let tok = CompressiveMagvit::load(
        &cfg,
        Parts::Full,
        VarBuilder::from_tensors(weights::random_tensors(&expected, 7)?, DType::F32, &Device::Cpu),
    )?;
    let mut out = format!(
        "tokenizer `{preset}`: {} tensors, {:.1} M parameters, built in {:.1} s; median of {reps}\n",
        expected.len(),
        params as f64 / 1e6,
        t0.elapsed().as_secs_f64()
    );
    let dev = Device::Cpu;
    let (hc, wc) = cfg.context_hw;
    let (hd, wd) = cfg.dynamic_hw;
    let ctx = Tensor::rand(-1f32, 1.0, (2, 3, hc, wc), &dev)?;
    let dynamic = Tensor::rand(-1f32, 1.0, (1, 3, hd, wd), &dev)?;
    let enc = tok.encode_context(&ctx)?;
    let t_ctx = median(reps, || Ok(tok.encode_context(&ctx.narrow(0, 0, 1)?).map(|_| ())?))?;
    let t_dyn = median(reps, || Ok(tok.encode_dynamic(&dynamic, &enc.cond_features).map(|_| ())?))?;
    let dec = tok.decode_context(&enc.codes)?;
    let t_dctx = median(reps, || Ok(tok.decode_context(&enc.codes[..1]).map(|_| ())?))?;
    let codes = tok.encode_dynamic(&dynamic, &enc.cond_features)?.codes;
    let t_ddyn = median(reps, || Ok(tok.decode_dynamic(&codes, &dec.cond_features).map(|_| ())?))?;
    out.push_str(&format!("  encode context {hc}x{wc}: {:8.1} ms/frame   decode: {:8.1} ms/frame\n", t_ctx * 1e3, t_dctx * 1e3));
    out.push_str(&format!(
        "  encode dynamic {hd}x{wd}: {:8.1} ms/frame   decode: {:8.1} ms/frame (conditioned on 2 context frames)\n",
        t_dyn * 1e3,
        t_ddyn * 1e3
    ));
    Ok(out)
}
