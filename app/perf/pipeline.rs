//! `uniworld bench --pipeline`: one whole rollout at a preset's size with random weights, by
//! phase — history tokenisation, depth (paper mode), prefill, the steps, decoding the predicted
//! frames — with the total and peak RSS, beside upstream PyTorch's figures for the same work
//! (../shared/reference/performance-anchors.md, quiet sitting, same kind of box), and, in f32,
//! each phase's floor measured in the same run: its convolution and backbone FLOPs at the box's
//! FMA peak, and for the memory-bound steps the weights' bytes at its read bandwidth.

use super::floor::{context_depth_fusion_flops, read_bandwidth_gbs, WeightCount};
use super::rollout::{peak_rss_mib, rayon_threads, reset_peak_rss};
use anyhow::{Context, Result};
use candle_core::DType;
use std::time::Instant;
use uniworld_model::depth::DepthMode;
use uniworld_model::kernels::conv;
use uniworld_model::pipeline::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use uniworld_model::pipeline::load;
use uniworld_model::pipeline::prepare::prepare;
use uniworld_model::pipeline::runner::Runner;
use uniworld_model::vla::rollout::RolloutOptions;
use uniworld_model::vla::Config;

/// Upstream's seconds for the same phases at real size (performance-anchors.md, quiet sitting:
/// 2 x 6.53 s context + 18 x 1.17 s dynamic encodes; prefill 64.2 s; 8 x 3.22 s steps;
/// 2 x 5.11 s context + 8 x 1.03 s dynamic decodes). Depth was not measured upstream.
const UPSTREAM: [(&str, f64); 4] = [("tokenise history", 34.1), ("prefill", 64.2), ("steps", 25.8), ("decode frames", 18.5)];

/// The MagVIT-v2 preset whose codes fit `cfg` (random weights).
fn tokenizer_for(cfg: &Config) -> TokenizerChoice {
    TokenizerChoice::Random(if cfg.name == "uniworld_vla" { "released".into() } else { "small".into() })
}

/// The least time each phase can take on this box: conv FLOPs (counted by the kernels as they
/// ran) and the backbone's FLOPs at the FMA peak, every pass at least the read of the weights
/// it streams and of its KV cache. A lower bound: the tokenizer's attention and elementwise
/// work, and the steps' growing cache, are left out. The peak is probed again between parts
/// (~50 ms, not timed) and each part is held to the higher of the probes just before and just
/// after it (`reprobe`, `close`): a shared box's peak drifts by a third and more within a
/// minute, and each part is held to what the box gave just then.
struct Floor {
    peak_gflops: f64,
    bandwidth_gbs: f64,
    weights: WeightCount,
    threads: usize,
    probes: Vec<f64>,
    /// The probe taken when the last part closed, for the next part.
    pending: Option<f64>,
}

impl Floor {
    fn measure(cfg: &Config, dtype: DType) -> Result<Option<Self>> {
        let threads = rayon_threads();
        let Some(peak_gflops) = uniworld_model::kernels::simd::fma_peak_gflops(threads).filter(|_| dtype == DType::F32) else {
            return Ok(None);
        };
        let bandwidth_gbs = read_bandwidth_gbs(threads);
        Ok(Some(Floor { peak_gflops, bandwidth_gbs, weights: WeightCount::of(cfg)?, threads, probes: vec![peak_gflops], pending: None }))
    }

    /// The FMA peak for what runs next: the probe taken when the last part closed, else a
    /// fresh one.
    fn reprobe(floor: &mut Option<Self>) {
        if let Some(f) = floor.as_mut() {
            match f.pending.take() {
                Some(p) => f.peak_gflops = p,
                None => {
                    if let Some(p) = uniworld_model::kernels::simd::fma_peak_gflops(f.threads) {
                        f.peak_gflops = p;
                        f.probes.push(p);
                    }
                }
            }
        }
    }

    /// After a part ran: probes again and holds the part to the higher of the probes before and
    /// after it (a probe at a slow moment just before a part made its floor read above the
    /// part's time, x0.84, on an AMD EPYC whose peak swings x2 within minutes); the probe is
    /// also the next part's.
    fn close(floor: &mut Option<Self>) {
        if let Some(f) = floor.as_mut() {
            if let Some(p) = uniworld_model::kernels::simd::fma_peak_gflops(f.threads) {
                f.peak_gflops = f.peak_gflops.max(p);
                f.probes.push(p);
                f.pending = Some(p);
            }
        }
    }

    /// The probes' lowest and highest reading.
    fn probe_range(&self) -> (f64, f64) {
        self.probes.iter().fold((f64::INFINITY, 0f64), |(lo, hi), &p| (lo.min(p), hi.max(p)))
    }

    fn compute(&self, flops: f64) -> f64 {
        flops / (self.peak_gflops * 1e9)
    }

    fn prefill(&self, cfg: &Config, tokens: usize) -> f64 {
        self.compute(self.weights.prefill_flops(cfg, tokens)).max(self.read(cfg, 0, tokens))
    }

    /// Seconds to read the streamed weights (+ `extra` parameters) and a KV cache of `kv`.
    fn read(&self, cfg: &Config, extra: usize, kv: usize) -> f64 {
        let cache = 2 * cfg.phi.num_hidden_layers * kv * cfg.phi.hidden_size;
        (((self.weights.streamed + extra) * 4 + cache * 4) as f64) / (self.bandwidth_gbs * 1e9)
    }

    /// Frame-action step `i` after a prefix of `prefix` tokens: an action pass of 3 tokens, and
    /// unless it is the `last`, a 30-token frame pass with code logits.
    fn step(&self, cfg: &Config, prefix: usize, i: usize, last: bool) -> f64 {
        let kv = prefix + 33 * i;
        let action = self.compute(self.weights.pass_flops(cfg, 3, kv, false)).max(self.read(cfg, 0, kv));
        let frame = self.compute(self.weights.pass_flops(cfg, 30, kv + 3, true)).max(self.read(cfg, self.weights.code_head, kv + 3));
        action + if last { 0.0 } else { frame }
    }
}

/// One phase's measured seconds and, where measured, its floor.
struct Phase {
    name: &'static str,
    seconds: f64,
    floor: Option<f64>,
}

pub fn run(cfg: &Config, dtype: DType) -> Result<String> {
    let scene = uniworld_model::world::generate(0);
    let mut floor = Floor::measure(cfg, dtype)?;
    let mut phases: Vec<Phase> = Vec::new();
    reset_peak_rss();
    let t = Instant::now();
    let (model, _) = load::load(cfg, None, 0, dtype)?;
    let mut codec = FrameCodec::load(&tokenizer_for(cfg), cfg, 0, DecodeContext::UpstreamEval)?;
    let build = t.elapsed().as_secs_f64();
    // The depth encoder's convolutions run in f32 only (candle's CPU conv has no bf16 matmul here).
    let depth = if model.depth_encoder.is_some() && dtype == DType::F32 { DepthMode::Paper } else { DepthMode::Off };
    let conv_floor = |floor: &Option<Floor>, flops: u64| floor.as_ref().map(|f| f.compute(flops as f64));
    Floor::reprobe(&mut floor);
    let (t, flops) = (Instant::now(), conv::flops_so_far());
    let prepared = prepare(&scene, &model.config, &mut codec, depth)?;
    let seconds = t.elapsed().as_secs_f64();
    Floor::close(&mut floor);
    phases.push(Phase { name: "tokenise history", seconds, floor: conv_floor(&floor, conv::flops_so_far() - flops) });
    // Depth and prefill: the runner's start does both; time depth alone on the side first.
    let mut depth_s = 0.0;
    if depth == DepthMode::Paper {
        Floor::reprobe(&mut floor);
        let (t, flops) = (Instant::now(), conv::flops_so_far());
        let embeds = model.prefix_embeddings(&prepared.sequence, &prepared.ids, &prepared.ego)?;
        let maps = prepared.context_depth.as_ref().context("paper depth mode prepared no depth maps")?;
        let tokens = model.context_depth_tokens(maps)?;
        let _ = model.fuse_context_depth(&embeds, &prepared.sequence, &tokens)?;
        depth_s = t.elapsed().as_secs_f64();
        Floor::close(&mut floor);
        // The floor: the depth MagVIT's convs and the fusion's matmuls.
        let (_, frames, per_frame, _) = tokens.dims4()?;
        let fusion = match &model.config.depth {
            Some(d) => context_depth_fusion_flops(d, frames, per_frame)?,
            None => 0.0,
        };
        let conv_flops = (conv::flops_so_far() - flops) as f64;
        phases.push(Phase { name: "depth (paper)", seconds: depth_s, floor: floor.as_ref().map(|f| f.compute(conv_flops + fusion)) });
    }
    Floor::reprobe(&mut floor);
    let t = Instant::now();
    let mut runner = Runner::start(&model, &prepared, depth, RolloutOptions::default())?;
    let prefill = t.elapsed().as_secs_f64();
    Floor::close(&mut floor);
    // The runner's start fused depth again: count it once, under depth.
    let prefix = prepared.sequence.prefix_len();
    phases.push(Phase {
        name: "prefill",
        seconds: (prefill - depth_s).max(0.0),
        floor: floor.as_ref().map(|f| f.prefill(&model.config, prefix)),
    });
    // Per step: its pass floor and its frame's decode floor, each at the higher probe around it.
    let (mut steps, mut decode) = (0.0, 0.0);
    let (mut steps_floor, mut decode_floor) = (Some(0.0), Some(0.0));
    let mut n = 0;
    while !runner.is_done() {
        Floor::reprobe(&mut floor);
        let t = Instant::now();
        let step = runner.step()?;
        steps += t.elapsed().as_secs_f64();
        Floor::close(&mut floor);
        let step_floor = floor.as_ref().map(|f| f.step(&model.config, prefix, n, runner.is_done()));
        Floor::reprobe(&mut floor);
        let (t, flops) = (Instant::now(), conv::flops_so_far());
        codec.decode(&scene, step.out.frame_tenths, &step.codes, &model.config)?;
        decode += t.elapsed().as_secs_f64();
        Floor::close(&mut floor);
        steps_floor = steps_floor.zip(step_floor).map(|(a, b)| a + b);
        decode_floor = decode_floor.zip(conv_floor(&floor, conv::flops_so_far() - flops)).map(|(a, b)| a + b);
        n += 1;
    }
    phases.push(Phase { name: "steps", seconds: steps, floor: steps_floor });
    phases.push(Phase { name: "decode frames", seconds: decode, floor: decode_floor });
    let total: f64 = phases.iter().map(|p| p.seconds).sum();
    let (tokenizer, _) = codec.describe();
    let mut out = format!(
        "pipeline: preset {} ({:?}), tokenizer {tokenizer} (convs: {}), depth {}, {n} steps, {} threads; model + tokenizer built in {build:.1} s (not counted)\n",
        cfg.name,
        dtype,
        conv::precision(),
        depth.name(),
        rayon_threads()
    );
    if let Some(f) = &floor {
        let (lo, hi) = f.probe_range();
        out.push_str(&format!(
            "  floor: conv and backbone FLOPs at the higher of the f32 FMA peaks probed before and after each phase, step and decode ({} probes, {lo:.1} to {hi:.1} GFLOP/s), weight and KV reads at {:.1} GB/s (measured now); a lower bound{}\n",
            f.probes.len(),
            f.bandwidth_gbs,
            if conv::bf16_runs() { " for f32 convs (the bf16 ones on AMX are not bound by it)" } else { "" }
        ));
    }
    let real_size = cfg.name == "uniworld_vla" && dtype == DType::F32;
    let vs_floor = |s: f64, floor: Option<f64>| floor.map(|f| format!("   floor {f:7.2} s, x{:.2}", s / f.max(1e-9))).unwrap_or_default();
    for p in &phases {
        let upstream = UPSTREAM.iter().find(|u| u.0 == p.name).filter(|_| real_size);
        let vs = upstream.map(|u| format!("   upstream {:.1} s, x{:.2} its time", u.1, p.seconds / u.1)).unwrap_or_default();
        out.push_str(&format!(
            "  {:<18} {:>9.2} s  {:>5.1} %{}{vs}\n",
            p.name,
            p.seconds,
            100.0 * p.seconds / total.max(1e-9),
            vs_floor(p.seconds, p.floor)
        ));
    }
    let upstream_total: f64 = UPSTREAM.iter().map(|u| u.1).sum();
    let vs = if real_size {
        format!("   upstream {upstream_total:.1} s without depth, x{:.2}", (total - depth_s) / upstream_total)
    } else {
        String::new()
    };
    let total_floor = phases.iter().map(|p| p.floor).sum::<Option<f64>>();
    out.push_str(&format!(
        "  {:<18} {total:>9.2} s         {}{vs}\n  peak RSS {:.2} GiB\n",
        "total",
        vs_floor(total, total_floor),
        peak_rss_mib() / 1024.0
    ));
    out.push_str("  recording: measured by `uniworld bench --recording` (recorder thread beside the model)\n");
    Ok(out)
}
