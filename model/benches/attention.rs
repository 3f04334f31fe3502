//! The fused attention at the released model's shapes (32 heads of 64, one layer), against
//! candle's matmul-softmax-matmul path, timed one after the other in this run:
//! the prefill (1521 queries, each seeing a prefix of the keys as the omni-attention mask
//! allows), a frame pass (30 queries over a 1755-token cache) and an action pass (3 queries).
//! Run: cargo bench -p uniworld-model --bench attention [-- --reps N] [--only prefill|frame|action]

use candle_core::{Device, Tensor};
use std::time::Instant;
use uniworld_model::kernels::attention::fused_attention;

const HEADS: usize = 32;
const HEAD_DIM: usize = 64;
/// Layers' caches timed in turn: 4 x 29 MB at the frame pass's shape, past a 32 MiB L3.
const LAYERS: usize = 4;

fn main() -> candle_core::Result<()> {
    let arg = |name: &str| std::env::args().skip_while(|a| a != name).nth(1);
    let reps = arg("--reps").and_then(|r| r.parse().ok()).unwrap_or(5);
    // One shape alone, for a profiler.
    let only = arg("--only");
    let runs = |label: &str| only.as_deref().is_none_or(|o| label.starts_with(o));
    if !uniworld_model::kernels::attention::available() {
        println!("fused attention: no AVX-512F or AVX2+FMA on this CPU, nothing to time");
        return Ok(());
    }
    println!(
        "fused attention ({} kernel), {HEADS} heads x {HEAD_DIM}, {} threads, best of {reps}",
        uniworld_model::kernels::simd::vector_isas()[0].name(),
        rayon::current_num_threads()
    );
    // The prefill's key limits: causal, but each 30-token block (a dynamic frame's slot) sees
    // up to its end, as the omni-attention mask's image blocks do.
    let prefill = 1521;
    let limits: Vec<u32> = (0..prefill).map(|i| ((i / 30 + 1) * 30).min(prefill) as u32).collect();
    let visible: usize = limits.iter().map(|&n| n as usize).sum();
    if runs("prefill") {
        time("prefill", prefill, prefill, Some(&limits), visible, reps)?;
    }
    if runs("frame pass") {
        time("frame pass", 30, 1755, None, 30 * 1755, reps)?;
    }
    if runs("action pass") {
        time("action pass", 3, 1755, None, 3 * 1755, reps)?;
    }
    Ok(())
}

/// Times `t` queries over `len` keys both ways; `visible` query-key pairs is what the FLOP
/// count (2 products of head_dim per pair and head) counts.
fn time(label: &str, t: usize, len: usize, limits: Option<&[u32]>, visible: usize, reps: usize) -> candle_core::Result<()> {
    let dev = Device::Cpu;
    // K and V as the cache holds them: a prefix of a longer buffer. Several layers' worth, one
    // per repetition in turn, so that (as in a rollout, whose cache is hundreds of MB) no
    // repetition finds the last one's keys and values in L3.
    let layers = (0..LAYERS)
        .map(|_| {
            let q = Tensor::randn(0f32, 1.0, (1, HEADS, t, HEAD_DIM), &dev)?;
            let k = Tensor::randn(0f32, 1.0, (1, HEADS, len + 64, HEAD_DIM), &dev)?.narrow(2, 0, len)?;
            let v = Tensor::randn(0f32, 1.0, (1, HEADS, len + 64, HEAD_DIM), &dev)?.narrow(2, 0, len)?;
            Ok((q, k, v))
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    let scale = 1.0 / (HEAD_DIM as f32).sqrt();
    let mask = match limits {
        Some(l) => {
            let m: Vec<f32> = l.iter().flat_map(|&n| (0..len).map(move |j| if j < n as usize { 0.0 } else { f32::NEG_INFINITY })).collect();
            Some(Tensor::from_vec(m, (1, 1, t, len), &dev)?)
        }
        None => None,
    };
    let best = |f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> candle_core::Result<Tensor>| -> candle_core::Result<f64> {
        let mut best = f64::INFINITY;
        for (q, k, v) in layers.iter().cycle().take(reps.max(LAYERS)) {
            let s = Instant::now();
            std::hint::black_box(f(q, k, v)?);
            best = best.min(s.elapsed().as_secs_f64());
        }
        Ok(best)
    };
    let fused = best(&|q, k, v| Ok(fused_attention(q, k, v, scale, limits)?.expect("the fused kernel applies")))?;
    let candle = best(&|q, k, v| {
        let s = (q.matmul(&k.t()?)? * scale as f64)?;
        let s = match &mask {
            Some(m) => s.broadcast_add(m)?,
            None => s,
        };
        candle_nn::ops::softmax_last_dim(&s)?.matmul(&v.contiguous()?)
    })?;
    let flops = 4.0 * (visible * HEADS * HEAD_DIM) as f64;
    println!(
        "{label:>12} ({t} queries x {len} keys): fused {:.2} ms ({:.1} GFLOP/s), candle {:.2} ms ({:.1} GFLOP/s): x{:.2}",
        fused * 1e3,
        flops / fused / 1e9,
        candle * 1e3,
        flops / candle / 1e9,
        candle / fused
    );
    Ok(())
}
