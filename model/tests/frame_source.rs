//! `--b-frames ground-truth`: a teacher-forced rollout feeds the tokenised ground-truth frames
//! into its frame slots, not the frames it predicted — and its plan changes with them.

use uniworld_model::depth::common::DepthMode;
use uniworld_model::pipeline::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use uniworld_model::pipeline::load;
use uniworld_model::pipeline::prepare::{ground_truth_slot_codes, prepare, Prepared};
use uniworld_model::pipeline::runner::Runner;
use uniworld_model::vla::config::Config;
use uniworld_model::vla::model::UniWorldVla;
use uniworld_model::vla::rollout::RolloutOptions;
use uniworld_model::world::Scene;

/// The shipped no-depth model, seed 11's scene, its codec and prepared inputs.
fn setup() -> (Config, UniWorldVla, Scene, FrameCodec, Prepared) {
    let cfg = Config::small();
    let (model, _) = load::load(&cfg, Some(&load::checkpoints_dir().join(load::SHIPPED_NO_DEPTH)), 0, candle_core::DType::F32).unwrap();
    let scene = uniworld_model::world::generate(11);
    let mut codec = FrameCodec::load(&TokenizerChoice::Placeholder, &cfg, 0, DecodeContext::Causal).unwrap();
    let prepared = prepare(&scene, &cfg, &mut codec, DepthMode::Off).unwrap();
    (cfg, model, scene, codec, prepared)
}

#[test]
fn ground_truth_frames_are_what_the_slots_get() {
    let (cfg, model, scene, mut codec, prepared) = setup();
    let gt = ground_truth_slot_codes(&scene, &cfg, &mut codec, &prepared).unwrap();
    assert_eq!(gt.len(), cfg.plan().len() - 1, "one slot per step but the last");
    let tokens = cfg.tokens();
    let run = |feed: Option<Vec<Vec<u32>>>| {
        let runner = Runner::start(&model, &prepared, DepthMode::Off, RolloutOptions::default()).unwrap();
        let mut runner = match feed {
            Some(slots) => runner.feeding(slots),
            None => runner,
        };
        let mut steps = Vec::new();
        while !runner.is_done() {
            steps.push(runner.step().unwrap());
        }
        steps
    };
    let forced = run(Some(gt.clone()));
    let imagined = run(None);
    for (k, s) in forced.iter().enumerate() {
        match (&s.out.fed_frame_ids, gt.get(k)) {
            (Some(fed), Some(codes)) => assert_eq!(fed[0], tokens.dynamic_frame_ids(codes), "step {}: the GT frame was fed", k + 1),
            (None, None) => {}
            (fed, codes) => panic!("step {}: fed {fed:?}, ground truth {codes:?}", k + 1),
        }
    }
    // Without forcing, each slot gets the frame the step predicted.
    for s in &imagined[..imagined.len() - 1] {
        assert_eq!(s.out.fed_frame_ids.as_ref().unwrap()[0], s.out.frame_ids[0]);
    }
    // The same first step (nothing fed yet), then the plans part.
    assert_eq!(forced[0].out.waypoints, imagined[0].out.waypoints);
    assert!(forced.iter().zip(&imagined).any(|(a, b)| a.out.waypoints != b.out.waypoints), "the fed frames steer the plan");
}

#[test]
fn hidden_imagined_frames_get_no_attention_from_the_action_queries() {
    let (_, model, _, _, prepared) = setup();
    let prefix_len = prepared.sequence.prefix_len();
    let imagined: Vec<std::ops::Range<usize>> = prepared
        .sequence
        .segments
        .iter()
        .filter(|s| s.kind == uniworld_model::vla::sequence::SegmentKind::FrameSlot && s.start >= prefix_len)
        .map(|s| s.start..s.end())
        .collect();
    let run = |hide: bool| {
        let opts = RolloutOptions { capture_attention: true, hide_imagined_frames: hide, ..Default::default() };
        let mut runner = Runner::start(&model, &prepared, DepthMode::Off, opts).unwrap();
        let mut steps = Vec::new();
        while !runner.is_done() {
            steps.push(runner.step().unwrap());
        }
        steps
    };
    let (hidden, seen) = (run(true), run(false));
    let mass = |s: &uniworld_model::pipeline::runner::Step| -> f32 {
        // Every layer and head, not only their average.
        let a = s.out.attention.as_ref().unwrap();
        let heads = (0..a.layers).flat_map(|l| (0..a.heads).map(move |h| (l, h)));
        heads.map(|(l, h)| imagined.iter().flat_map(|q| q.clone()).filter_map(|p| a.row(l, h).get(p)).sum::<f32>()).sum()
    };
    for (k, (h, s)) in hidden.iter().zip(&seen).enumerate() {
        assert_eq!(mass(h), 0.0, "step {}: hidden slots get no attention", k + 1);
        if k >= 1 {
            assert!(mass(s) > 0.0, "step {}: visible slots do get attention", k + 1);
        }
    }
    // Step 1 sees no imagined slot either way; the frames are still imagined alike there.
    assert_eq!(hidden[0].out.waypoints, seen[0].out.waypoints);
    assert_eq!(hidden[0].out.frame_ids, seen[0].out.frame_ids);
    assert!(hidden.iter().zip(&seen).any(|(a, b)| a.out.waypoints != b.out.waypoints), "hiding the imagined future changes the plan");
}
