//! `uniworld bench --pipeline`: one whole rollout at a preset's size with random weights, by
//! phase — history tokenisation, depth (paper mode), prefill, the steps, decoding the predicted
//! frames — with the total and peak RSS, beside upstream PyTorch's figures for the same work
//! (../shared/reference/performance-anchors.md, quiet sitting, same kind of box).

use super::rollout::{peak_rss_mib, rayon_threads, reset_peak_rss};
use anyhow::Result;
use candle_core::DType;
use std::time::Instant;
use uniworld_model::depth::DepthMode;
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

pub fn run(cfg: &Config, dtype: DType) -> Result<String> {
    let scene = uniworld_model::world::generate(0);
    let mut phases: Vec<(&str, f64)> = Vec::new();
    reset_peak_rss();
    let t = Instant::now();
    let (model, _) = load::load(cfg, None, 0, dtype)?;
    let mut codec = FrameCodec::load(&tokenizer_for(cfg), cfg, 0, DecodeContext::UpstreamEval)?;
    let build = t.elapsed().as_secs_f64();
    // The depth encoder's convolutions run in f32 only (candle's CPU conv has no bf16 matmul here).
    let depth = if model.depth_encoder.is_some() && dtype == DType::F32 { DepthMode::Paper } else { DepthMode::Off };
    let t = Instant::now();
    let prepared = prepare(&scene, &model.config, &mut codec, depth)?;
    phases.push(("tokenise history", t.elapsed().as_secs_f64()));
    // Depth and prefill: the runner's start does both; time depth alone on the side first.
    if depth == DepthMode::Paper {
        let t = Instant::now();
        let embeds = model.prefix_embeddings(&prepared.sequence, &prepared.ids, &prepared.ego)?;
        let maps = prepared.context_depth.as_ref().expect("paper mode prepares depth maps");
        let _ = model.fuse_context_depth(&embeds, &prepared.sequence, &model.context_depth_tokens(maps)?)?;
        phases.push(("depth (paper)", t.elapsed().as_secs_f64()));
    }
    let t = Instant::now();
    let mut runner = Runner::start(&model, &prepared, depth, RolloutOptions::default())?;
    let prefill = t.elapsed().as_secs_f64();
    // The runner's start fused depth again: count it once, under depth.
    let depth_s = phases.iter().find(|p| p.0 == "depth (paper)").map_or(0.0, |p| p.1);
    phases.push(("prefill", (prefill - depth_s).max(0.0)));
    let (mut steps, mut decode) = (0.0, 0.0);
    let mut n = 0;
    while !runner.is_done() {
        let t = Instant::now();
        let step = runner.step()?;
        steps += t.elapsed().as_secs_f64();
        let t = Instant::now();
        codec.decode(&scene, step.out.frame_tenths, &step.codes, &model.config)?;
        decode += t.elapsed().as_secs_f64();
        n += 1;
    }
    phases.push(("steps", steps));
    phases.push(("decode frames", decode));
    let total: f64 = phases.iter().map(|p| p.1).sum();
    let (tokenizer, _) = codec.describe();
    let mut out = format!(
        "pipeline: preset {} ({:?}), tokenizer {tokenizer}, depth {}, {n} steps, {} threads; model + tokenizer built in {build:.1} s (not counted)\n",
        cfg.name,
        dtype,
        depth.name(),
        rayon_threads()
    );
    let real_size = cfg.name == "uniworld_vla" && dtype == DType::F32;
    for (name, s) in &phases {
        let upstream = UPSTREAM.iter().find(|u| u.0 == *name).filter(|_| real_size);
        let vs = upstream.map(|u| format!("   upstream {:.1} s, x{:.2} its time", u.1, s / u.1)).unwrap_or_default();
        out.push_str(&format!("  {name:<18} {s:>9.2} s  {:>5.1} %{vs}\n", 100.0 * s / total.max(1e-9)));
    }
    let upstream_total: f64 = UPSTREAM.iter().map(|u| u.1).sum();
    let vs = if real_size {
        format!("   upstream {upstream_total:.1} s without depth, x{:.2}", (total - depth_s) / upstream_total)
    } else {
        String::new()
    };
    out.push_str(&format!("  {:<18} {total:>9.2} s{vs}\n  peak RSS {:.2} GiB\n", "total", peak_rss_mib() / 1024.0));
    out.push_str("  recording: measured by `uniworld bench --recording` (recorder thread beside the model)\n");
    Ok(out)
}
