//! The trained patch decoder (the placeholder tokenizer's conditional decoder): its stage trains
//! and lowers the frame error, resumes, the same seed gives the same file, `--tokenizer
//! patch:FILE` decodes a recording with it (and a file of something else is refused with the
//! file named), and the shipped decoder beats copying the context frame on held-out scenes.

mod common;

use common::property;
use std::process::Command;
use uniworld_model::pipeline::codec::TokenizerChoice;
use uniworld_model::train::TrainConfig;
use uniworld_model::train::TrainSpec;
use uniworld_model::vla::Config;

fn spec(out: &std::path::Path, steps: usize, resume: bool) -> TrainSpec {
    TrainSpec {
        train_seeds: (0, 2),
        val_seeds: (1000, 1001),
        resume,
        log_every: 1,
        ..TrainSpec::new(
            Config::preset("small").unwrap(),
            TrainConfig { steps, batch: 4, lr: 3e-3, warmup: 2, ..Default::default() },
            out.to_path_buf(),
        )
    }
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

#[test]
fn the_decoder_stage_lowers_the_frame_error_resumes_and_is_reproducible() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pd.safetensors");
    let card = uniworld_model::train::patch_decoder::run(&spec(&out, 24, false), &uniworld_model::progress::Silent).unwrap();
    let losses: Vec<f64> = card.curve.iter().map(|s| s.loss).collect();
    assert_eq!(losses.len(), 24);
    // Step 1 is "copy the context" (the head starts at zero); per-batch noise is large (the gap
    // to the target ranges over 0.5 … 4 s), so compare means of the first and last six.
    assert!(mean(&losses[18..]) < 0.8 * mean(&losses[..6]), "frame MSE {losses:?}");
    let val = card.decoder_val.as_ref().expect("the card holds the held-out PSNR per horizon");
    assert_eq!(val.horizons_s, vec![0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]);
    assert!(val.psnr_copy.iter().all(|p| p.is_finite() && *p > 10.0));
    let resumed = uniworld_model::train::patch_decoder::run(&spec(&out, 30, true), &uniworld_model::progress::Silent).unwrap();
    assert_eq!(resumed.steps_done, 30);
    assert_eq!(resumed.curve[..24], card.curve[..], "the curve continues");
    let again = dir.path().join("again.safetensors");
    uniworld_model::train::patch_decoder::run(&spec(&again, 3, false), &uniworld_model::progress::Silent).unwrap();
    let twice = dir.path().join("twice.safetensors");
    uniworld_model::train::patch_decoder::run(&spec(&twice, 3, false), &uniworld_model::progress::Silent).unwrap();
    assert!(std::fs::read(&again).unwrap() == std::fs::read(&twice).unwrap(), "two runs from one seed differ");
}

#[test]
fn a_recording_decodes_with_the_decoder_file_it_names_and_a_wrong_file_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let dec = dir.path().join("pd.safetensors");
    uniworld_model::train::patch_decoder::run(&spec(&dec, 2, false), &uniworld_model::progress::Silent).unwrap();
    let rrd = dir.path().join("demo.rrd");
    let o = Command::new(env!("CARGO_BIN_EXE_uniworld"))
        .args(["demo", "--decode-context", "causal", "--tokenizer"])
        .arg(format!("patch:{}", dec.display()))
        .arg("--out")
        .arg(&rrd)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let tokenizer = property(&rrd, "tokenizer");
    // By its file name (the SHA-256 identifies it), not this machine's absolute path.
    assert!(
        tokenizer.contains("trained conditional decoder")
            && tokenizer.contains("from pd.safetensors")
            && !tokenizer.contains(&dir.path().display().to_string()),
        "the recording names the decoder file: {tokenizer}"
    );
    // A VLA checkpoint is not a patch decoder: refused, the file and a missing key named.
    let vla = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/small-nodepth.safetensors");
    let o = Command::new(env!("CARGO_BIN_EXE_uniworld"))
        .args(["demo", "--tokenizer"])
        .arg(format!("patch:{}", vla.display()))
        .arg("--out")
        .arg(dir.path().join("bad.rrd"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("small-nodepth.safetensors")
            && err.contains("not a patch decoder")
            && err.contains("head.weight"),
        "{err}"
    );
    assert!(!dir.path().join("bad.rrd").exists());
}

#[test]
fn the_shipped_decoder_beats_copying_the_context_on_held_out_scenes() {
    use uniworld_model::pipeline::codec::{DecodeContext, FrameCodec};
    use uniworld_model::pipeline::load::shipped_patch_decoder;
    let cfg = Config::preset("small").unwrap();
    let mut codec =
        FrameCodec::load(&TokenizerChoice::Patch(Some(shipped_patch_decoder().unwrap())), &cfg, 0, DecodeContext::Causal).unwrap();
    let (mut true_codes, mut copy) = (vec![0.0; 8], vec![0.0; 8]);
    let seeds = 3000..3004u64;
    for seed in seeds.clone() {
        let scene = uniworld_model::world::generate(seed);
        let now = scene.meta.current_frame;
        let dynamic: Vec<image::RgbImage> = (0..scene.frames.len()).map(|i| scene.dynamic_frame(i).rgb).collect();
        let frames: Vec<(u32, usize)> = (1..=8).map(|k| (5 * k, 0)).collect();
        let codes = codec.future_codes(&scene, &dynamic, &cfg, &frames).unwrap();
        for k in 0..8 {
            let gt = &dynamic[now + 5 * (k + 1)];
            let decoded = codec.decode(&scene, 5 * (k as u32 + 1), &codes[k], &cfg).unwrap();
            true_codes[k] += uniworld_model::metrics::video::psnr(&decoded, gt);
            copy[k] += uniworld_model::metrics::video::psnr(&dynamic[now], gt);
        }
    }
    // From t+1.0 s on, the true codes decoded over frame t beat frame t itself.
    for k in 1..8 {
        assert!(
            true_codes[k] > copy[k],
            "t+{:.1} s: decoded {:.2} dB vs copy {:.2} dB",
            0.5 * (k + 1) as f64,
            true_codes[k] / 4.0,
            copy[k] / 4.0
        );
    }
}
