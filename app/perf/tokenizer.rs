//! `uniworld bench --tokenizer PRESET`: encode and decode time per frame of the MagVIT-v2 at
//! both resolutions (random weights), each op's convolution FLOPs and achieved GFLOP/s against
//! the f32 FMA peak measured in the same run, with the project's conv kernels (their product on
//! the register tiles, and on the gemm crate) and with candle's ops, and where the time went by
//! layer kind (`profile`); with `--train`, one training step's forward and backward instead (the trainer's loss).

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::time::Instant;
use uniworld_model::kernels::{self, conv, Kernels};
use uniworld_model::profile::{self, Profile};
use uniworld_model::tokenizer::{CompressiveMagvit, MagvitConfig, Parts};
use uniworld_model::train::{seeded_var_builder, tokenizer_loss, TokenizerSample, TrainConfig};
use uniworld_model::weights;

/// One timed run: its seconds, the f32 FMA peak probed just before it (GFLOP/s; `None`
/// without a vector ISA) and where its time went.
struct Run {
    seconds: f64,
    peak: Option<f64>,
    profile: Profile,
}

impl Run {
    /// The run's multiple of its floor (`flops` at its own peak).
    fn x_floor(&self, flops: u64) -> Option<f64> {
        self.peak.map(|p| x_floor(self.seconds, flops, p))
    }
}

/// `seconds` over the floor of `flops` at `peak` GFLOP/s.
fn x_floor(seconds: f64, flops: u64, peak: f64) -> f64 {
    seconds / (flops as f64 / 1e9 / peak)
}

/// `reps` runs of `f` after one warm-up, each right after an FMA peak probe on `threads`
/// threads (~50 ms), so that each run is held to what the box gave at that moment: a shared
/// box's peak drifts by a third and more from one minute to the next. Returns the median run
/// by its ratio to its floor (by time where there is no probe), the conv FLOPs of one run and
/// every probe.
fn timed(reps: usize, threads: usize, mut f: impl FnMut() -> Result<()>) -> Result<(Run, u64, Vec<f64>)> {
    let before = conv::flops_so_far();
    f()?;
    let flops = conv::flops_so_far() - before;
    let mut runs: Vec<Run> = (0..reps.max(1))
        .map(|_| {
            let peak = kernels::simd::fma_peak_gflops(threads);
            let s = Instant::now();
            let (r, profile) = profile::collect(&mut f);
            r.map(|_| Run { seconds: s.elapsed().as_secs_f64(), peak, profile })
        })
        .collect::<Result<_>>()?;
    let probes = runs.iter().filter_map(|r| r.peak).collect();
    runs.sort_by(|a, b| a.x_floor(flops).unwrap_or(a.seconds).total_cmp(&b.x_floor(flops).unwrap_or(b.seconds)));
    let median = runs.swap_remove(runs.len() / 2);
    Ok((median, flops, probes))
}

/// Where one run's `total` seconds went, by layer kind: calls, time, share, and for the
/// convolutions their GFLOP/s and ratio to the floor at `peak`; what no layer timed is `rest`.
fn breakdown(p: &Profile, total: f64, peak: Option<f64>, rest: &str) -> String {
    let mut parts = p.parts.clone();
    parts.sort_by_key(|(part, _)| *part);
    let line = |label: &str, calls: String, s: f64, rate: String| {
        format!("    {label:<36} {calls:>9} {s:8.3} s {:5.1} %  {rate}\n", 100.0 * s / total)
    };
    let mut out: String = parts
        .iter()
        .map(|(part, e)| {
            let rate = if e.flops == 0 {
                String::new()
            } else {
                let gflop = e.flops as f64 / 1e9;
                let ratio = peak.map_or(String::new(), |pk| format!(" x{:.2}", x_floor(e.seconds, e.flops, pk)));
                format!("{gflop:8.1} GFLOP {:6.1} GFLOP/s{ratio}", gflop / e.seconds)
            };
            line(part.label(), format!("{} calls", e.calls), e.seconds, rate)
        })
        .collect();
    out.push_str(&line(rest, String::new(), (total - p.seconds()).max(0.0), String::new()));
    out
}

/// One row of the table: `op` timed in this run with the project's conv and GroupNorm kernels
/// (the conv's product on its register tiles), with the same kernels but the product on the
/// gemm crate, and with candle's ops, each run against the peak probed just before it; beneath
/// it, where the first path's run went. Also returns the row's peak probes and the first path's
/// run as (seconds, conv FLOPs).
fn row(name: &str, reps: usize, threads: usize, rest: &str, op: &dyn Fn() -> Result<()>) -> Result<(String, Vec<f64>, (f64, u64))> {
    let before = kernels::switch::current();
    let time = |conv: bool, conv_tiles: bool| {
        kernels::switch::select(Kernels { conv, conv_tiles, ..before });
        timed(reps, threads, op)
    };
    let (tiles, gemm, candle) = (time(true, true), time(true, false), time(false, false));
    kernels::switch::select(before);
    let ((tiles, flops, mut probes), (gemm, _, p_gemm), (candle, _, p_candle)) = (tiles?, gemm?, candle?);
    probes.extend(p_gemm.into_iter().chain(p_candle));
    // Where the CPU has AMX: the same kernels with bf16 operands on the tile unit.
    let bf16 = if kernels::amx::available() {
        conv::set_bf16(true);
        let t = timed(reps, threads, op);
        conv::set_bf16(false);
        let t = t?.0.seconds;
        format!(" | {t:8.2} s x{:.2}", tiles.seconds / t)
    } else {
        " | n/a (no AMX)".into()
    };
    let gflop = flops as f64 / 1e9;
    let x_floor = |r: &Run| r.x_floor(flops).map_or("n/a".into(), |x| format!("x{x:.2}"));
    let text = format!(
        "  {name:<24} | {gflop:8.1} | {} | {:8.2} s {:6.1} GFLOP/s {} | {:8.2} s {} | {:8.2} s {} | x{:.2} / x{:.2}{bf16}\n{}",
        tiles.peak.map_or("n/a".into(), |p| format!("{:7.2} s at {p:5.1}", gflop / p)),
        tiles.seconds,
        gflop / tiles.seconds,
        x_floor(&tiles),
        gemm.seconds,
        x_floor(&gemm),
        candle.seconds,
        x_floor(&candle),
        gemm.seconds / tiles.seconds,
        candle.seconds / tiles.seconds,
        breakdown(&tiles.profile, tiles.seconds, tiles.peak, rest)
    );
    Ok((text, probes, (tiles.seconds, flops)))
}

/// The training step's row: forward and backward of the tokenizer stage's loss on one sample
/// (a context pair and two dynamic frames), the parameters as trainable variables.
fn training_row(cfg: &MagvitConfig, reps: usize, threads: usize) -> Result<(String, Vec<f64>)> {
    let dev = Device::Cpu;
    let varmap = candle_nn::VarMap::new();
    let tok = CompressiveMagvit::load(cfg, Parts::Full, seeded_var_builder(&varmap, 7, DType::F32, &dev))?;
    let ((hc, wc), (hd, wd)) = (cfg.context_hw, cfg.dynamic_hw);
    let sample = TokenizerSample {
        context: Tensor::rand(-1f32, 1.0, (2, 3, hc, wc), &dev)?,
        dynamic: Tensor::rand(-1f32, 1.0, (2, 3, hd, wd), &dev)?,
    };
    let step = || -> Result<()> {
        tokenizer_loss(&tok, &sample, &TrainConfig::default())?.total.backward()?;
        Ok(())
    };
    let (text, probes, _) = row("training step (fwd+bwd)", reps, threads, "other (elementwise ops, the whole backward)", &step)?;
    Ok((text, probes))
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
        "tokenizer `{preset}`: {} tensors, {:.1} M parameters, built in {:.1} s; median of {reps}; {threads} threads, f32 FMA peak {} (measured at the start)\n",
        expected.len(),
        params as f64 / 1e6,
        t0.elapsed().as_secs_f64(),
        peak.map_or("n/a".into(), |p| format!("{p:.1} GFLOP/s"))
    );
    let header = "  | conv GFLOP | floor at the peak probed before the run (GFLOP/s) | kernels: time, GFLOP/s, x floor | product on gemm: time, x floor | candle's ops: time, x floor | speed-up vs gemm / candle | bf16 convs on AMX: time, speed-up vs kernels\n";
    if train {
        out.push_str(&format!("  one sample: 2 context + 2 dynamic frames, loss and gradients{header}"));
        let (text, probes) = training_row(&cfg, reps, threads)?;
        out.push_str(&text);
        out.push_str(&probe_range(&probes));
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
    let (mut probes, mut kernel_runs) = (Vec::new(), Vec::new());
    for (name, op) in &ops {
        let (text, p, run) = row(name, reps, threads, "other (elementwise, reshapes, copies)", op)?;
        out.push_str(&text);
        probes.extend(p);
        kernel_runs.push((name.as_str(), run));
    }
    out.push_str(&probe_range(&probes));
    out.push_str(&at_highest_probe(&kernel_runs, &probes));
    if kernels::amx::available() {
        out.push_str(&bf16_agreement(&tok, &ctx1, &dynamic, &enc, &dec.cond_features)?);
    }
    Ok(out)
}

/// The spread of the peak probes taken before the runs: how much the box drifted meanwhile.
fn probe_range(probes: &[f64]) -> String {
    let (lo, hi) = probes.iter().fold((f64::INFINITY, 0f64), |(lo, hi), &p| (lo.min(p), hi.max(p)));
    if probes.is_empty() {
        String::new()
    } else {
        format!(
            "  f32 FMA peak probed before each of the {} runs: {lo:.1} to {hi:.1} GFLOP/s (each run's floor at its own probe)\n",
            probes.len()
        )
    }
}

/// The kernels' runs (op, (seconds, conv FLOPs)) held to the highest probe of the whole run
/// rather than each to its own: on a box whose speed swings (a probe taken at a slow moment
/// makes its run look close to the floor), the ratio had the box stayed at its fastest.
fn at_highest_probe(runs: &[(&str, (f64, u64))], probes: &[f64]) -> String {
    let Some(best) = probes.iter().copied().reduce(f64::max) else { return String::new() };
    let ratios: Vec<String> = runs.iter().map(|(op, (s, flops))| format!("{op} x{:.2}", x_floor(*s, *flops, best))).collect();
    format!("  the kernels held to the highest probe ({best:.1} GFLOP/s): {}\n", ratios.join(", "))
}

/// How far bf16 convolutions move the results from f32's (random weights): codes equal, and
/// the decoded frames' PSNR against the f32 decode (pixels in [-1, 1]).
fn bf16_agreement(
    tok: &CompressiveMagvit,
    ctx1: &Tensor,
    dynamic: &Tensor,
    enc: &uniworld_model::tokenizer::magvit::ContextEncoding,
    dec_cond: &[Tensor],
) -> Result<String> {
    let run = |bf16: bool| -> Result<(Vec<u32>, Vec<u32>, Tensor, Tensor)> {
        conv::set_bf16(bf16);
        let c = tok.encode_context(ctx1)?.codes.concat();
        let dyn_codes = tok.encode_dynamic(dynamic, &enc.cond_features)?.codes;
        let image = tok.decode_context(&enc.codes[..1])?.image;
        let dyn_image = tok.decode_dynamic(&dyn_codes, dec_cond)?;
        Ok((c, dyn_codes.concat(), image, dyn_image))
    };
    let (f32_run, bf16_run) = (run(false), run(true));
    conv::set_bf16(false);
    let ((c32, d32, i32, j32), (c16, d16, i16, j16)) = (f32_run?, bf16_run?);
    let same = |a: &[u32], b: &[u32]| a.iter().zip(b).filter(|(x, y)| x == y).count();
    let psnr = |a: &Tensor, b: &Tensor| -> Result<f64> {
        let mse = (a - b)?.sqr()?.mean_all()?.to_scalar::<f32>()? as f64;
        Ok(10.0 * (4.0 / mse.max(1e-20)).log10())
    };
    Ok(format!(
        "  bf16 convs vs f32 (random weights): context codes equal {} of {}, dynamic {} of {}; decoded frame PSNR vs the f32 decode: context {:.1} dB, dynamic {:.1} dB (dynamic from each run's own codes)\n",
        same(&c32, &c16),
        c32.len(),
        same(&d32, &d16),
        d32.len(),
        psnr(&i32, &i16)?,
        psnr(&j32, &j16)?
    ))
}
