//! The MagVIT-v2 tokenizer and the depth path inside sessions: depth modes do what they claim,
//! tokenizer files load by preset and bad ones fail with the key named, bad depth is refused.

mod common;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::process::Command;
use uniworld_model::depth::DepthMode;
use uniworld_model::pipeline::codec::{DecodeContext, FrameCodec, TokenizerChoice};
use uniworld_model::pipeline::{load, prepare as pipeline};
use uniworld_model::tokenizer::{CompressiveMagvit, MagvitConfig, Parts};
use uniworld_model::vla::rollout::RolloutOptions;
use uniworld_model::vla::Config;
use uniworld_model::weights;

/// Frames and waypoints of a whole rollout of `scene` in `mode`.
fn rollout(
    model: &uniworld_model::vla::UniWorldVla,
    scene: &uniworld_model::world::Scene,
    mode: DepthMode,
) -> (Vec<Vec<u32>>, Vec<[f32; 3]>) {
    let mut codec = FrameCodec::load(&TokenizerChoice::Placeholder, &model.config, 0, DecodeContext::Causal).unwrap();
    let prep = pipeline::prepare(scene, &model.config, &mut codec, mode).unwrap();
    let mut roll = pipeline::start_rollout(model, &prep, mode, RolloutOptions::default()).unwrap();
    let (mut frames, mut wps) = (vec![], vec![]);
    while !roll.is_done() {
        let s = roll.step().unwrap();
        frames.push(s.frame_ids[0].clone());
        wps.push(s.waypoint_at_frame(0));
    }
    (frames, wps)
}

#[test]
fn upstream_release_depth_equals_no_depth_and_paper_depth_changes_the_rollout() {
    let cfg = Config::small();
    let (model, _) = load::load(&cfg, None, 5, DType::F32).unwrap();
    assert!(model.depth_encoder.is_some(), "small preset builds a depth encoder");
    let scene = uniworld_model::world::generate(2);
    let off = rollout(&model, &scene, DepthMode::Off);
    let release = rollout(&model, &scene, DepthMode::UpstreamRelease);
    let paper = rollout(&model, &scene, DepthMode::Paper);
    assert_eq!(off, release, "released inference discards the fusion: identical tokens and waypoints");
    let moved = off.1.iter().zip(&paper.1).map(|(a, b)| (a[0] - b[0]).abs() + (a[1] - b[1]).abs()).fold(0f32, f32::max);
    assert!(moved > 1e-4, "paper mode feeds fused embeddings: waypoints must change (max diff {moved})");
}

#[test]
fn depth_needs_depth_maps_and_rejects_nan() {
    let mut scene = uniworld_model::world::generate(1);
    let now = scene.meta.current_frame;
    scene.frames[now].depth[100] = f32::NAN;
    let err = pipeline::depth_tensor(&scene, &[now - 8, now]).unwrap_err().to_string();
    assert!(err.contains("NaN") && err.contains(&format!("frame {now}")), "{err}");
    scene.frames[now - 8].depth.clear();
    let err = pipeline::depth_tensor(&scene, &[now - 8, now]).unwrap_err().to_string();
    assert!(err.contains("no depth map") && err.contains("--depth off"), "{err}");
}

fn small_tokenizer_tensors() -> std::collections::HashMap<String, Tensor> {
    let cfg = MagvitConfig::small();
    let expected = weights::probe(|vb| CompressiveMagvit::load(&cfg, Parts::Full, vb)).unwrap();
    weights::random_tensors(&expected, 11).unwrap()
}

#[test]
fn tokenizer_round_trip_shapes_ranges_and_determinism() {
    let cfg = MagvitConfig::small();
    let tok =
        CompressiveMagvit::load(&cfg, Parts::Full, VarBuilder::from_tensors(small_tokenizer_tensors(), DType::F32, &Device::Cpu)).unwrap();
    let scene = uniworld_model::world::generate(4);
    let frames: Vec<&image::RgbImage> = scene.frames.iter().map(|f| &f.rgb).collect();
    let dynamic: Vec<image::RgbImage> = (0..scene.frames.len()).map(|i| scene.dynamic_frame(i).rgb).collect();
    let dy: Vec<&image::RgbImage> = dynamic.iter().collect();
    let tokenized = uniworld_model::tokenizer::history::tokenize_history(&tok, &frames, &dy, 19, 9, 9, &Device::Cpu).unwrap();
    let b = uniworld_model::tokenizer::history::tokenize_history(&tok, &frames, &dy, 19, 9, 9, &Device::Cpu).unwrap().codes;
    // The current pair's codes come from the same encode as the sequence's current context.
    let pair = &tokenized.current_pair;
    assert_eq!(pair[1], tokenized.codes.current_context);
    let a = tokenized.codes;
    let fresh = tok
        .encode_context(
            &uniworld_model::tokenizer::resize::images_to_tensor(&[frames[18], frames[19]], cfg.context_hw, &Device::Cpu).unwrap(),
        )
        .unwrap();
    assert_eq!(&fresh.codes, pair, "the current pair's codes equal a fresh encode of (h18, h19)");
    assert_eq!(a.prev_1s_dynamic, b.prev_1s_dynamic);
    assert_eq!(a.current_context, b.current_context);
    assert_eq!(a.prev_1s_dynamic.len(), 9);
    assert_eq!(a.current_context.len(), 16 * 28);
    assert!(a.prev_2s_dynamic.iter().all(|f| f.len() == 28 && f.iter().all(|&c| c < 512)));
    // Different frames give different codes (the encoder reads the image).
    assert_ne!(a.prev_1s_dynamic[0], a.current_dynamic);
    let ctx = tok.decode_context(&[a.prev_2s_context.clone(), a.current_context.clone()]).unwrap();
    assert_eq!(ctx.image.dims(), &[2, 3, 256, 448]);
    let img = tok.decode_dynamic(std::slice::from_ref(&a.current_dynamic), &ctx.cond_features).unwrap();
    assert_eq!(img.dims(), &[1, 3, 128, 224]);
    // The cond features alone are the whole decode's, bit for bit, for a fraction of its
    // convolutions (the levels above the last feature are not run).
    let pair = [a.prev_2s_context.clone(), a.current_context.clone()];
    let conv_flops = |p: &uniworld_model::profile::Profile| p.parts.iter().map(|(_, e)| e.flops).sum::<u64>();
    let (cond, only) = uniworld_model::profile::collect(|| tok.context_cond_features(&pair).unwrap());
    let (_, whole) = uniworld_model::profile::collect(|| tok.decode_context(&pair).unwrap());
    assert_eq!(cond.len(), ctx.cond_features.len());
    for (c, d) in cond.iter().zip(&ctx.cond_features) {
        assert_eq!(c.dims(), d.dims());
        assert_eq!(c.flatten_all().unwrap().to_vec1::<f32>().unwrap(), d.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    }
    assert!(conv_flops(&only) > 0 && 4 * conv_flops(&only) < conv_flops(&whole), "{} vs {}", conv_flops(&only), conv_flops(&whole));
    // Wrong sizes and out-of-range codes are refused with what was expected.
    let err = tok.encode_context(&Tensor::zeros((1, 3, 128, 224), DType::F32, &Device::Cpu).unwrap()).unwrap_err().to_string();
    assert!(err.contains("(N, 3, 256, 448)"), "{err}");
    let err = tok.encode_context(&Tensor::zeros((1, 1, 256, 448), DType::F32, &Device::Cpu).unwrap()).unwrap_err().to_string();
    assert!(err.contains("expected (N, 3"), "{err}");
    let err = tok.decode_context(&[vec![600; 448]]).unwrap_err().to_string();
    assert!(err.contains("outside the 512-entry codebook"), "{err}");
}

#[test]
fn tokenizer_files_load_by_preset_and_missing_tensors_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = small_tokenizer_tensors();
    let good = dir.path().join("tok.safetensors");
    candle_core::safetensors::save(&t, &good).unwrap();
    let out = dir.path().join("demo.rrd");
    let st = Command::new(env!("CARGO_BIN_EXE_uniworld"))
        .args(["demo", "--decode-context", "causal", "--tokenizer"])
        .arg(&good)
        .arg("--out")
        .arg(&out)
        .status()
        .unwrap();
    assert!(st.success() && out.exists());
    t.remove("dynamic_vq_model.decoder.cross_att_blocks.1.kv_pos_emb");
    let bad = dir.path().join("bad.safetensors");
    candle_core::safetensors::save(&t, &bad).unwrap();
    let out2 = dir.path().join("bad.rrd");
    let o = Command::new(env!("CARGO_BIN_EXE_uniworld")).args(["demo", "--tokenizer"]).arg(&bad).arg("--out").arg(&out2).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("bad.safetensors") && err.contains("missing  dynamic_vq_model.decoder.cross_att_blocks.1.kv_pos_emb"), "{err}");
    assert!(!out2.exists() && !dir.path().join("bad.rrd.partial").exists());
}

/// `--tokenizer-convs bf16` runs the MagVIT-v2's convolutions with bf16 operands on AMX where
/// the CPU has it, and the recording says so (f32 by default); where it has not, it is refused
/// with the reason and no file is left.
#[test]
fn bf16_tokenizer_convs_run_on_amx_and_the_recording_says_so_or_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let demo = |out: &std::path::Path, convs: &str| {
        Command::new(env!("CARGO_BIN_EXE_uniworld"))
            .args(["demo", "--tokenizer", "random", "--decode-context", "causal", "--tokenizer-convs", convs, "--out"])
            .arg(out)
            .output()
            .unwrap()
    };
    let f32_out = dir.path().join("f32.rrd");
    let o = demo(&f32_out, "f32");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(common::property(&f32_out, "tokenizer_convs"), "f32");
    let bf16_out = dir.path().join("bf16.rrd");
    let o = demo(&bf16_out, "bf16");
    let has_amx = std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|s| s.contains(" amx_bf16") && s.contains(" amx_tile"));
    if has_amx {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(common::property(&bf16_out, "tokenizer_convs").starts_with("bf16"));
    } else {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("--tokenizer-convs bf16") && err.contains("AMX"), "{err}");
        assert!(!bf16_out.exists());
    }
}

/// The released-size tokenizer (207.8 M parameters) encodes and decodes one frame at each
/// resolution. Opt-in (minutes on 2 cores): `cargo test --release -- --ignored released`.
#[test]
#[ignore]
fn released_size_tokenizer_encodes_and_decodes_one_frame() {
    let cfg = MagvitConfig::released();
    let expected = weights::probe(|vb| CompressiveMagvit::load(&cfg, Parts::Full, vb)).unwrap();
    assert_eq!(expected.len(), 904, "spec §10.1: 904 tensors");
    let n: usize = expected.iter().map(|e| e.shape.iter().product::<usize>()).sum();
    assert!((n as f64 / 1e6 - 207.81).abs() < 0.01, "{n} elements");
    let tok = CompressiveMagvit::load(
        &cfg,
        Parts::Full,
        VarBuilder::from_tensors(weights::random_tensors(&expected, 1).unwrap(), DType::F32, &Device::Cpu),
    )
    .unwrap();
    let ctx = tok.encode_context(&Tensor::rand(-1f32, 1.0, (2, 3, 256, 448), &Device::Cpu).unwrap()).unwrap();
    assert_eq!(ctx.codes[0].len(), 448);
    let dy = tok.encode_dynamic(&Tensor::rand(-1f32, 1.0, (1, 3, 128, 224), &Device::Cpu).unwrap(), &ctx.cond_features).unwrap();
    assert_eq!(dy.codes[0].len(), 28);
    let rec = tok.reconstruct(&ctx.codes, &dy.codes).unwrap();
    assert_eq!(rec.dims(), &[3, 3, 128, 224]);
}
