//! One 3x3 convolution of each size the released MagVIT-v2 runs (a ResnetBlock's
//! `GroupNorm -> SiLU -> conv` with its skip added, batch 1), on the project's kernels, each
//! beside the f32 FMA peak probed just before it: the ratio to that floor is what issue 28
//! tunes, one shape at a time, without a whole tokenizer run's noise.
//! Run: cargo bench -p uniworld-model --bench conv [-- --reps N] [--only 128x256x448]

use candle_core::{Device, Tensor};
use std::time::Instant;
use uniworld_model::kernels::conv::{conv2d_after_group_norm, ConvSpec, GroupNormParams};

/// (channels, rows, columns): the released tokenizer's ResnetBlock sizes, context branch
/// (256x448 down to 16x28) and dynamic branch (128x224).
const SHAPES: [(usize, usize, usize); 6] =
    [(128, 256, 448), (256, 128, 224), (256, 64, 112), (512, 32, 56), (512, 16, 28), (128, 128, 224)];

fn main() -> candle_core::Result<()> {
    let arg = |name: &str| std::env::args().skip_while(|a| a != name).nth(1);
    let reps: usize = arg("--reps").and_then(|r| r.parse().ok()).unwrap_or(5);
    let only = arg("--only");
    let threads = rayon::current_num_threads();
    let Some(isa) = uniworld_model::kernels::simd::vector_isas().first() else {
        println!("conv: no AVX-512F or AVX2+FMA on this CPU, nothing to time");
        return Ok(());
    };
    println!("conv 3x3 after GroupNorm + SiLU, with residual, batch 1 ({} tiles), {threads} threads, best of {reps}", isa.name());
    let dev = Device::Cpu;
    for (c, h, w) in SHAPES {
        let label = format!("{c}x{h}x{w}");
        if only.as_deref().is_some_and(|o| o != label) {
            continue;
        }
        let x = Tensor::randn(0f32, 1.0, (1, c, h, w), &dev)?;
        let wt = Tensor::randn(0f32, 0.05, (c, c, 3, 3), &dev)?;
        let bias = Tensor::randn(0f32, 0.1, c, &dev)?;
        let skip = Tensor::randn(0f32, 1.0, (1, c, h, w), &dev)?;
        let (gamma, beta) = (Tensor::ones(c, candle_core::DType::F32, &dev)?, Tensor::zeros(c, candle_core::DType::F32, &dev)?);
        let norm = GroupNormParams { groups: 32, gamma: &gamma, beta: &beta, eps: 1e-6, silu: true };
        let run = || conv2d_after_group_norm(&x, &norm, &wt, Some(&bias), Some(&skip), ConvSpec::new(1, 1));
        // The warm-up run also reads the conv's FLOPs off the kernel's own counter.
        let before = uniworld_model::kernels::conv::flops_so_far();
        std::hint::black_box(run()?.expect("the conv kernel applies"));
        let flops = (uniworld_model::kernels::conv::flops_so_far() - before) as f64;
        let peak = uniworld_model::kernels::simd::fma_peak_gflops(threads).unwrap_or(f64::NAN);
        let mut best = f64::INFINITY;
        for _ in 0..reps.max(1) {
            let s = Instant::now();
            std::hint::black_box(run()?);
            best = best.min(s.elapsed().as_secs_f64());
        }
        let gflops = flops / best / 1e9;
        println!("{label:>12}: {:8.2} ms  {gflops:6.1} GFLOP/s  peak probed {peak:6.1}  x{:.2} of the floor", best * 1e3, peak / gflops);
    }
    Ok(())
}
