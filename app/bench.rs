//! `uniworld bench`: prefill / frame-pass / action-pass times of a random-weight model on a
//! synthetic scene, with the KV cache and without it (full recompute) in the same run.

use crate::pipeline;
use anyhow::Result;
use candle_core::DType;
use std::time::Instant;
use uniworld_model::vla::rollout::{Rollout, RolloutOptions};
use uniworld_model::vla::Config;

pub fn run(cfg: &Config, steps: usize, no_cache_steps: usize) -> Result<String> {
    let t0 = Instant::now();
    let (model, _) = pipeline::load(cfg, None, 0, DType::F32)?;
    let build = t0.elapsed().as_secs_f64();
    let scene = uniworld_model::world::generate(0);
    let mut codec = crate::codec::FrameCodec::load(&crate::codec::TokenizerChoice::Placeholder, cfg, 0, crate::codec::DecodeContext::Causal)?;
    let prep = pipeline::prepare(&scene, cfg, &mut codec, uniworld_model::depth::DepthMode::Off)?;
    let mut out = format!("preset {} (hidden {}, {} layers), f32, {} threads; model built in {build:.1} s\n", cfg.name, cfg.phi.hidden_size, cfg.phi.num_hidden_layers, rayon_threads());
    let measure = |no_cache: bool, n: usize| -> Result<(f64, Vec<(f64, f64)>, usize)> {
        let t = Instant::now();
        let mut r = Rollout::prefill(&model, &prep.sequence, &prep.ids, &prep.ego, RolloutOptions { no_cache, ..Default::default() })?;
        let prefill = t.elapsed().as_secs_f64();
        let mut s = Vec::new();
        for _ in 0..n.min(cfg.layout.actions) {
            let o = r.step()?;
            s.push((o.frame_pass.as_secs_f64(), o.action_pass.as_secs_f64()));
        }
        Ok((prefill, s, r.kv_len()))
    };
    let (prefill, cached, kv) = measure(false, steps)?;
    let prefix = prep.sequence.prefix_len();
    out.push_str(&format!("KV cache: prefill {prefix} tokens {prefill:.3} s ({:.0} tok/s)\n", prefix as f64 / prefill));
    // Step k's frame pass is the pass that produced frame k (step 1: the prefill).
    let later: Vec<&(f64, f64)> = cached.iter().skip(1).collect();
    let fp = later.iter().map(|s| s.0).sum::<f64>() / later.len().max(1) as f64;
    let ap = cached.iter().map(|s| s.1).sum::<f64>() / cached.len().max(1) as f64;
    out.push_str(&format!("KV cache: frame pass (30 tok) {fp:.4} s, action pass (3 tok) {ap:.4} s, step {:.4} s ({:.0} tok/s), final KV {kv}\n", fp + ap, 33.0 / (fp + ap)));
    if no_cache_steps > 0 {
        let (_, full, _) = measure(true, no_cache_steps + 1)?;
        let later: Vec<&(f64, f64)> = full.iter().skip(1).collect();
        let f_fp = later.iter().map(|s| s.0).sum::<f64>() / later.len().max(1) as f64;
        let f_ap = full.iter().map(|s| s.1).sum::<f64>() / full.len().max(1) as f64;
        out.push_str(&format!("no cache: frame pass {f_fp:.4} s, action pass {f_ap:.4} s, step {:.4} s  -> KV cache speed-up x{:.1} per step\n", f_fp + f_ap, (f_fp + f_ap) / (fp + ap)));
    }
    Ok(out)
}

fn rayon_threads() -> String {
    std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| std::thread::available_parallelism().map(|n| n.to_string()).unwrap_or_else(|_| "?".into()))
}

/// Recorder overhead: the same demo rollout with and without recording, alternated `reps`
/// times in one run; medians, their ratio, and `.rrd` bytes per step.
pub fn recording_overhead(cfg: &Config, reps: usize) -> Result<String> {
    use crate::session::{self, BranchSpec, Pace, SessionSpec};
    let scene = std::sync::Arc::new(uniworld_model::world::generate(0));
    let dir = std::env::temp_dir().join(format!("uniworld-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let once = |record: bool, i: usize| -> Result<session::SessionResult> {
        session::run(SessionSpec {
            scene: scene.clone(),
            config: cfg.clone(),
            seed: 0,
            out: dir.join(format!("run{i}.rrd")),
            force: true,
            pace: Pace::Run,
            record,
            scene_source: "bench".into(),
            tokenizer: crate::codec::TokenizerChoice::Placeholder,
            decode: crate::codec::DecodeContext::Causal,
            branches: vec![BranchSpec::default()],
            live: Default::default(),
            progress: false,
        })
    };
    let (mut with, mut without, mut bytes) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..reps.max(1) {
        without.push(once(false, i)?.rollout_seconds);
        let r = once(true, i)?;
        with.push(r.rollout_seconds);
        bytes.push(r.bytes as f64 / r.steps.max(1) as f64);
    }
    let _ = std::fs::remove_dir_all(&dir);
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (a, b, per_step) = (med(&mut without), med(&mut with), med(&mut bytes));
    Ok(format!(
        "recording overhead, preset {}, median of {reps}: rollout {a:.3} s without recording, {b:.3} s with -> x{:.3} ({:+.1} %); {:.0} KiB per step, {:.2} MB per 8-step rollout\n",
        cfg.name,
        b / a,
        (b / a - 1.0) * 100.0,
        per_step / 1024.0,
        per_step * 8.0 / 1e6
    ))
}
