//! The frame tokenizer a session runs: the MagVIT-v2 (from a file, or random weights) or the
//! named placeholder. It tokenises a scene's history the way upstream's lists do and decodes
//! predicted frames with a chosen context pair.

use crate::bail;
use crate::error::{Context, Result};
use crate::tokenizer::history::{context_pair, decode_pair_second, tokenize_history, HistoryCodes};
use crate::tokenizer::placeholder::{CodeColors, EncodedFrame, PatchCodes, PatchDecoder};
use crate::tokenizer::resize::{images_to_tensor, tensor_to_images};
use crate::tokenizer::{CompressiveMagvit, MagvitConfig, Parts};
use crate::vla::Config;
use crate::weights;
use crate::world::scene::Scene;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use image::RgbImage;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Which tokenizer to run (CLI `--tokenizer`).
#[derive(Debug, Clone, PartialEq)]
pub enum TokenizerChoice {
    /// The stand-in patch quantiser, decoded by shifting cell colours (no weights needed).
    Placeholder,
    /// The stand-in patch quantiser decoded by its trained conditional decoder: the shipped
    /// `checkpoints/patch-decoder.safetensors`, or this file.
    Patch(Option<PathBuf>),
    /// A MagVIT-v2 preset with seeded random weights.
    Random(String),
    /// A MagVIT-v2 safetensors file (`tokenizer/diffusion_pytorch_model.safetensors` layout).
    File(PathBuf),
}

impl std::str::FromStr for TokenizerChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "placeholder" => TokenizerChoice::Placeholder,
            "patch" => TokenizerChoice::Patch(None),
            s if s.starts_with("patch:") => TokenizerChoice::Patch(Some(PathBuf::from(&s["patch:".len()..]))),
            s if s.starts_with("random") => TokenizerChoice::Random(s.strip_prefix("random:").unwrap_or("small").to_string()),
            s => TokenizerChoice::File(PathBuf::from(s)),
        })
    }
}

/// Whether `cfg`'s dynamic codes are those the shipped decoder reads (preset `small`'s: the
/// codebook size and grid).
fn shipped_decoder_fits(cfg: &Config) -> bool {
    let small = Config::preset("small").expect("preset small");
    (cfg.vocab.dynamic_size, cfg.layout.dynamic_grid) == (small.vocab.dynamic_size, small.layout.dynamic_grid)
}

/// Which context pair decodes predicted frame k (spec §7.6, §12).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecodeContext {
    /// As upstream's evaluation: the ground-truth context pair of the second the frame's slot
    /// input lies in (scheme E's frame k: floor((k-1)/2)), future frames included.
    UpstreamEval,
    /// Only what the model saw: the pair (t-0.1, t) for every step.
    Causal,
}

impl std::str::FromStr for DecodeContext {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "upstream-eval" => Ok(DecodeContext::UpstreamEval),
            "causal" => Ok(DecodeContext::Causal),
            _ => Err(format!("unknown decode context `{s}` (known: upstream-eval, causal)")),
        }
    }
}

impl DecodeContext {
    pub fn describe(self) -> &'static str {
        match self {
            DecodeContext::UpstreamEval => "upstream-eval: frame k decoded with the ground-truth context pair (t+s-0.1, t+s), s = floor((k-1)/2) (future frames for k >= 3)",
            DecodeContext::Causal => "causal: every frame decoded with the observed context pair (t-0.1, t)",
        }
    }

    /// The second whose context pair decodes the predicted frame at `tenths` after t.
    pub fn pair_second(self, tenths: u32) -> usize {
        match self {
            DecodeContext::UpstreamEval => decode_pair_second(tenths),
            DecodeContext::Causal => 0,
        }
    }
}

/// The context pair of second `s`, which must lie inside the scene.
fn checked_pair(scene: &Scene, tenths: u32, s: usize) -> Result<[usize; 2]> {
    let pair = context_pair(scene.meta.current_frame, s);
    if pair[1] >= scene.frames.len() {
        bail!(
            "decoding the frame at t+{:.1} s needs context frame {} but the scene has {} frames",
            tenths as f64 / 10.0,
            pair[1],
            scene.frames.len()
        );
    }
    Ok(pair)
}

/// What decoding derives from a scene's context pair of second s, kept for that scene only.
pub struct PairCache<T> {
    scene: String,
    by_second: HashMap<usize, T>,
}

impl<T> Default for PairCache<T> {
    fn default() -> Self {
        Self { scene: String::new(), by_second: HashMap::new() }
    }
}

impl<T> PairCache<T> {
    /// Forgets what another scene left.
    fn for_scene(&mut self, scene: &Scene) -> &mut HashMap<usize, T> {
        if self.scene != scene.meta.name {
            self.scene = scene.meta.name.clone();
            self.by_second.clear();
        }
        &mut self.by_second
    }

    fn insert(&mut self, scene: &Scene, s: usize, v: T) {
        self.for_scene(scene).insert(s, v);
    }

    fn get(&self, scene: &Scene, s: usize) -> Option<&T> {
        (self.scene == scene.meta.name).then(|| self.by_second.get(&s)).flatten()
    }

    fn get_or_try_insert(&mut self, scene: &Scene, s: usize, make: impl FnOnce() -> Result<T>) -> Result<&T> {
        self.for_scene(scene);
        if let std::collections::hash_map::Entry::Vacant(e) = self.by_second.entry(s) {
            let v = make()?;
            e.insert(v);
        }
        Ok(&self.by_second[&s])
    }
}

pub enum FrameCodec {
    /// The patch quantiser; `decoder`: its trained decoder and where it came from (else the
    /// colour-shift decoding).
    Placeholder {
        dynamic: PatchCodes,
        context: PatchCodes,
        colors: CodeColors,
        decoder: Option<(Box<PatchDecoder>, String)>,
        decode: DecodeContext,
        bases: PairCache<(RgbImage, EncodedFrame)>,
    },
    Magvit {
        model: Box<CompressiveMagvit>,
        source: String,
        decode: DecodeContext,
        pair_cache: PairCache<Vec<Tensor>>,
        /// Context codes of the current pair, from tokenising the history (decoding second 0
        /// starts from them instead of encoding the pair again).
        history_pair: PairCache<Vec<Vec<u32>>>,
    },
}

fn check_fits(tok: &MagvitConfig, cfg: &Config, source: &str) -> Result<()> {
    let l = &cfg.layout;
    let problems: Vec<String> = [
        (
            tok.codebook_size() as u32 != cfg.vocab.codebook_size,
            format!("{} codes vs the model's context codebook of {}", tok.codebook_size(), cfg.vocab.codebook_size),
        ),
        (
            tok.codebook_size() as u32 != cfg.vocab.dynamic_size,
            format!("{} codes vs the model's dynamic codebook of {}", tok.codebook_size(), cfg.vocab.dynamic_size),
        ),
        (tok.context_grid() != l.context_grid, format!("context grid {:?} vs the layout's {:?}", tok.context_grid(), l.context_grid)),
        (tok.dynamic_grid() != l.dynamic_grid, format!("dynamic grid {:?} vs the layout's {:?}", tok.dynamic_grid(), l.dynamic_grid)),
    ]
    .into_iter()
    .filter_map(|(bad, msg)| bad.then_some(msg))
    .collect();
    if !problems.is_empty() {
        bail!("{source}: tokenizer `{}` does not fit model preset `{}`: {}", tok.name, cfg.name, problems.join("; "));
    }
    Ok(())
}

/// Finds the preset whose key set and shapes a tokenizer file matches.
fn load_file(path: &Path) -> Result<CompressiveMagvit> {
    let tensors = weights::read_tensors(path)?;
    let bad = crate::weights::non_finite(&tensors)?;
    if !bad.is_empty() {
        crate::bail!("{}: {} tensor(s) hold NaN or infinite values: {}", path.display(), bad.len(), bad.join(", "));
    }
    let mut reports = Vec::new();
    for name in MagvitConfig::PRESETS {
        let cfg = MagvitConfig::preset(name).expect("listed preset");
        let expected = weights::probe(|vb| CompressiveMagvit::load(&cfg, Parts::Full, vb))?;
        match weights::report(&expected, &tensors, &[]) {
            None => return Ok(CompressiveMagvit::load(&cfg, Parts::Full, VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu))?),
            Some(r) => reports.push(format!("preset `{name}`: {}", r.lines().take(6).collect::<Vec<_>>().join("\n"))),
        }
    }
    bail!("{}: not a MagVIT-v2 tokenizer of a known preset:\n{}", path.display(), reports.join("\n"))
}

/// The trained patch decoder at `path` for `cfg`'s dynamic codes.
fn load_patch_decoder(path: &Path, cfg: &Config) -> Result<PatchDecoder> {
    PatchDecoder::from_file(path, cfg.vocab.dynamic_size, cfg.layout.dynamic_grid)
        .with_context(|| format!("patch decoder for preset `{}`", cfg.name))
}

impl FrameCodec {
    pub fn load(choice: &TokenizerChoice, cfg: &Config, seed: u64, decode: DecodeContext) -> Result<Self> {
        let (model, source) = match choice {
            TokenizerChoice::Placeholder | TokenizerChoice::Patch(_) => {
                let decoder = match choice {
                    TokenizerChoice::Patch(Some(path)) => {
                        Some((Box::new(load_patch_decoder(path, cfg)?), crate::files::shareable_name(path)))
                    }
                    // The shipped decoder reads preset `small`'s codes; other code sizes (preset
                    // tiny) decode by colour shifts, and the recording's tokenizer says so.
                    TokenizerChoice::Patch(None) if shipped_decoder_fits(cfg) => {
                        let path = super::load::shipped_patch_decoder()?;
                        Some((Box::new(load_patch_decoder(&path, cfg)?), crate::files::shareable_name(&path)))
                    }
                    TokenizerChoice::Patch(None) => {
                        tracing::info!(
                            "preset `{}` has codes the shipped patch decoder was not trained on: colour-shift decoding",
                            cfg.name
                        );
                        None
                    }
                    _ => None,
                };
                return Ok(FrameCodec::Placeholder {
                    dynamic: PatchCodes::new(cfg.vocab.dynamic_size),
                    context: PatchCodes::new(cfg.vocab.codebook_size),
                    colors: CodeColors::default(),
                    decoder,
                    decode,
                    bases: PairCache::default(),
                });
            }
            TokenizerChoice::Random(preset) => {
                let tc = MagvitConfig::preset(preset)
                    .with_context(|| format!("--tokenizer random:{preset}: unknown preset (known: {:?})", MagvitConfig::PRESETS))?;
                // Before drawing the weights (seconds at the released size).
                check_fits(&tc, cfg, &format!("random-init:{preset}"))?;
                let expected = weights::probe(|vb| CompressiveMagvit::load(&tc, Parts::Full, vb))?;
                let t = weights::random_tensors(&expected, seed ^ 0x70c)?;
                (
                    CompressiveMagvit::load(&tc, Parts::Full, VarBuilder::from_tensors(t, DType::F32, &Device::Cpu))?,
                    format!("random-init:{preset}:seed{seed}"),
                )
            }
            TokenizerChoice::File(p) => (load_file(p)?, crate::files::shareable_name(p)),
        };
        check_fits(&model.config, cfg, &source)?;
        Ok(FrameCodec::Magvit {
            model: Box::new(model),
            source,
            decode,
            pair_cache: PairCache::default(),
            history_pair: PairCache::default(),
        })
    }

    /// What the recording says about the tokenizer and frame decoding.
    pub fn describe(&self) -> (String, String) {
        match self {
            FrameCodec::Placeholder { decoder: None, decode, .. } => (
                crate::tokenizer::placeholder::codes::NAME.into(),
                format!(
                    "a changed code shifts its cell of the context frame by the mean colour of history patches with that code; {}",
                    decode.describe()
                ),
            ),
            FrameCodec::Placeholder { decoder: Some((_, source)), decode, .. } => (
                format!("{} from {source}", crate::tokenizer::placeholder::decoder::NAME),
                format!("the trained decoder maps the codes, over the context frame and its codes, to the frame; {}", decode.describe()),
            ),
            FrameCodec::Magvit { model, source, decode, .. } => {
                (format!("MagVIT-v2 dual-branch `{}` from {source}", model.config.name), decode.describe().into())
            }
        }
    }

    /// Tokenises the history of `scene` (`dynamic` = its frames at the dynamic size).
    pub fn tokenize(&mut self, scene: &Scene, dynamic: &[RgbImage], cfg: &Config) -> Result<HistoryCodes> {
        let l = &cfg.layout;
        let now = scene.meta.current_frame;
        match self {
            FrameCodec::Placeholder { dynamic: dq, context: cq, colors, .. } => {
                let enc = |i: usize| dq.encode(&dynamic[i], l.dynamic_grid.0, l.dynamic_grid.1);
                let frames: Vec<_> = (0..=now).map(enc).collect();
                // Code colours come from this scene's history only (a fresh table per scene).
                *colors = CodeColors::default();
                frames.iter().for_each(|f| colors.add(f));
                let ctx = |i: usize| cq.encode(&scene.frames[i].rgb, l.context_grid.0, l.context_grid.1).codes;
                let start_2s = now - 9;
                Ok(HistoryCodes {
                    prev_1s_dynamic: (0..l.prev_1s_dynamic_frames).map(|i| frames[i].codes.clone()).collect(),
                    prev_2s_context: ctx(start_2s + 1),
                    prev_2s_dynamic: (start_2s..start_2s + l.prev_2s_dynamic_frames).map(|i| frames[i].codes.clone()).collect(),
                    current_context: ctx(now),
                    current_dynamic: frames[now].codes.clone(),
                })
            }
            FrameCodec::Magvit { model, history_pair, .. } => {
                let ctx: Vec<&RgbImage> = scene.frames.iter().map(|f| &f.rgb).collect();
                let dy: Vec<&RgbImage> = dynamic.iter().collect();
                let t = tokenize_history(model, &ctx, &dy, now, l.prev_1s_dynamic_frames, l.prev_2s_dynamic_frames, &Device::Cpu)?;
                history_pair.insert(scene, 0, t.current_pair.to_vec());
                Ok(t.codes)
            }
        }
    }

    /// Codes of ground-truth future frames: for each (τ, s), the frame τ tenths of a second
    /// after t tokenised with the context pair of second s (spec §3.1: scheme E's slot k and its
    /// label use pair floor(k/2)). The placeholder tokenizer ignores the pair.
    pub fn future_codes(&mut self, scene: &Scene, dynamic: &[RgbImage], cfg: &Config, frames: &[(u32, usize)]) -> Result<Vec<Vec<u32>>> {
        let now = scene.meta.current_frame;
        match self {
            FrameCodec::Placeholder { dynamic: dq, .. } => Ok(frames
                .iter()
                .map(|&(k, _)| dq.encode(&dynamic[now + k as usize], cfg.layout.dynamic_grid.0, cfg.layout.dynamic_grid.1).codes)
                .collect()),
            FrameCodec::Magvit { model, .. } => {
                let mut pairs: HashMap<usize, Vec<Tensor>> = HashMap::new();
                let mut out = Vec::with_capacity(frames.len());
                for &(k, s) in frames {
                    if let std::collections::hash_map::Entry::Vacant(e) = pairs.entry(s) {
                        let pair = context_pair(now, s);
                        let px = images_to_tensor(&pair.map(|i| &scene.frames[i].rgb), model.config.context_hw, &Device::Cpu)?;
                        e.insert(model.encode_context(&px)?.cond_features);
                    }
                    let px = images_to_tensor(&[&dynamic[now + k as usize]], model.config.dynamic_hw, &Device::Cpu)?;
                    out.push(model.encode_dynamic(&px, &pairs[&s])?.codes.remove(0));
                }
                Ok(out)
            }
        }
    }

    /// Decodes the codes of the frame predicted for `tenths` after t to an RGB image at the
    /// dynamic size.
    pub fn decode(&mut self, scene: &Scene, tenths: u32, codes: &[u32], cfg: &Config) -> Result<RgbImage> {
        self.decode_codes(scene, tenths, Some(codes), cfg)
    }

    /// Whether decoding is learnt beyond the tokenizer's codes (the trained patch decoder), so
    /// that "no predicted change" decodes to something other than the context frame.
    pub fn has_trained_patch_decoder(&self) -> bool {
        matches!(self, FrameCodec::Placeholder { decoder: Some(_), .. })
    }

    /// Decodes, for `tenths` after t, the context frame's own codes (no change predicted): what
    /// the decoder adds without the model.
    pub fn decode_unchanged(&mut self, scene: &Scene, tenths: u32, cfg: &Config) -> Result<RgbImage> {
        match self {
            FrameCodec::Placeholder { .. } => self.decode_codes(scene, tenths, None, cfg),
            FrameCodec::Magvit { .. } => bail!("decoding the context's own codes is defined for the patch tokenizer only"),
        }
    }

    /// `codes: None` = the context frame's own codes (patch tokenizer).
    fn decode_codes(&mut self, scene: &Scene, tenths: u32, codes: Option<&[u32]>, cfg: &Config) -> Result<RgbImage> {
        match self {
            FrameCodec::Placeholder { dynamic, colors, decoder, decode, bases, .. } => {
                let s = decode.pair_second(tenths);
                let pair = checked_pair(scene, tenths, s)?;
                let (rows, cols) = cfg.layout.dynamic_grid;
                let (base, enc) = bases.get_or_try_insert(scene, s, || {
                    let rgb = scene.dynamic_frame(pair[1]).rgb;
                    let enc = dynamic.encode(&rgb, rows, cols);
                    Ok((rgb, enc))
                })?;
                let codes = codes.unwrap_or(&enc.codes);
                match decoder {
                    None => Ok(colors.decode_over(codes, base, enc, rows, cols)),
                    Some((dec, _)) => {
                        let planes = dec.code_planes(&[codes.to_vec()], std::slice::from_ref(&enc.codes), &Device::Cpu)?;
                        let out = dec.forward(&images_to_tensor(&[base], dec.config.size, &Device::Cpu)?, &planes)?.clamp(-1f32, 1f32)?;
                        Ok(tensor_to_images(&out)?.remove(0))
                    }
                }
            }
            FrameCodec::Magvit { model, decode, pair_cache, history_pair, .. } => {
                let s = decode.pair_second(tenths);
                let pair = checked_pair(scene, tenths, s)?;
                let cond = pair_cache.get_or_try_insert(scene, s, || {
                    let codes = match history_pair.get(scene, s) {
                        Some(c) => c.clone(),
                        None => {
                            let px = images_to_tensor(&pair.map(|i| &scene.frames[i].rgb), model.config.context_hw, &Device::Cpu)?;
                            model.encode_context(&px)?.codes
                        }
                    };
                    Ok(model.context_cond_features(&codes)?)
                })?;
                let codes = codes.context("the MagVIT decoder needs codes")?;
                let img = model.decode_dynamic(&[codes.to_vec()], cond)?;
                Ok(tensor_to_images(&img)?.remove(0))
            }
        }
    }
}
