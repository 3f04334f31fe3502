//! The heatmaps of where the action query looks are the model's own probabilities: over a real
//! rollout, each image block's map plus its two delimiters is that block's attention, and the
//! blocks of a group add up to the group's share the recording plots — not a re-normalised
//! picture — and the captured attention is bit-identical from run to run.

use uniworld_model::depth::common::DepthMode;
use uniworld_model::pipeline::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use uniworld_model::pipeline::runner::{segment_group, Runner};
use uniworld_model::pipeline::{load, prepare::prepare};
use uniworld_model::vla::config::Config;
use uniworld_model::vla::rollout::RolloutOptions;
use uniworld_model::vla::sequence::SegmentKind;

/// An 8-step rollout of the small preset (random weights) with the attention captured: the
/// prepared inputs and every step's record.
fn captured_rollout() -> (uniworld_model::pipeline::prepare::Prepared, Vec<uniworld_model::pipeline::runner::StepRecord>) {
    let cfg = Config::small();
    let (model, _) = load::load(&cfg, None, 7, candle_core::DType::F32).unwrap();
    let scene = uniworld_model::world::generate(3);
    let mut codec = FrameCodec::load(&TokenizerChoice::Placeholder, &cfg, 0, DecodeContext::Causal).unwrap();
    let prepared = prepare(&scene, &cfg, &mut codec, DepthMode::Off).unwrap();
    let opts = RolloutOptions { capture_attention: true, ..Default::default() };
    let mut runner = Runner::start(&model, &prepared, DepthMode::Off, opts).unwrap();
    let mut records = Vec::new();
    while !runner.is_done() {
        records.push(runner.step_record(&scene, &mut codec).unwrap());
    }
    (prepared, records)
}

#[test]
fn captured_attention_is_the_same_from_run_to_run() {
    let ((_, a), (_, b)) = (captured_rollout(), captured_rollout());
    for (step, (x, y)) in a.iter().zip(&b).enumerate() {
        let bits = |r: &uniworld_model::pipeline::runner::StepRecord| {
            r.out.attention.as_ref().unwrap().iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(bits(x), bits(y), "step {}", step + 1);
    }
}

#[test]
fn heatmaps_sum_to_the_attention_shares_they_show() {
    let (prepared, records) = captured_rollout();
    let segments = &prepared.sequence.segments;
    let prefix_len = prepared.sequence.prefix_len();
    let mut steps = 0;
    for r in &records {
        let rows = r.out.attention.as_ref().expect("attention captured");
        let avg = |p: usize| rows.iter().map(|row| row.get(p).copied().unwrap_or(0.0)).sum::<f32>() / rows.len() as f32;
        assert!(!r.image_attention.is_empty());
        let mut by_group = std::collections::BTreeMap::<&str, f32>::new();
        for m in &r.image_attention {
            let s = &segments[m.segment];
            assert_eq!(m.values.len(), m.grid.0 * m.grid.1);
            assert!(m.values.iter().all(|v| (0.0..=1.0).contains(v)), "probabilities");
            let block: f32 = (s.start..s.end()).map(avg).sum();
            let delimiters = avg(s.start) + avg(s.end() - 1);
            assert!((m.mass() + delimiters - block).abs() < 1e-5, "map {} + delimiters {} vs block {}", m.mass(), delimiters, block);
            *by_group.entry(segment_group(s, prefix_len)).or_default() += block;
        }
        // Every visible image block has a map, so the image groups' shares are the maps' sums.
        for (group, share) in &r.attention_groups {
            if let Some(sum) = by_group.get(group) {
                assert!((sum - share).abs() < 1e-4, "{group}: maps sum to {sum}, the plotted share is {share}");
            }
        }
        assert!(r.image_attention.iter().any(|m| m.kind == SegmentKind::ContextFrame));
        steps += 1;
    }
    assert_eq!(steps, 8);
}
