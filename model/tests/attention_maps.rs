//! The heatmaps of where the action query looks are the model's own probabilities: over a real
//! rollout, each image block's map plus its two delimiters is that block's attention, and the
//! blocks of a group add up to the group's share the recording plots — not a re-normalised
//! picture — and the captured attention is bit-identical from run to run. The same holds for
//! the frame passes (where the predicted frame looks), capturing changes nothing the rollout
//! computes, and the captures agree with a recomputation over the whole sequence.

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
    rollout(RolloutOptions { capture_attention: true, ..Default::default() })
}

fn rollout(opts: RolloutOptions) -> (uniworld_model::pipeline::prepare::Prepared, Vec<uniworld_model::pipeline::runner::StepRecord>) {
    let cfg = Config::small();
    let (model, _) = load::load(&cfg, None, 7, candle_core::DType::F32).unwrap();
    let scene = uniworld_model::world::generate(3);
    let mut codec = FrameCodec::load(&TokenizerChoice::Placeholder, &cfg, 0, DecodeContext::Causal).unwrap();
    let prepared = prepare(&scene, &cfg, &mut codec, DepthMode::Off).unwrap();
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
            let (a, f) = (r.out.attention.as_ref().unwrap(), r.out.frame_attention.as_ref().unwrap());
            a.probs.iter().chain(&f.probs).map(|v| v.to_bits()).collect::<Vec<_>>()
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
        let a = r.out.attention.as_ref().expect("attention captured");
        let layer_rows = a.layer_rows();
        let avg = |p: usize| layer_rows.iter().map(|row| row.get(p).copied().unwrap_or(0.0)).sum::<f32>() / layer_rows.len() as f32;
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

/// Each captured (layer, head) row is a probability distribution over the keys its query saw.
fn assert_distributions(a: &uniworld_model::vla::captured::QueryAttention, what: &str) {
    assert!(a.layers == 4 && a.heads == 4, "{what}: the small preset's 4 layers x 4 heads, got {} x {}", a.layers, a.heads);
    for l in 0..a.layers {
        for h in 0..a.heads {
            let sum: f32 = a.row(l, h).iter().sum();
            assert!((sum - 1.0).abs() < 1e-4, "{what}: layer {l} head {h} sums to {sum}");
            assert!(a.row(l, h).iter().all(|p| (0.0..=1.0).contains(p)));
        }
    }
}

#[test]
fn frame_passes_capture_where_the_predicted_frame_looks() {
    let (prepared, records) = captured_rollout();
    let segments = &prepared.sequence.segments;
    for r in &records {
        let step = r.out.step;
        let a = r.out.attention.as_ref().unwrap();
        let f = r.out.frame_attention.as_ref().expect("every step's frame pass is captured, the prefill's for step 1");
        assert_distributions(a, "action query");
        assert_distributions(f, "frame pass");
        // The pass of step k reads frame slot k-1: it sees that slot whole and no later one.
        let slots: Vec<_> = segments.iter().filter(|s| s.kind == SegmentKind::FrameSlot).collect();
        assert_eq!(f.keys, slots[step - 1].end(), "step {step}: the frame pass sees up to its own slot");
        let seen: Vec<_> = r.frame_image_attention.iter().filter(|m| m.kind == SegmentKind::FrameSlot).collect();
        assert_eq!(seen.len(), step, "step {step}: slots 0..{step} are visible to the frame pass");
        let averaged = f.averaged();
        for m in &r.frame_image_attention {
            let s = &segments[m.segment];
            let block: f32 = averaged[s.start..s.end()].iter().sum();
            assert!((m.mass() + averaged[s.start] + averaged[s.end() - 1] - block).abs() < 1e-6);
        }
        assert!(r.frame_image_attention.iter().any(|m| m.kind == SegmentKind::ContextFrame));
    }
}

#[test]
fn capturing_changes_nothing_the_rollout_computes() {
    let (_, with) = captured_rollout();
    let (_, without) = rollout(RolloutOptions::default());
    for (a, b) in with.iter().zip(&without) {
        assert_eq!(a.out.frame_ids, b.out.frame_ids, "step {}", a.out.step);
        let bits =
            |r: &uniworld_model::pipeline::runner::StepRecord| r.out.waypoints[0].iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(a), bits(b), "step {}: waypoints bit-identical", a.out.step);
        assert!(b.out.attention.is_none() && b.out.frame_attention.is_none(), "nothing captured when off");
    }
}

#[test]
fn captures_agree_with_a_recomputation_over_the_whole_sequence() {
    // no_cache recomputes every pass over the whole sequence so far: other code, same model.
    let (_, cached) = captured_rollout();
    let (_, full) = rollout(RolloutOptions { capture_attention: true, no_cache: true, ..Default::default() });
    for (a, b) in cached.iter().zip(&full) {
        for (x, y, what) in
            [(&a.out.attention, &b.out.attention, "action query"), (&a.out.frame_attention, &b.out.frame_attention, "frame pass")]
        {
            let (x, y) = (x.as_ref().unwrap(), y.as_ref().unwrap());
            assert_eq!((x.layers, x.heads, x.keys), (y.layers, y.heads, y.keys), "step {} {what}", a.out.step);
            let worst = x.probs.iter().zip(&y.probs).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
            assert!(worst < 1e-4, "step {} {what}: cached and recomputed attention differ by {worst}", a.out.step);
        }
    }
}
