//! `uniworld roundtrip`: a frame tokenizer's round trip as the VLA sees it. The true future
//! frames of held-out scenes are tokenised as training labels them (`FrameCodec::future_codes`,
//! each with the context pair its decoding uses) and decoded (`FrameCodec::decode`): PSNR and
//! SSIM against the true frames per horizon, the ceiling on any model's predicted frames, so
//! tokenizers compare on the same frames (issue 29: the trained MagVIT-v2 against the patch
//! tokenizer). A copy of frame t is the floor.

use crate::error::Result;
use crate::metrics::video::{psnr, ssim};
use crate::pipeline::codec::{DecodeContext, FrameCodec};
use crate::progress::Progress;
use crate::vla::Config;
use image::RgbImage;
use serde::Serialize;

/// Mean PSNR (dB) and SSIM per horizon over the scenes.
#[derive(Debug, Clone, Serialize)]
pub struct RoundTrip {
    pub method: String,
    pub horizons_s: Vec<f64>,
    pub psnr: Vec<f64>,
    pub ssim: Vec<f64>,
    pub scenes: usize,
    /// The precision the tokenizer's convolutions ran in (`kernels::conv::precision`).
    pub tokenizer_convs: String,
}

/// The horizons, in tenths of a second after t: every half second to 4 s.
pub const HORIZONS: [u32; 8] = [5, 10, 15, 20, 25, 30, 35, 40];

/// Scores per horizon of `predict(scene, dynamic frames, horizon)` against the true frame.
fn score(
    method: String,
    seeds: std::ops::Range<u64>,
    progress: &dyn Progress,
    mut predict: impl FnMut(&crate::world::Scene, &[RgbImage]) -> Result<Vec<RgbImage>>,
) -> Result<RoundTrip> {
    let (mut p, mut s) = (vec![0.0; HORIZONS.len()], vec![0.0; HORIZONS.len()]);
    let mut n = 0;
    for seed in seeds {
        let scene = crate::world::generate(seed);
        // Frames up to the last horizon (the codecs index them from 0).
        let last = scene.meta.current_frame + HORIZONS[HORIZONS.len() - 1] as usize + 1;
        if last > scene.frames.len() {
            crate::bail!("scene of seed {seed}: {} frames, the round trip to t+4 s needs {last}", scene.frames.len());
        }
        let dynamic: Vec<RgbImage> = (0..last).map(|i| scene.dynamic_frame(i).rgb).collect();
        let now = scene.meta.current_frame;
        let frames = predict(&scene, &dynamic)?;
        for (h, (img, &tenths)) in frames.iter().zip(&HORIZONS).enumerate() {
            let truth = &dynamic[now + tenths as usize];
            p[h] += psnr(img, truth);
            s[h] += ssim(img, truth);
        }
        n += 1;
        progress.advance(1);
    }
    let mean = |v: Vec<f64>| v.into_iter().map(|x| x / n.max(1) as f64).collect();
    Ok(RoundTrip {
        method,
        horizons_s: HORIZONS.iter().map(|&t| t as f64 / 10.0).collect(),
        psnr: mean(p),
        ssim: mean(s),
        scenes: n,
        tokenizer_convs: crate::kernels::conv::precision().into(),
    })
}

/// `codec`'s round trip of the true future frames of the synthetic scenes `seeds`, each frame
/// tokenised and decoded with the context pair `decode` picks for its horizon.
pub fn roundtrip(
    codec: &mut FrameCodec,
    cfg: &Config,
    decode: DecodeContext,
    seeds: std::ops::Range<u64>,
    progress: &dyn Progress,
) -> Result<RoundTrip> {
    let method = codec.describe().0;
    score(method, seeds, progress, |scene, dynamic| {
        // The history first, as a rollout does (the colour-shift decoding's code colours come
        // from it, the MagVIT's current-pair codes are kept from it).
        codec.tokenize(scene, dynamic, cfg)?;
        let frames: Vec<(u32, usize)> = HORIZONS.iter().map(|&t| (t, decode.pair_second(t))).collect();
        let codes = codec.future_codes(scene, dynamic, cfg, &frames)?;
        HORIZONS.iter().zip(&codes).map(|(&t, c)| codec.decode(scene, t, c, cfg)).collect()
    })
}

/// The floor: frame t itself at every horizon.
pub fn copy_current(seeds: std::ops::Range<u64>, progress: &dyn Progress) -> Result<RoundTrip> {
    score("copy frame t".into(), seeds, progress, |scene, dynamic| Ok(vec![dynamic[scene.meta.current_frame].clone(); HORIZONS.len()]))
}

/// The rows as a markdown table, PSNR and SSIM per horizon.
pub fn markdown(rows: &[RoundTrip]) -> String {
    let Some(first) = rows.first() else { return String::new() };
    let hs: Vec<String> = first.horizons_s.iter().map(|h| format!("t+{h} s")).collect();
    let mut out = format!("| tokenizer ({} scenes) | PSNR (dB) {} | SSIM {} |\n", first.scenes, hs.join(" / "), hs.join(" / "));
    out.push_str("|---|---|---|\n");
    for r in rows {
        let join = |v: &[f64], d: usize| v.iter().map(|x| format!("{x:.d$}")).collect::<Vec<_>>().join(" / ");
        out.push_str(&format!("| {} | {} | {} |\n", r.method, join(&r.psnr, 2), join(&r.ssim, 3)));
    }
    out
}
