//! Rendering speed of the synthetic camera: 256x448 RGB + depth frames per second (one thread).
//! Run: cargo bench -p uniworld-model --bench render

use std::time::Instant;
use uniworld_model::world::SyntheticScene;

fn main() {
    let scenes: Vec<SyntheticScene> = (0..4).map(SyntheticScene::new).collect();
    // Warm up.
    let _ = scenes[0].render(19);
    let start = Instant::now();
    let mut frames = 0;
    for s in &scenes {
        for i in 0..60 {
            std::hint::black_box(s.render(i));
            frames += 1;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    println!("render 448x256 RGB+depth: {frames} frames in {secs:.2} s = {:.1} frames/s (one thread)", frames as f64 / secs);
    let start = Instant::now();
    for seed in 100..300 {
        std::hint::black_box(SyntheticScene::new(seed));
    }
    println!("scene generation (map + traffic, no rendering): {:.2} ms/scene", start.elapsed().as_secs_f64() * 1e3 / 200.0);
}
