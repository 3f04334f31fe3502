//! `uniworld bench`: prefill / frame-pass / action-pass times of a random-weight model on a
//! synthetic scene per dtype, with the references it is divided by measured in the same run:
//! no KV cache (full recompute), the memory-read floor and the matmul compute floor.

use super::floor::{read_bandwidth_gbs, WeightCount};
use anyhow::Result;
use candle_core::DType;
use std::time::Instant;
use uniworld_model::depth::DepthMode;
use uniworld_model::kernels::{self, Kernels};
use uniworld_model::nn::linear;
use uniworld_model::pipeline::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use uniworld_model::pipeline::load::{self, FrameDecodeChoice};
use uniworld_model::pipeline::prepare::prepare;
use uniworld_model::vla::rollout::{Rollout, RolloutOptions};
use uniworld_model::vla::Config;

/// Per dtype: model build, prefill, every step's frame and action pass, peak RSS; then, measured
/// in the same run, the references each is divided by: a full recompute without the KV cache,
/// a memory-read floor (weights streamed twice per step at the measured read bandwidth, the
/// frame pass's lm_head code rows once) and a
/// compute floor (prefill FLOPs at the measured matmul rate of that dtype).
pub fn run(cfg: &Config, steps: usize, no_cache_steps: usize, dtypes: &[DType], kernel_ab: bool) -> Result<String> {
    let threads = rayon_threads();
    let scene = uniworld_model::world::generate(0);
    let mut codec = FrameCodec::load(&TokenizerChoice::Placeholder, cfg, 0, DecodeContext::Causal)?;
    let prep = prepare(&scene, cfg, &mut codec, DepthMode::Off)?;
    let prefix = prep.sequence.prefix_len();
    let weights = WeightCount::of(cfg)?;
    let bandwidth = read_bandwidth_gbs(threads);
    let fma_peak = uniworld_model::kernels::simd::fma_peak_gflops(threads);
    let mut out = format!(
        "preset {} (hidden {}, {} layers, {:.1} M parameters read per pass, +{:.1} M lm_head code rows per frame pass), {threads} threads; memory read {bandwidth:.1} GB/s; f32 FMA peak {} (measured)\n",
        cfg.name,
        cfg.phi.hidden_size,
        cfg.phi.num_hidden_layers,
        weights.streamed as f64 / 1e6,
        weights.code_head as f64 / 1e6,
        fma_peak.map_or("n/a (no AVX-512)".to_string(), |g| format!("{g:.0} GFLOP/s, all threads at once"))
    );
    for &dtype in dtypes {
        reset_peak_rss();
        // The variants with the tiles or packed weights off read the plain W, kept beside the
        // packed one for them (twice the backbone's weights in memory).
        uniworld_model::nn::linear::keep_plain_weights(kernel_ab);
        let t0 = Instant::now();
        let (model, _) = load::load(cfg, None, 0, dtype)?;
        let build = t0.elapsed().as_secs_f64();
        let full_logits = std::cell::Cell::new(false);
        let measure = |no_cache: bool, n: usize| -> Result<Measured> {
            let t = Instant::now();
            let opts = RolloutOptions { no_cache, full_logits: full_logits.get(), ..Default::default() };
            let mut r = Rollout::prefill(&model, &prep.sequence, &prep.ids, &prep.ego, opts)?;
            let prefill = t.elapsed().as_secs_f64();
            let mut s = Vec::new();
            for _ in 0..n.min(cfg.layout.actions) {
                let o = r.step()?;
                s.push((o.frame_pass.as_secs_f64(), o.action_pass.as_secs_f64()));
            }
            Ok((prefill, s, r.kv_len()))
        };
        let (prefill, cached, kv) = measure(false, steps)?;
        let peak = peak_rss_mib();
        let name = format!("{dtype:?}").to_lowercase();
        let gflops = matmul_gflops(prefix, cfg.phi.hidden_size, cfg.phi.intermediate_size, dtype)?;
        let prefill_floor = weights.prefill_flops(cfg, prefix) / (gflops * 1e9);
        out.push_str(&format!("[{name}] model built in {build:.1} s; peak RSS {peak:.0} MiB; matmul {prefix}x{}x{} {gflops:.1} GFLOP/s (measured, the best of candle's gemm and the model's kernels)\n", cfg.phi.hidden_size, cfg.phi.intermediate_size));
        out.push_str(&format!(
            "[{name}] prefill {prefix} tokens {prefill:.3} s ({:.0} tok/s) = x{:.2} the compute floor {prefill_floor:.3} s\n",
            prefix as f64 / prefill,
            prefill / prefill_floor
        ));
        // Step k's frame pass is the pass that produced frame k (step 1: the prefill).
        let steps_line: Vec<String> = cached
            .iter()
            .enumerate()
            .map(|(i, (f, a))| if i == 0 { format!("{}: -/{a:.4}", i + 1) } else { format!("{}: {f:.4}/{a:.4}", i + 1) })
            .collect();
        out.push_str(&format!("[{name}] per step frame/action pass (s): {}\n", steps_line.join("  ")));
        let (fp, ap) = mean_passes(&cached);
        // A pass reads every streamed weight once, a frame pass the lm_head's code rows too; the
        // 30-row frame pass may be compute-bound instead (its linears, its code logits and its
        // attention over the cache, at the measured 30-row rate).
        let bytes = |params: usize| params as f64 * dtype.size_in_bytes() as f64 / (bandwidth * 1e9);
        // Every pass also reads the KV cache's keys and values (f32 whatever the weights), at
        // least the prefix's: the shortest cache a timed pass attends over.
        let cache = (2 * cfg.phi.num_hidden_layers * prefix * cfg.phi.hidden_size * 4) as f64 / (bandwidth * 1e9);
        let (read, frame_read) = (bytes(weights.streamed) + cache, bytes(weights.streamed + weights.code_head) + cache);
        let frame_flops = weights.pass_flops(cfg, 30, kv, true);
        // The best 30-row rate over the layer's three shapes (fc1's alone ran ~25 % under
        // fc2's on a Zen 3, which made the floor one a frame pass could beat).
        let rate_30 =
            layer_shapes(cfg).into_iter().map(|(k, n)| matmul_gflops(30, k, n, dtype)).try_fold(0f64, |best, r| r.map(|r| best.max(r)))?;
        let frame_compute = frame_flops / (rate_30 * 1e9);
        let step_floor = frame_compute.max(frame_read) + read;
        out.push_str(&format!(
            "[{name}] KV cache: frame pass (30 tok) {fp:.4} s, action pass (3 tok) {ap:.4} s, step {:.4} s ({:.0} tok/s) = x{:.2} the step floor {step_floor:.4} s (frame pass max(compute {frame_compute:.4}, read {frame_read:.4}) + action pass read {read:.4}; reads include the KV cache at the prefix's {prefix} tokens, {cache:.4} s); final KV {kv}\n",
            fp + ap,
            33.0 / (fp + ap),
            (fp + ap) / step_floor
        ));
        // Issue 8's own floor: the frame pass's FLOPs at the large-gemm rate (here the prefill
        // shape's, measured above), which no 30-row product reaches, plus the reads.
        let gemm_floor = (frame_flops / (gflops * 1e9)).max(frame_read) + read;
        out.push_str(&format!(
            "[{name}] at the prefill shape's gemm rate: step >= {gemm_floor:.4} s (measured x{:.2})\n",
            (fp + ap) / gemm_floor
        ));
        if let (DType::F32, Some(peak)) = (dtype, fma_peak) {
            // What no f32 kernel can beat here: every FLOP at the FMA peak, every byte at the
            // measured read bandwidth.
            let (prefill_ceiling, frame_ceiling) = (weights.prefill_flops(cfg, prefix) / (peak * 1e9), frame_flops / (peak * 1e9));
            let step_ceiling = frame_ceiling.max(frame_read) + read;
            out.push_str(&format!(
                "[{name}] at the FMA peak: prefill >= {prefill_ceiling:.3} s (measured x{:.2}), step >= {step_ceiling:.4} s (frame pass max({frame_ceiling:.4}, read) + read; measured x{:.2})\n",
                prefill / prefill_ceiling,
                (fp + ap) / step_ceiling
            ));
        }
        if kernel_ab {
            // The same rollout with the prefill's tiles off, with the AMX path off (bf16 on the
            // AVX-512 kernel up to its row limit), with the dot form only (on AVX2), with candle's attention instead of
            // the fused kernel, with the lm_head over the whole vocabulary, with the scalar gelu,
            // then on candle alone.
            let on = Variant { kernels: Kernels::ALL, code_logits: true };
            let mut variants = Vec::new();
            // The tiles take f32 prefills, and bf16 ones where AMX does not (on AVX-512).
            let amx_bf16 = dtype == DType::BF16 && uniworld_model::kernels::amx::available();
            if uniworld_model::kernels::large_m::runs_here() && dtype == DType::F32 {
                variants.push((
                    "weights packed at load off (the plain W: the small-m kernel for a step's rows, the tiles packing W per call for the prefill's)",
                    Variant { kernels: Kernels { packed: false, ..Kernels::ALL }, ..on },
                ));
            }
            if uniworld_model::kernels::large_m::runs_here() && !amx_bf16 {
                variants.push((
                    "large-m tiles off (the prefill's products on candle's gemm; bf16 on its f32 gemm over widened copies)",
                    Variant { kernels: Kernels { large_m: false, ..Kernels::ALL }, ..on },
                ));
            }
            if dtype == DType::BF16 && uniworld_model::kernels::amx::available() {
                variants.push((
                    "AMX off (AVX-512 small-m kernel, candle beyond it)",
                    Variant { kernels: Kernels { amx: false, ..Kernels::ALL }, ..on },
                ));
            }
            if uniworld_model::kernels::small_m::broadcast_form_for(30, dtype) {
                variants.push((
                    "broadcast form off (the small-m kernel's dot form at every row count)",
                    Variant { kernels: Kernels { broadcast: false, ..Kernels::ALL }, ..on },
                ));
            }
            if dtype == DType::BF16 && !uniworld_model::kernels::amx::available() {
                variants.push((
                    "widened gemm off (the prefill's bf16 products on candle's bf16 gemm)",
                    Variant { kernels: Kernels { widened_gemm: false, ..Kernels::ALL }, ..on },
                ));
            }
            variants.push((
                "fused attention off (candle's matmuls and softmax)",
                Variant { kernels: Kernels { attention: false, ..Kernels::ALL }, ..on },
            ));
            variants
                .push(("full lm_head (frame passes' logits over the whole vocabulary, as upstream)", Variant { code_logits: false, ..on }));
            variants.push((
                "vector gelu off (scalar tanh: candle's gelu beyond the small-m kernel)",
                Variant { kernels: Kernels { vector_gelu: false, ..Kernels::ALL }, ..on },
            ));
            variants.push((
                "candle only (small-m kernel, large-m tiles and packed weights, AMX, widened gemm, fused attention and vector gelu off, full lm_head)",
                Variant { kernels: Kernels::NONE, code_logits: false },
            ));
            let mut measured = Vec::new();
            for (label, variant) in variants {
                variant.set();
                full_logits.set(!variant.code_logits);
                let other = measure(false, steps);
                on.set();
                full_logits.set(false);
                let (o_prefill, o_steps, _) = other?;
                measured.push((label, o_prefill, mean_passes(&o_steps)));
            }
            // A-B-A: the default path once more, so the box's drift (and the first rollout's
            // page faults) shows and every ratio is against the mean of the two default runs.
            let (again_prefill, again_steps, _) = measure(false, steps)?;
            let (again_fp, again_ap) = mean_passes(&again_steps);
            out.push_str(&format!(
                "[{name}] default path again after the variants: prefill {again_prefill:.3} s, frame pass {again_fp:.4} s, action pass {again_ap:.4} s, step {:.4} s (x{:.2} / x{:.2} the first run's prefill / step); ratios below are against the mean of the two\n",
                again_fp + again_ap,
                again_prefill / prefill,
                (again_fp + again_ap) / (fp + ap)
            ));
            let (m_prefill, m_fp, m_ap) = ((prefill + again_prefill) / 2.0, (fp + again_fp) / 2.0, (ap + again_ap) / 2.0);
            for (label, o_prefill, (o_fp, o_ap)) in measured {
                out.push_str(&format!(
                    "[{name}] {label}: prefill {o_prefill:.3} s, frame pass {o_fp:.4} s, action pass {o_ap:.4} s, step {:.4} s -> the default path x{:.2} prefill, x{:.2} frame, x{:.2} action, x{:.2} step\n",
                    o_fp + o_ap,
                    o_prefill / m_prefill,
                    o_fp / m_fp,
                    o_ap / m_ap,
                    (o_fp + o_ap) / (m_fp + m_ap)
                ));
            }
        }
        if no_cache_steps > 0 {
            let (f_fp, f_ap) = mean_passes(&measure(true, no_cache_steps + 1)?.1);
            out.push_str(&format!(
                "[{name}] no cache: frame pass {f_fp:.4} s, action pass {f_ap:.4} s, step {:.4} s -> KV cache speed-up x{:.1} per step\n",
                f_fp + f_ap,
                (f_fp + f_ap) / (fp + ap)
            ));
        }
    }
    Ok(out)
}

/// One `--kernel-ab` variant: the kernels it runs, and whether frame passes compute only the
/// image-code logits (a rollout option, not a kernel).
#[derive(Clone, Copy)]
struct Variant {
    kernels: Kernels,
    code_logits: bool,
}

impl Variant {
    fn set(self) {
        kernels::switch::select(self.kernels);
    }
}

/// A timed rollout: prefill seconds, (frame pass, action pass) seconds per step, KV length.
type Measured = (f64, Vec<(f64, f64)>, usize);

/// Best seconds of a product over repetitions.
type Timer<'a> = &'a dyn Fn(&dyn Fn() -> Result<candle_core::Tensor>) -> Result<f64>;

/// Mean frame-pass and action-pass seconds of timed steps; step 1's frame pass is the prefill's,
/// so frame passes count from step 2.
fn mean_passes(steps: &[(f64, f64)]) -> (f64, f64) {
    let frames: Vec<f64> = steps.iter().skip(1).map(|s| s.0).collect();
    let frame = frames.iter().sum::<f64>() / frames.len().max(1) as f64;
    let action = steps.iter().map(|s| s.1).sum::<f64>() / steps.len().max(1) as f64;
    (frame, action)
}

/// The backbone's linear shapes at step-loop row counts and the prefill's: candle's gemm, the
/// small-M kernel (AVX-512 or AVX2; `dot`: its dot form where it took the broadcast form) and (bf16, where the CPU has it) the AMX path, per dtype, best of
/// `reps` each, and which one the model uses there.
pub fn matmul_kernels(cfg: &Config, dtypes: &[DType], reps: usize) -> Result<String> {
    use candle_core::{Device, Tensor};
    use uniworld_model::kernels::{amx, small_m};

    let scene = uniworld_model::world::generate(0);
    let mut codec = FrameCodec::load(&TokenizerChoice::Placeholder, cfg, 0, DecodeContext::Causal)?;
    let prefill_rows = prepare(&scene, cfg, &mut codec, DepthMode::Off)?.sequence.prefix_len();
    let mut out = format!(
        "preset {} linears, {} threads; GFLOP/s best of {reps}; small-m kernel {}; AMX {}\n",
        cfg.name,
        rayon_threads(),
        small_m::kernel_isa(),
        if amx::available() { "available" } else { "not available" }
    );
    out.push_str(&format!(
        "{:<6} {:>5} {:>12} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9}  model uses\n",
        "dtype", "rows", "in x out", "candle", "small-m", "dot", "amx", "f32-gemm", "large-m", "packed", "best/cnd"
    ));
    let best = |f: &dyn Fn() -> Result<Tensor>| -> Result<f64> {
        f()?;
        let mut t = f64::MAX;
        for _ in 0..reps.max(1) {
            let s = Instant::now();
            std::hint::black_box(f()?);
            t = t.min(s.elapsed().as_secs_f64());
        }
        Ok(t)
    };
    let has_amx = amx::available();
    let frame_rows = 30;
    for &dtype in dtypes {
        // Seconds at a frame pass's 30 rows per shape: (the model's path, the dot form).
        let mut at_frame: Vec<((usize, usize), f64, Option<f64>)> = Vec::new();
        for (k, n) in layer_shapes(cfg) {
            let w = Tensor::randn(0f32, 0.02, (n, k), &Device::Cpu)?.to_dtype(dtype)?;
            // W packed at load, as the backbone's layers hold it where they pack (every row
            // count then takes it).
            let packed = uniworld_model::kernels::large_m::PackedLinear::pack(&w, None)?;
            for m in [1usize, 3, 8, 16, 30, 32, prefill_rows] {
                let x = Tensor::randn(0f32, 1.0, (m, k), &Device::Cpu)?.to_dtype(dtype)?;
                let flops = 2.0 * (m * k * n) as f64;
                let gemm = best(&|| Ok(x.matmul(&w.t()?)?))?;
                // Each kernel forced whatever the row count, to show where it stops paying.
                kernels::switch::select(Kernels { amx: false, ..Kernels::ALL });
                let avx = if small_m::kernel_is_fast() { Some(best(&|| Ok(small_m::force_matmul_t(&x, &w)?))?) } else { None };
                // The dot form, where the kernel took the broadcast form.
                let broadcasts = small_m::broadcast_form_for(m, dtype);
                kernels::switch::select(Kernels { amx: false, broadcast: false, ..Kernels::ALL });
                let dot = if broadcasts { Some(best(&|| Ok(small_m::force_matmul_t(&x, &w)?))?) } else { None };
                kernels::switch::select(Kernels::ALL);
                let tiles = if has_amx && dtype == DType::BF16 && amx::supports(k) {
                    Some(best(&|| Ok(small_m::force_matmul_t(&x, &w)?))?)
                } else {
                    None
                };
                // bf16 beyond the kernel's rows: candle's f32 gemm over widened copies.
                let widened = linear::widens(&x, &w)?;
                let wide = if widened { Some(best(&|| Ok(linear::widened_linear(&x, &w, None, false)?))?) } else { None };
                // The prefill's rows: the register tiles (`large_m`).
                let large = uniworld_model::kernels::large_m::applies(&x, &w)?;
                let lm = if large { Some(best(&|| Ok(uniworld_model::kernels::large_m::linear(&x, &w, None, false)?))?) } else { None };
                let at_load = packed.as_ref().map(|p| best(&|| Ok(p.forward(&x, false)?))).transpose()?;
                let used = match linear::takes(&x, &w)? {
                    _ if at_load.is_some() => "tiles, W packed at load",
                    true if tiles.is_some() => "amx",
                    true => "small-m",
                    false if large => "large-m tiles",
                    false if widened => "f32-gemm (widened)",
                    false => "candle",
                };
                let rate = |t: Option<f64>| t.map(|t| format!("{:.1}", flops / t / 1e9)).unwrap_or_else(|| "-".into());
                let fastest = [avx, tiles, wide, lm, at_load].into_iter().flatten().fold(gemm, f64::min);
                let used = if used == "small-m" && broadcasts { "small-m broadcast" } else { used };
                if m == frame_rows {
                    at_frame.push(((k, n), fastest, dot));
                }
                out.push_str(&format!(
                    "{:<6} {m:>5} {:>12} {:>8.1} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9}  {used}\n",
                    format!("{dtype:?}").to_lowercase(),
                    format!("{k}x{n}"),
                    flops / gemm / 1e9,
                    rate(avx),
                    rate(dot),
                    rate(tiles),
                    rate(wide),
                    rate(lm),
                    rate(at_load),
                    format!("x{:.2}", gemm / fastest)
                ));
            }
        }
        out.push_str(&frame_pass_linears(cfg, dtype, &at_frame, frame_rows, &best)?);
    }
    Ok(out)
}

/// A frame pass's linears from the per-shape times at its rows (each shape's best of the reps,
/// the variants timed back to back, so the box's drift between rollouts does not enter): every
/// layer's q, k, v, dense, fc1 and fc2, in the model's path and in the dot form only; then the
/// lm_head over the image codes (what the rollout computes) against all its rows (upstream).
fn frame_pass_linears(
    cfg: &Config,
    dtype: DType,
    at_frame: &[((usize, usize), f64, Option<f64>)],
    rows: usize,
    best: Timer,
) -> Result<String> {
    use candle_core::{Device, Tensor};
    let (h, i) = (cfg.phi.hidden_size, cfg.phi.intermediate_size);
    let per_layer = |shape: (usize, usize)| match shape {
        s if s == (h, h) => 4.0,
        s if s == (h, i) || s == (i, h) => 1.0,
        _ => 0.0,
    };
    let layers = cfg.phi.num_hidden_layers as f64;
    let model_path: f64 = at_frame.iter().map(|(s, t, _)| per_layer(*s) * t).sum::<f64>() * layers;
    let dot_path: f64 = at_frame.iter().map(|(s, t, d)| per_layer(*s) * d.unwrap_or(*t)).sum::<f64>() * layers;
    let name = format!("{dtype:?}").to_lowercase();
    let mut out = format!("[{name}] a frame pass's layer linears at {rows} rows (sum of the best times above): {:.1} ms", model_path * 1e3);
    if at_frame.iter().any(|(_, _, d)| d.is_some()) {
        out.push_str(&format!(", dot form only {:.1} ms (the broadcast form buys x{:.2})", dot_path * 1e3, dot_path / model_path));
    }
    let range = cfg.tokens().generation_range();
    let lm_head = uniworld_model::nn::linear(
        h,
        cfg.total_vocab(),
        candle_nn::VarBuilder::from_tensors(
            [
                ("weight".to_string(), Tensor::randn(0f32, 0.02, (cfg.total_vocab(), h), &Device::Cpu)?.to_dtype(dtype)?),
                ("bias".to_string(), Tensor::zeros(cfg.total_vocab(), dtype, &Device::Cpu)?),
            ]
            .into_iter()
            .collect(),
            dtype,
            &Device::Cpu,
        ),
    )?;
    let x = Tensor::randn(0f32, 1.0, (1, rows, h), &Device::Cpu)?.to_dtype(dtype)?;
    let codes = best(&|| Ok(lm_head.forward_columns(&x, range.start as usize..range.end as usize)?))?;
    let full = best(&|| Ok(candle_core::Module::forward(&lm_head, &x)?))?;
    out.push_str(&format!(
        "; lm_head over the {} image codes {:.1} ms vs all {} rows {:.1} ms (x{:.2})\n",
        range.end - range.start,
        codes * 1e3,
        cfg.total_vocab(),
        full * 1e3,
        full / codes
    ));
    Ok(out)
}

/// (in, out) of a decoder layer's linear shapes: q, k, v and dense; fc1; fc2.
fn layer_shapes(cfg: &Config) -> [(usize, usize); 3] {
    let (h, i) = (cfg.phi.hidden_size, cfg.phi.intermediate_size);
    [(h, h), (h, i), (i, h)]
}

/// The best of the model's matmul paths at (m, k) · (k, n) in `dtype`, in GFLOP/s, best of 3
/// each: candle's gemm, the small-M / AMX kernel where it takes the shape (for bf16 on an AMX
/// CPU it does at any row count), the register tiles where they take it (the prefill's rows;
/// at any row count over W packed at load, as the backbone holds it where it packs),
/// and the widened f32 gemm where bf16 takes it.
fn matmul_gflops(m: usize, k: usize, n: usize, dtype: DType) -> Result<f64> {
    use uniworld_model::kernels::small_m;
    let dev = candle_core::Device::Cpu;
    let a = candle_core::Tensor::randn(0f32, 1.0, (m, k), &dev)?.to_dtype(dtype)?;
    let w = candle_core::Tensor::randn(0f32, 1.0, (n, k), &dev)?.to_dtype(dtype)?;
    let wt = w.t()?.contiguous()?;
    let (kernel, widened) = (linear::takes(&a, &w)?, linear::widens(&a, &w)?);
    let tiles = uniworld_model::kernels::large_m::applies(&a, &w)?;
    // What a backbone layer holds where it packs its W at load (any row count takes it).
    let packed = uniworld_model::kernels::large_m::PackedLinear::pack(&w, None)?;
    let mut best = 0f64;
    let mut time = |f: &dyn Fn() -> Result<candle_core::Tensor>| -> Result<()> {
        let t = Instant::now();
        std::hint::black_box(f()?);
        best = best.max(2.0 * (m * k * n) as f64 / t.elapsed().as_secs_f64() / 1e9);
        Ok(())
    };
    for _ in 0..3 {
        time(&|| Ok(a.matmul(&wt)?))?;
        if kernel {
            time(&|| Ok(small_m::force_matmul_t(&a, &w)?))?;
        }
        if widened {
            time(&|| Ok(linear::widened_linear(&a, &w, None, false)?))?;
        }
        if tiles {
            time(&|| Ok(uniworld_model::kernels::large_m::linear(&a, &w, None, false)?))?;
        }
        if let Some(p) = &packed {
            time(&|| Ok(p.forward(&a, false)?))?;
        }
    }
    Ok(best)
}

/// Resets the kernel's peak-RSS mark of this process (Linux; elsewhere a no-op).
pub fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// VmHWM of this process in MiB (NaN where /proc is unavailable).
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok()))
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

pub fn rayon_threads() -> usize {
    candle_core::utils::get_num_threads()
}

/// Recorder overhead: the same demo rollout with and without recording, alternated `reps`
/// times in one run; medians, their ratio, and `.rrd` bytes per step. Beside the wall-clock
/// ratio (noisy on a shared box), the recorder's CPU cost: the whole session's process CPU with
/// minus without recording, against the rollout's CPU without — an upper bound on what it can
/// take from the model when the cores are busy, and steadier than wall time.
pub fn recording_overhead(cfg: &Config, reps: usize) -> Result<String> {
    use crate::record::session::{self, BranchSpec, Pace, SessionSpec};
    let scene = std::sync::Arc::new(uniworld_model::world::generate(0));
    let dir = std::env::temp_dir().join(format!("uniworld-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let once = |record: bool, i: usize| -> Result<session::SessionResult> {
        session::run(SessionSpec {
            scene: scene.clone(),
            config: cfg.clone(),
            prompts: None,
            seed: 0,
            out: dir.join(format!("run{i}.rrd")),
            force: true,
            pace: Pace::Run,
            record,
            scene_source: "bench".into(),
            tokenizer: TokenizerChoice::Placeholder,
            decode: DecodeContext::Causal,
            frame_decode: FrameDecodeChoice::Argmax,
            branches: vec![BranchSpec::default()],
            live: Default::default(),
            progress: false,
        })
    };
    let (mut with, mut without, mut bytes) = (Vec::new(), Vec::new(), Vec::new());
    let (mut cpu_with, mut cpu_without, mut rollout_cpu) = (Vec::new(), Vec::new(), Vec::new());
    let cpu = session::process_cpu_seconds;
    for i in 0..reps.max(1) {
        let c = cpu();
        let r = once(false, i)?;
        cpu_without.push(cpu() - c);
        without.push(r.rollout_seconds);
        rollout_cpu.push(r.rollout_cpu_seconds);
        let c = cpu();
        let r = once(true, i)?;
        cpu_with.push(cpu() - c);
        with.push(r.rollout_seconds);
        bytes.push(r.bytes as f64 / r.steps.max(1) as f64);
    }
    let _ = std::fs::remove_dir_all(&dir);
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (a, b, per_step) = (med(&mut without), med(&mut with), med(&mut bytes));
    let (recorder_cpu, model_cpu) = (med(&mut cpu_with) - med(&mut cpu_without), med(&mut rollout_cpu));
    Ok(format!(
        "recording overhead, preset {}, median of {reps}: rollout {a:.3} s without recording, {b:.3} s with -> x{:.3} ({:+.1} %); {:.0} KiB per step, {:.2} MB per 8-step rollout\n\
         recorder CPU: {:.0} ms per session (process CPU with recording minus without) = {:.1} % of the rollout's {:.0} ms of CPU\n",
        cfg.name,
        b / a,
        (b / a - 1.0) * 100.0,
        per_step / 1024.0,
        per_step * 8.0 / 1e6,
        recorder_cpu * 1e3,
        recorder_cpu / model_cpu * 100.0,
        model_cpu * 1e3
    ))
}
