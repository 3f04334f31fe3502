//! The upstream parity fixtures (../shared/fixtures/parity) must pass.

use std::path::PathBuf;
use uniworld_model::parity;

fn fixtures() -> PathBuf {
    std::env::var_os("UNIWORLD_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures/parity"))
}

fn run(kind: &str) {
    let dir = fixtures();
    assert!(dir.is_dir(), "fixture folder {} not found (set UNIWORLD_FIXTURES)", dir.display());
    let reports = parity::run_dir(&dir, Some(&[kind.to_string()])).expect("fixtures run");
    println!("{}", parity::format_reports(&reports));
    assert!(reports.iter().all(|r| r.passed()), "{}", parity::format_reports(&reports));
}

#[test]
fn backbone_training_pass_and_kv_cache_generation_match_upstream() {
    run("backbone");
}

#[test]
fn real_size_scheme_e_mask_matches_bit_for_bit() {
    run("mask");
}

#[test]
fn losses_match_upstream() {
    run("losses");
}

#[test]
fn tokenizer_codes_latents_and_reconstructions_match_upstream() {
    run("tokenizer");
}

#[test]
fn depth_encoders_fusion_and_residual_net_match_upstream() {
    run("depth");
}
