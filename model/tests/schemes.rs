//! The generation schemes (paper Table 4): each layout's steps, queries and sequence, and the
//! waypoints that are scored.

use uniworld_model::vla::scheme::{waypoint_tenths, Scheme};
use uniworld_model::vla::sequence::{SegmentKind, SequenceBuilder, SequenceInputs};
use uniworld_model::vla::Config;

#[test]
fn every_scheme_predicts_each_2hz_waypoint_and_feeds_its_own_frames_back() {
    for scheme in Scheme::ALL {
        let plan = scheme.plan(8);
        let mut input = 0;
        for (k, p) in plan.iter().enumerate() {
            assert_eq!(p.input, input, "scheme {scheme} step {k}: a slot holds the frame the step before predicted (slot 0: t)");
            assert!(p.frame > p.input, "scheme {scheme} step {k}: frames move forward");
            assert!(p.waypoints.contains(&p.frame), "scheme {scheme} step {k}: a waypoint at the frame's time");
            input = p.frame;
        }
        assert_eq!(input, 40, "scheme {scheme}: 4 s horizon");
        let times: Vec<u32> = plan.iter().flat_map(|p| p.waypoints.clone()).collect();
        for t in waypoint_tenths(8) {
            assert!(times.contains(&t), "scheme {scheme}: no prediction at t+{t}/10 s");
        }
        assert_eq!(scheme.queries(8), times.len());
        assert_eq!(scheme.scored_queries(8).len(), 8);
    }
}

#[test]
fn scheme_shapes_follow_their_names() {
    let frames = |s: Scheme| s.plan(8).iter().map(|p| p.frame).collect::<Vec<_>>();
    assert_eq!(frames(Scheme::E), vec![5, 10, 15, 20, 25, 30, 35, 40], "E: 2 Hz frames");
    assert_eq!(
        Scheme::E.plan(8).iter().map(|p| p.waypoints.clone()).collect::<Vec<_>>(),
        (1..=8).map(|k| vec![5 * k]).collect::<Vec<_>>(),
        "E: one waypoint per frame"
    );
    assert_eq!(frames(Scheme::A), vec![10, 20, 30, 40], "A: 1 Hz frames");
    assert!(Scheme::A.plan(8).iter().all(|p| p.waypoints.len() == 2), "A: 2 Hz actions, two per frame");
    assert_eq!(frames(Scheme::B), (1..=40).collect::<Vec<_>>(), "B: 10 Hz");
    assert_eq!(frames(Scheme::C), (1..=10).chain([15, 20, 25, 30, 35, 40]).collect::<Vec<_>>(), "C: dense first second, then 2 Hz");
    let d = Scheme::D.plan(8);
    assert_eq!(d[0].waypoints, vec![5, 10], "D: the next 1 s after each frame");
    assert_eq!(d[7].waypoints, vec![40], "D: clipped at the horizon");
    // D predicts t+1.0 s twice (steps 0 and 1): the later, better-informed one is scored.
    assert_eq!(Scheme::D.scored_queries(8)[1], 2);
    assert_eq!(Scheme::E.scored_queries(8), (0..8).collect::<Vec<_>>());
    assert_eq!(Scheme::B.scored_queries(8), vec![4, 9, 14, 19, 24, 29, 34, 39]);
}

#[test]
fn scheme_sequences_have_one_query_per_waypoint_and_e_is_upstream_layout() {
    let cfg = Config::small();
    let l = &cfg.layout;
    for scheme in Scheme::ALL {
        let cfg = cfg.clone().with_scheme(scheme);
        let slots = vec![vec![1u32; l.dynamic_tokens]; cfg.plan().len()];
        let (sys, usr) = (vec![0u32; l.system_prompt_len], vec![0u32; l.user_prompt_len]);
        let d = vec![vec![2u32; l.dynamic_tokens]; 9];
        let c = vec![3u32; l.context_tokens];
        let inputs = SequenceInputs {
            system_prompt: &sys,
            user_prompt: &usr,
            prev_1s_dynamic: &d,
            prev_2s_context: &c,
            prev_2s_dynamic: &d,
            current_context: &c,
            frame_slots: &slots,
        };
        let seq = SequenceBuilder::new(cfg.tokens(), l).build(scheme, &inputs).unwrap();
        assert_eq!(seq.len(), cfg.sequence_len(), "scheme {scheme}");
        assert_eq!(seq.action_query_positions().len(), scheme.queries(8), "scheme {scheme}");
        assert!(
            cfg.action_queries >= scheme.queries(8) && cfg.phi.max_position_embeddings >= seq.len(),
            "scheme {scheme}: queries and RoPE positions fit"
        );
        assert_eq!(seq.prefix_len(), 1491 + 30, "scheme {scheme}: the prompt and history are the same in every scheme");
        if scheme == Scheme::E {
            assert_eq!(seq.len(), 1755, "E: upstream's navsim_alt length");
            assert_eq!(cfg, Config::small(), "E is the preset itself");
            assert!(seq.find(SegmentKind::ActionGroup).all(|s| s.len == 3), "E: action triples");
        }
        // A wrong slot count names the scheme.
        let e = SequenceBuilder::new(cfg.tokens(), l)
            .build(scheme, &SequenceInputs { frame_slots: &slots[1..], ..inputs.clone() })
            .unwrap_err();
        assert!(e.contains(&format!("scheme {scheme}")), "{e}");
    }
    assert_eq!("b".parse::<Scheme>().unwrap(), Scheme::B);
    assert!("F".parse::<Scheme>().unwrap_err().contains("A, B, C, D, E"));
}
