//! `uniworld bench --tokenizer PRESET`: encode and decode time per frame of the MagVIT-v2 at
//! both resolutions (random weights), each op's convolution FLOPs and achieved GFLOP/s against
//! the f32 FMA peak measured in the same run, with the project's conv kernel and with candle's;
//! with `--train`, one training step's forward and backward instead (the trainer's loss).

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::time::Instant;
use uniworld_model::kernels::{self, conv, Kernels};
use uniworld_model::tokenizer::{CompressiveMagvit, MagvitConfig, Parts};
use uniworld_model::train::{seeded_var_builder, tokenizer_loss, TokenizerSample};
use uniworld_model::weights;

/// Median seconds of `reps` runs of `f` (after one warm-up) and the conv FLOPs of one run.
fn timed(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, u64)> {
    let before = conv::flops_so_far();
    f()?;
    let flops = conv::flops_so_far() - before;
    let mut t: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let s = Instant::now();
            f().map(|_| s.elapsed().as_secs_f64())
        })
        .collect::<Result<_>>()?;
    t.sort_by(f64::total_cmp);
    Ok((t[t.len() / 2], flops))
}

/// One row of the table: `op` timed with the project's conv and GroupNorm kernels and with
/// candle's ops, in this run.
fn row(name: &str, reps: usize, peak: Option<f64>, op: &dyn Fn() -> Result<()>) -> Result<String> {
    let before = kernels::switch::current();
    kernels::switch::select(Kernels { conv: true, ..before });
    let on = timed(reps, op);
    kernels::switch::select(Kernels { conv: false, ..before });
    let off = timed(reps, op);
    kernels::switch::select(before);
    let ((t_on, flops), (t_off, _)) = (on?, off?);
    let gflop = flops as f64 / 1e9;
    let floor = peak.map(|p| gflop / p);
    let x_floor = |t: f64| floor.map_or("n/a".into(), |f| format!("x{:.2}", t / f));
    Ok(format!(
        "  {name:<24} | {gflop:8.1} | {} | {:8.2} s {:6.1} GFLOP/s {} | {:8.2} s {} | x{:.2}\n",
        floor.map_or("n/a".into(), |f| format!("{f:7.2} s")),
        t_on,
        gflop / t_on,
        x_floor(t_on),
        t_off,
        x_floor(t_off),
        t_off / t_on
    ))
}

/// The training step's row: forward and backward of the tokenizer stage's loss on one sample
/// (a context pair and two dynamic frames), the parameters as trainable variables.
fn training_row(cfg: &MagvitConfig, reps: usize, peak: Option<f64>) -> Result<String> {
    let dev = Device::Cpu;
    let varmap = candle_nn::VarMap::new();
    let tok = CompressiveMagvit::load(cfg, Parts::Full, seeded_var_builder(&varmap, 7, DType::F32, &dev))?;
    let ((hc, wc), (hd, wd)) = (cfg.context_hw, cfg.dynamic_hw);
    let sample = TokenizerSample {
        context: Tensor::rand(-1f32, 1.0, (2, 3, hc, wc), &dev)?,
        dynamic: Tensor::rand(-1f32, 1.0, (2, 3, hd, wd), &dev)?,
    };
    let step = || -> Result<()> {
        tokenizer_loss(&tok, &sample)?.0.backward()?;
        Ok(())
    };
    row("training step (fwd+bwd)", reps, peak, &step)
}

pub fn run(preset: &str, reps: usize, train: bool) -> Result<String> {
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
    let threads = candle_core::utils::get_num_threads();
    let peak = kernels::simd::fma_peak_gflops(threads);
    let mut out = format!(
        "tokenizer `{preset}`: {} tensors, {:.1} M parameters, built in {:.1} s; median of {reps}; {threads} threads, f32 FMA peak {} (measured)\n",
        expected.len(),
        params as f64 / 1e6,
        t0.elapsed().as_secs_f64(),
        peak.map_or("n/a".into(), |p| format!("{p:.1} GFLOP/s"))
    );
    let header = "  | conv GFLOP | floor at peak | conv kernel: time, GFLOP/s, x floor | candle conv2d: time, x floor | kernel speed-up\n";
    if train {
        out.push_str(&format!("  one sample: 2 context + 2 dynamic frames, loss and gradients{header}"));
        out.push_str(&training_row(&cfg, reps, peak)?);
        return Ok(out);
    }
    let dev = Device::Cpu;
    let (hc, wc) = cfg.context_hw;
    let (hd, wd) = cfg.dynamic_hw;
    let ctx = Tensor::rand(-1f32, 1.0, (2, 3, hc, wc), &dev)?;
    let dynamic = Tensor::rand(-1f32, 1.0, (1, 3, hd, wd), &dev)?;
    let enc = tok.encode_context(&ctx)?;
    let dec = tok.decode_context(&enc.codes)?;
    let codes = tok.encode_dynamic(&dynamic, &enc.cond_features)?.codes;
    let ctx1 = ctx.narrow(0, 0, 1)?;
    type Op<'a> = (String, Box<dyn Fn() -> Result<()> + 'a>);
    let ops: Vec<Op> = vec![
        (format!("encode context {hc}x{wc}"), Box::new(|| Ok(tok.encode_context(&ctx1).map(|_| ())?))),
        (format!("decode context {hc}x{wc}"), Box::new(|| Ok(tok.decode_context(&enc.codes[..1]).map(|_| ())?))),
        (format!("encode dynamic {hd}x{wd}"), Box::new(|| Ok(tok.encode_dynamic(&dynamic, &enc.cond_features).map(|_| ())?))),
        (format!("decode dynamic {hd}x{wd}"), Box::new(|| Ok(tok.decode_dynamic(&codes, &dec.cond_features).map(|_| ())?))),
    ];
    out.push_str(&format!("  per frame (dynamic: conditioned on 2 context frames){header}"));
    for (name, op) in &ops {
        out.push_str(&row(name, reps, peak, op)?);
    }
    Ok(out)
}
