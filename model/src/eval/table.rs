//! The evaluation table: results per method and scene, joined across shards, aggregated into
//! one row per method and printed as Markdown.

use crate::bail;
use crate::error::{Context, Result};
use crate::metrics::pdm::{self, scorer::PdmResult};
use crate::metrics::video;
use serde::{Deserialize, Serialize};

/// One evaluated method on one scene.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SceneRow {
    pub scene: String,
    pub pdm: Option<PdmResult>,
    /// L2 (m) at 1, 2, 3, 4 s (waypoints 2, 4, 6, 8).
    pub l2: [f64; 4],
    /// Per horizon k = 1..8 (t+0.5k); empty where the method predicts no frames.
    pub psnr: Vec<f64>,
    pub ssim: Vec<f64>,
    /// Extractor features of the generated (index 0) and real (index 1) clips.
    pub features: Option<[Vec<f64>; 2]>,
}

/// All scenes of one method (a table row).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MethodResults {
    pub name: String,
    pub description: String,
    pub scenes: Vec<SceneRow>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalResults {
    pub shard: String,
    pub extractor: String,
    pub methods: Vec<MethodResults>,
    /// Scenes whose EP was normalised against their own cached `pdm_closed_trajectory`
    /// (NAVSIM's metric cache) rather than uniworld's PDM-Closed.
    #[serde(default)]
    pub cached_references: usize,
    /// The precision the tokenizer's convolutions ran in (`kernels::conv::precision`); shards
    /// written before it was recorded ran f32.
    #[serde(default = "f32_convs")]
    pub tokenizer_convs: String,
}

fn f32_convs() -> String {
    "f32".into()
}

/// Joins shards: methods by name, scenes appended (a scene evaluated twice is an error).
pub fn merge(parts: Vec<EvalResults>) -> Result<EvalResults> {
    let mut out = EvalResults {
        shard: "merged".into(),
        extractor: String::new(),
        methods: Vec::new(),
        cached_references: 0,
        tokenizer_convs: String::new(),
    };
    for p in parts {
        out.cached_references += p.cached_references;
        if !out.extractor.is_empty() && out.extractor != p.extractor {
            bail!("shard {} used extractor `{}`, others `{}`", p.shard, p.extractor, out.extractor);
        }
        if !out.tokenizer_convs.is_empty() && out.tokenizer_convs != p.tokenizer_convs {
            bail!("shard {} ran the tokenizer's convolutions in `{}`, others in `{}`", p.shard, p.tokenizer_convs, out.tokenizer_convs);
        }
        out.extractor = p.extractor;
        out.tokenizer_convs = p.tokenizer_convs;
        for m in p.methods {
            match out.methods.iter_mut().find(|x| x.name == m.name) {
                Some(x) => {
                    if let Some(dup) = m.scenes.iter().find(|s| x.scenes.iter().any(|y| y.scene == s.scene)) {
                        bail!("scene {} appears in two shards (method {})", dup.scene, m.name);
                    }
                    x.scenes.extend(m.scenes);
                }
                None => out.methods.push(m),
            }
        }
    }
    Ok(out)
}

/// One table row's aggregates.
pub struct Summary {
    pub name: String,
    pub scenes: usize,
    pub pdm: Option<PdmResult>,
    pub l2: [f64; 4],
    pub psnr: Vec<f64>,
    pub ssim: Vec<f64>,
    pub fd: Option<f64>,
}

pub fn summarize(m: &MethodResults) -> Summary {
    let n = m.scenes.len().max(1) as f64;
    let pdm = pdm::scorer::dataset_mean(&m.scenes.iter().map(|s| s.pdm).collect::<Vec<_>>());
    let l2 = std::array::from_fn(|i| m.scenes.iter().map(|s| s.l2[i]).sum::<f64>() / n);
    let horizons = m.scenes.iter().map(|s| s.psnr.len()).min().unwrap_or(0);
    let mean_at = |f: &dyn Fn(&SceneRow) -> &Vec<f64>, k: usize| m.scenes.iter().map(|s| f(s)[k]).sum::<f64>() / n;
    let psnr = (0..horizons).map(|k| mean_at(&|s| &s.psnr, k)).collect();
    let ssim = (0..horizons).map(|k| mean_at(&|s| &s.ssim, k)).collect();
    let feats: Vec<&[Vec<f64>; 2]> = m.scenes.iter().filter_map(|s| s.features.as_ref()).collect();
    let fd = (feats.len() >= 2).then(|| {
        let vecs = |i: usize| feats.iter().map(|f| nalgebra::DVector::from_column_slice(&f[i])).collect::<Vec<_>>();
        video::frechet_distance(&vecs(0), &vecs(1))
    });
    Summary { name: m.name.clone(), scenes: m.scenes.len(), pdm, l2, psnr, ssim, fd }
}

fn horizons(v: &[f64], picks: &[usize]) -> String {
    picks.iter().map(|&k| v.get(k - 1).map(|x| format!("{x:.2}")).unwrap_or_else(|| "–".into())).collect::<Vec<_>>().join(" / ")
}

/// The table as Markdown (also printed to the console).
pub fn markdown(r: &EvalResults) -> String {
    let mut out = String::from("| method | scenes | PDMS | NC | DAC | EP | TTC | C | L2 1s / 2s / 3s / 4s (m) | PSNR t+1/2/3/4 s (dB) | SSIM t+1/2/3/4 s | FD |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for m in &r.methods {
        let s = summarize(m);
        let p = s
            .pdm
            .map(|p| format!("{:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3}", p.score, p.nc, p.dac, p.ep, p.ttc, p.comfort))
            .unwrap_or_else(|| "– | – | – | – | – | –".into());
        let picks = [2, 4, 6, 8];
        let fd = s.fd.map(|v| format!("{v:.3}")).unwrap_or_else(|| "–".into());
        out.push_str(&format!(
            "| {} | {} | {p} | {} | {} | {} | {fd} |\n",
            s.name,
            s.scenes,
            s.l2.map(|v| format!("{v:.2}")).join(" / "),
            horizons(&s.psnr, &picks),
            horizons(&s.ssim, &picks)
        ));
    }
    let scenes = r.methods.first().map_or(0, |m| m.scenes.len());
    let reference = match r.cached_references {
        0 => "uniworld's PDM-Closed re-implementation".to_string(),
        n if n == scenes => "each scene's cached NAVSIM pdm_closed_trajectory".to_string(),
        n => format!(
            "the cached NAVSIM pdm_closed_trajectory in {n} of {scenes} scenes, uniworld's PDM-Closed re-implementation in the rest"
        ),
    };
    out.push_str(&format!(
        "\nPDMS: NAVSIM v1.1 definition, mean of per-scene scores; EP against {reference}. L2 is project-defined (not a NAVSIM metric). FD column: {}. Tokenizer convolutions: {}. Schemes A–D exist only as names in the paper (Table 4); their layouts here are uniworld's reading of those names (see each row's description).\n",
        r.extractor, r.tokenizer_convs
    ));
    out
}

/// `i/n` -> (i, n), 0-based i < n.
pub fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (i, n) = s.split_once('/').with_context(|| format!("--shard {s}: expected I/N, e.g. 0/4"))?;
    let (i, n): (usize, usize) =
        (i.parse().with_context(|| format!("--shard {s}: bad index"))?, n.parse().with_context(|| format!("--shard {s}: bad count"))?);
    if n == 0 || i >= n {
        bail!("--shard {s}: need 0 <= I < N");
    }
    Ok((i, n))
}
