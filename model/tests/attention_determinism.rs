//! The captured attention of the action query is the same from run to run.

use uniworld_model::depth::common::DepthMode;
use uniworld_model::pipeline::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use uniworld_model::pipeline::runner::Runner;
use uniworld_model::pipeline::{load, prepare::prepare};
use uniworld_model::vla::config::Config;
use uniworld_model::vla::rollout::RolloutOptions;

fn rows() -> Vec<Vec<Vec<f32>>> {
    let cfg = Config::small();
    let (model, _) = load::load(&cfg, None, 7, candle_core::DType::F32).unwrap();
    let scene = uniworld_model::world::generate(3);
    let mut codec = FrameCodec::load(&TokenizerChoice::Placeholder, &cfg, 0, DecodeContext::Causal).unwrap();
    let prepared = prepare(&scene, &cfg, &mut codec, DepthMode::Off).unwrap();
    let opts = RolloutOptions { capture_attention: true, ..Default::default() };
    let mut runner = Runner::start(&model, &prepared, DepthMode::Off, opts).unwrap();
    let mut out = Vec::new();
    while !runner.is_done() {
        let r = runner.step_record(&scene, &mut codec).unwrap();
        out.push(r.out.attention.unwrap());
    }
    out
}

#[test]
fn captured_attention_is_deterministic() {
    let (a, b) = (rows(), rows());
    for (step, (x, y)) in a.iter().zip(&b).enumerate() {
        for (layer, (r, s)) in x.iter().zip(y).enumerate() {
            assert_eq!(r.len(), s.len());
            if let Some(k) = (0..r.len()).find(|&k| r[k].to_bits() != s[k].to_bits()) {
                panic!("step {step} layer {layer}: key {k} of {} differs: {} vs {}", r.len(), r[k], s[k]);
            }
        }
    }
}
