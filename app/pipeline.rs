//! From a scene and a model to rollout inputs: tokenised history, the scheme-E sequence,
//! the ego feature; and deterministic random-weight models for running without a checkpoint.

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use uniworld_model::vla::checkpoint::{expected_tensors, load_model, load_model_from};
use uniworld_model::vla::patch_codes::{CodeColors, EncodedFrame, PatchCodes};
use uniworld_model::vla::sequence::{Sequence, SequenceBuilder, SequenceInputs};
use uniworld_model::vla::{Config, UniWorldVla};
use uniworld_model::world::scene::{Scene, HISTORY_FRAMES};

/// Where the weights came from, for the recording's properties.
#[derive(Debug, Clone)]
pub struct Provenance {
    pub checkpoint: String,
    pub sha256: String,
    pub random_init: bool,
}

/// Deterministic random weights for a preset (N(0, 0.02) matrices, zero biases, unit norms).
pub fn random_tensors(cfg: &Config, seed: u64) -> Result<HashMap<String, Tensor>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let normal = Normal::new(0.0f32, 0.02).expect("valid normal");
    let mut out = HashMap::new();
    let mut keys = expected_tensors(cfg);
    keys.sort();
    for (name, shape) in keys {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = if name.ends_with("layernorm.weight") {
            vec![1.0; n]
        } else if name.ends_with(".bias") {
            vec![0.0; n]
        } else {
            (0..n).map(|_| normal.sample(&mut rng)).collect()
        };
        out.insert(name, Tensor::from_vec(data, shape, &Device::Cpu)?);
    }
    Ok(out)
}

/// Loads `checkpoint`, or builds random weights when `None`.
pub fn load(cfg: &Config, checkpoint: Option<&Path>, seed: u64, dtype: DType) -> Result<(UniWorldVla, Provenance)> {
    match checkpoint {
        Some(p) => {
            let model = load_model(p, cfg, dtype, &Device::Cpu)?;
            let sha = sha256_file(p)?;
            Ok((model, Provenance { checkpoint: p.display().to_string(), sha256: sha, random_init: false }))
        }
        None => {
            let t = random_tensors(cfg, seed)?;
            let name = PathBuf::from(format!("random-init:{}:seed{seed}", cfg.name));
            let model = load_model_from(t, &name, cfg, dtype, &Device::Cpu)?;
            Ok((model, Provenance { checkpoint: name.display().to_string(), sha256: "none (random weights)".into(), random_init: true }))
        }
    }
}

pub fn sha256_file(p: &Path) -> Result<String> {
    let mut f = std::fs::File::open(p).with_context(|| format!("opening {}", p.display()))?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(format!("{:x}", h.finalize()))
}

/// Fixed prompt ids for presets without a text tokenizer: the right counts, values in range.
pub fn placeholder_prompts(cfg: &Config) -> (Vec<u32>, Vec<u32>) {
    let v = cfg.vocab.text_vocab;
    let sys = (0..cfg.layout.system_prompt_len as u32).map(|i| (i * 7 + 3) % v).collect();
    let usr = (0..cfg.layout.user_prompt_len as u32).map(|i| (i * 11 + 5) % v).collect();
    (sys, usr)
}

/// Everything a rollout of one scene needs.
pub struct Prepared {
    pub sequence: Sequence,
    pub ids: Tensor,
    pub ego: Tensor,
    pub ego_feature: [f32; 8],
    /// Dynamic-resolution history frames t-1.9 .. t with their codes.
    pub history_codes: Vec<EncodedFrame>,
    /// Codes of the ground-truth future frames t+0.5 .. t+4.0 (dynamic grid).
    pub future_codes: Vec<EncodedFrame>,
    pub code_colors: CodeColors,
    pub tokenizer: &'static str,
}

pub fn prepare(scene: &Scene, cfg: &Config) -> Result<Prepared> {
    let l = &cfg.layout;
    let dyn_q = PatchCodes::new(cfg.vocab.dynamic_size);
    let ctx_q = PatchCodes::new(cfg.vocab.codebook_size);
    let (dr, dc) = l.dynamic_grid;
    let (cr, cc) = l.context_grid;
    let dynamic: Vec<_> = (0..scene.frames.len()).map(|i| scene.dynamic_frame(i)).collect();
    let history_codes: Vec<EncodedFrame> = (0..HISTORY_FRAMES).map(|i| dyn_q.encode(&dynamic[i].rgb, dr, dc)).collect();
    let now = scene.meta.current_frame;
    let future_codes: Vec<EncodedFrame> = (1..=l.actions).map(|k| dyn_q.encode(&dynamic[now + 5 * k].rgb, dr, dc)).collect();
    let mut code_colors = CodeColors::default();
    history_codes.iter().for_each(|f| code_colors.add(f));
    let ctx = |i: usize| ctx_q.encode(&scene.frames[i].rgb, cr, cc).codes;
    let (sys, usr) = placeholder_prompts(cfg);
    let n1 = l.prev_1s_dynamic_frames;
    let n2 = l.prev_2s_dynamic_frames;
    let prev1: Vec<Vec<u32>> = (0..n1).map(|i| history_codes[i].codes.clone()).collect();
    let prev2: Vec<Vec<u32>> = (now - n2..now).map(|i| history_codes[i].codes.clone()).collect();
    let mut slots = vec![vec![0u32; l.dynamic_tokens]; l.actions];
    slots[0] = history_codes[now].codes.clone();
    let seq = SequenceBuilder::new(cfg.tokens(), l)
        .scheme_e(&SequenceInputs {
            system_prompt: &sys,
            user_prompt: &usr,
            prev_1s_dynamic: &prev1,
            prev_2s_context: &ctx(now - 8),
            prev_2s_dynamic: &prev2,
            current_context: &ctx(now),
            frame_slots: &slots,
        })
        .map_err(|e| anyhow::anyhow!("building the sequence: {e}"))?;
    let ids = Tensor::new(seq.ids.as_slice(), &Device::Cpu)?.unsqueeze(0)?;
    let ego_feature = scene.meta.ego_status.feature();
    let ego = Tensor::new(&ego_feature, &Device::Cpu)?.unsqueeze(0)?;
    Ok(Prepared { sequence: seq, ids, ego, ego_feature, history_codes, future_codes, code_colors, tokenizer: uniworld_model::vla::patch_codes::NAME })
}
