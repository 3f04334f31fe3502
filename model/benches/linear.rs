//! The real-size prefill's linear shapes (1521 rows; Phi-1.5's attention, fc1 and fc2
//! weights, with bias) on the register tiles (`kernels::large_m`) beside what `Linear` runs
//! with them off (a step's few rows: the small-M kernel; else f32: candle's gemm, bf16: candle's
//! f32 gemm over widened copies), the two
//! alternated per repetition, beside the FMA peak probed before each shape.
//! Run: cargo bench -p uniworld-model --bench linear [-- --reps N] [--rows M] [--bf16]

use candle_core::{DType, Device, Module, Tensor};
use std::time::Instant;
use uniworld_model::kernels::large_m;

fn main() -> candle_core::Result<()> {
    let arg = |name: &str| std::env::args().skip_while(|a| a != name).nth(1);
    let reps: usize = arg("--reps").and_then(|r| r.parse().ok()).unwrap_or(3);
    let m: usize = arg("--rows").and_then(|r| r.parse().ok()).unwrap_or(1521);
    let dtype = if std::env::args().any(|a| a == "--bf16") { DType::BF16 } else { DType::F32 };
    let threads = rayon::current_num_threads();
    let dev = Device::Cpu;
    println!("linear {m} rows, {dtype:?}, {threads} threads, best of {reps}");
    for (k, n) in [(2048usize, 2048usize), (2048, 8192), (8192, 2048)] {
        let x = Tensor::randn(0f32, 1.0, (m, k), &dev)?.to_dtype(dtype)?;
        let w = Tensor::randn(0f32, 0.02, (n, k), &dev)?.to_dtype(dtype)?;
        let b = Tensor::randn(0f32, 0.1, n, &dev)?.to_dtype(dtype)?;
        if !large_m::runs_here() {
            println!("{m}x{k}x{n}: the tiles run on AVX-512 only; nothing to time");
            continue;
        }
        let takes = if large_m::applies(&x, &w)? { "Linear takes the tiles" } else { "Linear stays off the tiles" };
        let lin = candle_nn::Linear::new(w.clone(), Some(b.clone()));
        // What `Linear` runs with the tiles off: the small-M kernel for a step's few rows, else
        // candle's gemm (bf16: over widened copies).
        let small = uniworld_model::kernels::small_m::kernel_applies(&x, &w)?;
        let without_tiles = || match dtype {
            _ if small => uniworld_model::kernels::small_m::apply(&x, &w, Some(&b), false),
            DType::BF16 => uniworld_model::nn::linear::widened_linear(&x, &w, Some(&b), false),
            _ => lin.forward(&x),
        };
        let flops = 2.0 * (m * k * n) as f64;
        let peak = uniworld_model::kernels::simd::fma_peak_gflops(threads).unwrap_or(f64::NAN);
        // W packed once, as a layer loaded with packed weights holds it (f32 only).
        let packed = large_m::PackedLinear::pack(&w, Some(&b))?;
        let mut best = [f64::INFINITY; 3];
        let mut diff = 0f32;
        for _ in 0..reps.max(1) {
            let s = Instant::now();
            let want = std::hint::black_box(without_tiles()?);
            best[0] = best[0].min(s.elapsed().as_secs_f64());
            let s = Instant::now();
            let got = std::hint::black_box(large_m::linear(&x, &w, Some(&b), false)?);
            best[1] = best[1].min(s.elapsed().as_secs_f64());
            let d = (want.to_dtype(DType::F32)? - got.to_dtype(DType::F32)?)?.abs()?.max_all()?.to_scalar::<f32>()?;
            diff = diff.max(d);
            if let Some(p) = &packed {
                let s = Instant::now();
                let again = std::hint::black_box(p.forward(&x, false)?);
                best[2] = best[2].min(s.elapsed().as_secs_f64());
                let d = (want.to_dtype(DType::F32)? - again)?.abs()?.max_all()?.to_scalar::<f32>()?;
                diff = diff.max(d);
            }
        }
        let rate = |s: f64| flops / s / 1e9;
        let prepacked = match packed {
            Some(_) => format!(
                ", packed at load {:6.1} GFLOP/s (x{:.2} faster, x{:.2} of the floor)",
                rate(best[2]),
                best[0] / best[2],
                peak / rate(best[2])
            ),
            None => String::new(),
        };
        println!(
            "{m}x{k}x{n}: without tiles {:6.1} GFLOP/s, tiles {:6.1} GFLOP/s (x{:.2} faster, x{:.2} of the floor){prepacked}, peak probed {peak:.0}, max |diff| {diff:.1e}; {takes}",
            rate(best[0]),
            rate(best[1]),
            best[0] / best[1],
            peak / rate(best[1]),
        );
    }
    Ok(())
}
