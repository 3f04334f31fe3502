//! The fused attention at the released model's shapes (32 heads of 64, one layer), against
//! candle's matmul-softmax-matmul path, timed one after the other in this run:
//! the prefill (1521 queries, each seeing a prefix of the keys as the omni-attention mask
//! allows), a frame pass (30 queries over a 1755-token cache) and an action pass (3 queries).
//! Run: cargo bench -p uniworld-model --bench attention [-- --reps N]

use candle_core::{Device, Tensor};
use std::time::Instant;
use uniworld_model::attention::fused_attention;

const HEADS: usize = 32;
const HEAD_DIM: usize = 64;

fn main() -> candle_core::Result<()> {
    let reps = std::env::args().skip_while(|a| a != "--reps").nth(1).and_then(|r| r.parse().ok()).unwrap_or(5);
    if !uniworld_model::attention::available() {
        println!("fused attention: no AVX-512F or AVX2+FMA on this CPU, nothing to time");
        return Ok(());
    }
    println!("fused attention ({} kernel), {HEADS} heads x {HEAD_DIM}, {} threads, best of {reps}", uniworld_model::simd::vector_isas()[0].name(), rayon::current_num_threads());
    // The prefill's key limits: causal, but each 30-token block (a dynamic frame's slot) sees
    // up to its end, as the omni-attention mask's image blocks do.
    let prefill = 1521;
    let limits: Vec<u32> = (0..prefill).map(|i| ((i / 30 + 1) * 30).min(prefill) as u32).collect();
    let visible: usize = limits.iter().map(|&n| n as usize).sum();
    time("prefill", prefill, prefill, Some(&limits), visible, reps)?;
    time("frame pass", 30, 1755, None, 30 * 1755, reps)?;
    time("action pass", 3, 1755, None, 3 * 1755, reps)?;
    Ok(())
}

/// Times `t` queries over `len` keys both ways; `visible` query-key pairs is what the FLOP
/// count (2 products of head_dim per pair and head) counts.
fn time(label: &str, t: usize, len: usize, limits: Option<&[u32]>, visible: usize, reps: usize) -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let q = Tensor::randn(0f32, 1.0, (1, HEADS, t, HEAD_DIM), &dev)?;
    // K and V as the cache holds them: a prefix of a longer buffer.
    let k = Tensor::randn(0f32, 1.0, (1, HEADS, len + 64, HEAD_DIM), &dev)?.narrow(2, 0, len)?;
    let v = Tensor::randn(0f32, 1.0, (1, HEADS, len + 64, HEAD_DIM), &dev)?.narrow(2, 0, len)?;
    let scale = 1.0 / (HEAD_DIM as f32).sqrt();
    let mask = match limits {
        Some(l) => {
            let m: Vec<f32> = l.iter().flat_map(|&n| (0..len).map(move |j| if j < n as usize { 0.0 } else { f32::NEG_INFINITY })).collect();
            Some(Tensor::from_vec(m, (1, 1, t, len), &dev)?)
        }
        None => None,
    };
    let best = |f: &dyn Fn() -> candle_core::Result<Tensor>| -> candle_core::Result<f64> {
        let mut best = f64::INFINITY;
        for _ in 0..reps {
            let s = Instant::now();
            std::hint::black_box(f()?);
            best = best.min(s.elapsed().as_secs_f64());
        }
        Ok(best)
    };
    let fused = best(&|| Ok(fused_attention(&q, &k, &v, scale, limits)?.expect("the fused kernel applies")))?;
    let candle = best(&|| {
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
