//! KV-cache rollout equals full recompute; bad checkpoints fail with clear errors.

use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use uniworld_model::vla::checkpoint::{expected_tensors, load_model, load_model_from, save_safetensors};
use uniworld_model::vla::rollout::{scored_waypoints, FrameDecode, Rollout, RolloutOptions};
use uniworld_model::vla::scheme::Scheme;
use uniworld_model::vla::sequence::{SequenceBuilder, SequenceInputs};
use uniworld_model::vla::Config;

fn random_weights(cfg: &Config) -> HashMap<String, Tensor> {
    expected_tensors(cfg)
        .into_iter()
        .enumerate()
        .map(|(i, (k, shape))| {
            let t = Tensor::randn(0f32, 0.3, shape.as_slice(), &Device::Cpu).unwrap();
            let _ = i;
            (k, t)
        })
        .collect()
}

fn tiny_inputs(cfg: &Config) -> (uniworld_model::vla::sequence::Sequence, Tensor, Tensor) {
    let l = &cfg.layout;
    let code = |i: usize| (0..l.dynamic_tokens).map(|j| ((i * 7 + j * 3) % 64) as u32).collect::<Vec<_>>();
    let sys: Vec<u32> = (0..l.system_prompt_len as u32).collect();
    let usr: Vec<u32> = (0..l.user_prompt_len as u32).collect();
    let p1: Vec<_> = (0..l.prev_1s_dynamic_frames).map(code).collect();
    let p2: Vec<_> = (0..l.prev_2s_dynamic_frames).map(|i| code(i + 10)).collect();
    let ctx: Vec<u32> = (0..l.context_tokens as u32).map(|i| i % 64).collect();
    let slots: Vec<_> = (0..cfg.plan().len()).map(|i| code(i + 20)).collect();
    let seq = SequenceBuilder::new(cfg.tokens(), l)
        .build(
            cfg.scheme,
            &SequenceInputs {
                system_prompt: &sys,
                user_prompt: &usr,
                prev_1s_dynamic: &p1,
                prev_2s_context: &ctx,
                prev_2s_dynamic: &p2,
                current_context: &ctx,
                frame_slots: &slots,
            },
        )
        .unwrap();
    let ids = Tensor::new(seq.ids.as_slice(), &Device::Cpu).unwrap().unsqueeze(0).unwrap();
    let ego = Tensor::new(&[3.0f32, 0.1, 0.2, 0.0, 0.0, 1.0, 0.0, 0.0], &Device::Cpu).unwrap().unsqueeze(0).unwrap();
    (seq, ids, ego)
}

/// Every frame-action pair of one rollout.
fn all_steps(
    model: &uniworld_model::vla::UniWorldVla,
    seq: &uniworld_model::vla::sequence::Sequence,
    ids: &Tensor,
    ego: &Tensor,
    opts: RolloutOptions,
) -> Vec<uniworld_model::vla::rollout::StepOutput> {
    let mut r = Rollout::prefill(model, seq, ids, ego, opts).unwrap();
    let mut out = vec![];
    while !r.is_done() {
        out.push(r.step().unwrap());
    }
    out
}

#[test]
fn kv_cache_rollout_equals_full_recompute() {
    // Every scheme: its frame slots and action groups through the cache give what recomputing
    // the whole sequence gives.
    for scheme in Scheme::ALL {
        let cfg = Config::tiny().with_scheme(scheme);
        let model = load_model_from(random_weights(&cfg), "mem".as_ref(), &cfg, DType::F32, &Device::Cpu).unwrap();
        let (seq, ids, ego) = tiny_inputs(&cfg);
        let run = |no_cache: bool| all_steps(&model, &seq, &ids, &ego, RolloutOptions { no_cache, ..Default::default() });
        let (cached, full) = (run(false), run(true));
        let plan = cfg.plan();
        assert_eq!(cached.len(), plan.len(), "scheme {scheme}");
        let distinct: std::collections::HashSet<_> = cached.iter().map(|s| s.waypoints[0][0][0].to_bits()).collect();
        assert!(distinct.len() > 1, "scheme {scheme}: waypoints should vary across steps");
        for ((a, b), p) in cached.iter().zip(&full).zip(&plan) {
            assert_eq!(a.frame_ids, b.frame_ids, "scheme {scheme} step {}", a.step);
            assert_eq!((a.frame_tenths, &a.waypoint_tenths), (p.frame, &p.waypoints), "scheme {scheme} step {}", a.step);
            assert_eq!(a.waypoints[0].len(), p.waypoints.len(), "scheme {scheme}: one waypoint per query of the step");
            for (x, y) in a.waypoints[0].iter().flatten().zip(b.waypoints[0].iter().flatten()) {
                assert!((x - y).abs() < 1e-4, "scheme {scheme} step {}: {x} vs {y}", a.step);
            }
        }
        assert_eq!(
            cached.last().unwrap().kv_len,
            seq.len(),
            "scheme {scheme}: the final KV cache covers the whole sequence (E: 1755 at real size)"
        );
        assert_eq!(seq.len(), cfg.sequence_len(), "scheme {scheme}: Config::sequence_len");
        assert_eq!(scored_waypoints(&cfg, &cached)[0].len(), 8, "scheme {scheme}: 8 scored waypoints");
    }
}

#[test]
fn bad_checkpoints_give_clear_errors() {
    let cfg = Config::tiny();
    let dir = tempfile::tempdir().unwrap();
    let good = random_weights(&cfg);
    let check = |name: &str, tensors: &HashMap<String, Tensor>, needles: &[&str]| {
        let p = dir.path().join(name);
        save_safetensors(tensors, Some(&cfg), &p).unwrap();
        let e = load_model(&p, &cfg, DType::F32, &Device::Cpu).expect_err("must fail").to_string();
        for n in needles {
            assert!(e.contains(n), "`{e}` lacks `{n}`");
        }
        p
    };
    let mut missing = good.clone();
    missing.remove("showo.lm_head.bias");
    missing.remove("ego_mlps.0.weight");
    check(
        "missing.safetensors",
        &missing,
        &["missing.safetensors", "missing  showo.lm_head.bias", "missing  ego_mlps.0.weight", "2 problem"],
    );
    let mut shape = good.clone();
    shape.insert("pred_trajectory.weight".into(), Tensor::zeros((4, 16), DType::F32, &Device::Cpu).unwrap());
    check("shape.safetensors", &shape, &["pred_trajectory.weight", "expected [3, 16], found [4, 16]"]);
    let mut dtype = good.clone();
    dtype.insert("action_queries.weight".into(), Tensor::zeros((8, 32), DType::I64, &Device::Cpu).unwrap());
    check("dtype.safetensors", &dtype, &["action_queries.weight", "float"]);
    let mut extra = good.clone();
    extra.insert("surprise.weight".into(), Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap());
    let p = check("extra.safetensors", &extra, &["extra    surprise.weight"]);
    // Truncated file.
    let bytes = std::fs::read(&p).unwrap();
    let t = dir.path().join("truncated.safetensors");
    std::fs::write(&t, &bytes[..bytes.len() / 2]).unwrap();
    let e = load_model(&t, &cfg, DType::F32, &Device::Cpu).expect_err("truncated").to_string();
    assert!(e.contains("truncated.safetensors"), "{e}");
    // Not a checkpoint at all.
    let n = dir.path().join("notes.bin");
    std::fs::write(&n, b"hello, I am a text file and not a checkpoint").unwrap();
    let e = load_model(&n, &cfg, DType::F32, &Device::Cpu).expect_err("not a checkpoint").to_string();
    assert!(e.contains("notes.bin") && e.contains("neither a safetensors"), "{e}");
    // The good one loads.
    let g = dir.path().join("good.safetensors");
    save_safetensors(&good, Some(&cfg), &g).unwrap();
    assert!(load_model(&g, &cfg, DType::F32, &Device::Cpu).is_ok());
    // Same tensors, another model config: refused, naming the field.
    let mut other = cfg.clone();
    other.ego_in_action_queries = !cfg.ego_in_action_queries;
    let e = load_model(&g, &other, DType::F32, &Device::Cpu).expect_err("config differs").to_string();
    assert!(e.contains("good.safetensors") && e.contains("`ego_in_action_queries`: checkpoint true, preset false"), "{e}");
    let listing = uniworld_model::vla::checkpoint::inspect(&g).unwrap();
    assert!(
        listing.contains("records the model config it was trained with (`tiny`)") && listing.contains("matches preset `tiny`"),
        "{listing}"
    );
    // Saved without depth, loaded by a preset with depth: a depth-free model, not a mismatch.
    let mut with_depth = cfg.clone();
    with_depth.depth = Config::small().depth;
    let nodepth = dir.path().join("nodepth.safetensors");
    save_safetensors(&good, Some(&Config { depth: None, ..cfg.clone() }), &nodepth).unwrap();
    assert!(load_model(&nodepth, &with_depth, DType::F32, &Device::Cpu).unwrap().depth_encoder.is_none());
    // A file without the config (released checkpoints) loads with the preset's.
    let bare = dir.path().join("bare.safetensors");
    save_safetensors(&good, None, &bare).unwrap();
    assert!(load_model(&bare, &other, DType::F32, &Device::Cpu).is_ok());
}

#[test]
fn ego_in_action_queries_adds_the_ego_embedding_to_every_query_only_when_on() {
    let mut cfg = Config::tiny();
    assert!(cfg.ego_in_action_queries, "the small presets put the ego status in the queries");
    assert!(!Config::uniworld_vla().ego_in_action_queries, "upstream does not");
    let w = random_weights(&cfg);
    let ego = |v: f32| Tensor::new(&[v, 0.1, 0.2, 0.0, 0.0, 1.0, 0.0, 0.0], &Device::Cpu).unwrap().unsqueeze(0).unwrap();
    let queries = |cfg: &Config, v: f32| {
        let model = load_model_from(w.clone(), "mem".as_ref(), cfg, DType::F32, &Device::Cpu).unwrap();
        let q = model.action_query_embeddings(&ego(v)).unwrap();
        let shift = model.ego_mlp.forward(&ego(v)).unwrap();
        (
            q.squeeze(0).unwrap().to_vec2::<f32>().unwrap(),
            shift.squeeze(0).unwrap().to_vec1::<f32>().unwrap(),
            model.action_queries.to_vec2::<f32>().unwrap(),
        )
    };
    let (q, shift, base) = queries(&cfg, 3.0);
    for (k, row) in q.iter().enumerate() {
        for (j, x) in row.iter().enumerate() {
            assert!((x - (base[k][j] + shift[j])).abs() < 1e-5, "query {k}[{j}] = action_queries + ego_mlp(ego)");
        }
    }
    assert_ne!(q, queries(&cfg, 9.0).0, "another ego status, other queries");
    cfg.ego_in_action_queries = false;
    let (q_off, _, base) = queries(&cfg, 3.0);
    assert_eq!(q_off, base, "off: the queries are the learned rows alone");
    assert_eq!(q_off, queries(&cfg, 9.0).0);
}

#[test]
fn the_constant_velocity_prior_is_added_to_the_head_and_absent_upstream() {
    let mut cfg = Config::tiny();
    let mut w = random_weights(&cfg);
    // A head that outputs 0: the waypoints are then the prior itself.
    for k in ["pred_trajectory.weight", "pred_trajectory.bias"] {
        w.insert(k.into(), w[k].zeros_like().unwrap());
    }
    let (seq, ids, ego) = tiny_inputs(&cfg);
    let speed = (3.0f32 * 3.0 + 0.1 * 0.1).sqrt();
    let rollout = |cfg: &Config| {
        let model = load_model_from(w.clone(), "mem".as_ref(), cfg, DType::F32, &Device::Cpu).unwrap();
        let mut r = Rollout::prefill(&model, &seq, &ids, &ego, RolloutOptions::default()).unwrap();
        (0..8).map(|_| r.step().unwrap().waypoints[0][0]).collect::<Vec<_>>()
    };
    assert_eq!(cfg.waypoint_prior, uniworld_model::vla::config::WaypointPrior::ConstantVelocity);
    for (k, wp) in rollout(&cfg).iter().enumerate() {
        let want = [speed * 0.5 * (k + 1) as f32, 0.0, 0.0];
        assert!(wp.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5), "waypoint {k}: {wp:?} vs {want:?}");
    }
    // Scheme B's queries stand at 0.1 s steps: the prior follows their times.
    let b = cfg.clone().with_scheme(Scheme::B);
    let mut wb = random_weights(&b);
    for k in ["pred_trajectory.weight", "pred_trajectory.bias"] {
        wb.insert(k.into(), wb[k].zeros_like().unwrap());
    }
    let model = load_model_from(wb, "mem".as_ref(), &b, DType::F32, &Device::Cpu).unwrap();
    let (seq_b, ids_b, _) = tiny_inputs(&b);
    let mut r = Rollout::prefill(&model, &seq_b, &ids_b, &ego, RolloutOptions::default()).unwrap();
    for k in 0..40 {
        let wp = r.step().unwrap().waypoints[0][0];
        assert!((wp[0] - speed * 0.1 * (k + 1) as f32).abs() < 1e-5, "scheme B query {k}: {wp:?}");
    }
    cfg.waypoint_prior = uniworld_model::vla::config::WaypointPrior::None;
    assert!(rollout(&cfg).iter().all(|wp| wp == &[0.0; 3]), "no prior: the head alone");
    assert_eq!(
        Config::uniworld_vla().waypoint_prior,
        uniworld_model::vla::config::WaypointPrior::None,
        "the released model regresses absolute waypoints"
    );
}

#[test]
fn unweighted_frame_decode_adds_ln_alpha_over_beta_to_the_current_code_only() {
    let cfg = Config::tiny();
    let model = load_model_from(random_weights(&cfg), "mem".as_ref(), &cfg, DType::F32, &Device::Cpu).unwrap();
    let t = cfg.tokens();
    let range = t.generation_range();
    let n = cfg.layout.dynamic_tokens;
    let v = t.total_rows() as usize;
    let bonus = FrameDecode::Unweighted { alpha: 1.0, beta: 0.4 }.copy_bonus();
    assert!((bonus - 2.5f32.ln()).abs() < 1e-6);
    // Position j holds code j now; code 50 leads by `gap[j]` nats over it.
    let gaps = |j: usize| [0.5f32, 1.5, 0.0, -0.3][j % 4];
    let mut logits = vec![0f32; 30 * v];
    for j in 0..n {
        let row = &mut logits[(j + 1) * v..(j + 2) * v];
        row[(range.start + 50) as usize] = 3.0;
        row[(range.start + j as u32) as usize] = 3.0 - gaps(j);
    }
    let logits = Tensor::from_vec(logits, (1, 30, v), &Device::Cpu).unwrap();
    let input: Vec<Vec<u32>> = vec![std::iter::once(0).chain((0..n as u32).map(|c| range.start + c)).chain(std::iter::once(0)).collect()];
    let plain = model.greedy_frame(&logits, &input, 0.0).unwrap();
    let unweighted = model.greedy_frame(&logits, &input, bonus).unwrap();
    // The generation range alone (what a rollout's frame pass computes) decodes the same.
    let codes = model.code_columns(&logits).unwrap();
    assert_eq!(codes.dim(2).unwrap(), (range.end - range.start) as usize);
    assert_eq!(model.greedy_frame(&codes, &input, 0.0).unwrap(), plain);
    assert_eq!(model.greedy_frame(&codes, &input, bonus).unwrap(), unweighted);
    assert!(model.code_columns(&logits.narrow(2, 0, 7).unwrap()).is_err(), "logits of another width are refused");
    for j in 0..n {
        let (p, u) = (plain[0][j + 1] - range.start, unweighted[0][j + 1] - range.start);
        // argmax: the leader unless the current code leads (gap < 0); a tie goes to the lower id.
        let leader = if gaps(j) < 0.0 || (gaps(j) == 0.0 && j < 50) { j as u32 } else { 50 };
        assert_eq!(p, leader, "argmax at position {j}");
        // unweighted: the current code whenever it trails by less than ln 2.5 = 0.92.
        assert_eq!(u, if gaps(j) < bonus { j as u32 } else { 50 }, "unweighted at position {j}");
    }
    assert!(model.greedy_frame(&logits, &[vec![0; 5]], bonus).is_err(), "a malformed input frame is refused");
}

#[test]
fn a_huge_copy_bonus_repeats_the_current_frame_and_argmax_is_the_default() {
    let cfg = Config::tiny();
    let model = load_model_from(random_weights(&cfg), "mem".as_ref(), &cfg, DType::F32, &Device::Cpu).unwrap();
    let (seq, ids, ego) = tiny_inputs(&cfg);
    let run = |frame_decode: FrameDecode| all_steps(&model, &seq, &ids, &ego, RolloutOptions { frame_decode, ..Default::default() });
    let current: Vec<u32> = ids.narrow(1, seq.prefix_len() - 30, 30).unwrap().to_vec2::<u32>().unwrap().remove(0);
    let copies = run(FrameDecode::Unweighted { alpha: 1e30, beta: 1.0 });
    assert!(copies.iter().all(|s| s.frame_ids[0] == current), "every predicted frame is the current one");
    let argmax = run(FrameDecode::Argmax);
    assert!(argmax.iter().any(|s| s.frame_ids[0] != current), "random weights change some codes under argmax");
    let default = run(RolloutOptions::default().frame_decode);
    assert!(argmax.iter().zip(&default).all(|(a, b)| a.frame_ids == b.frame_ids));
}
