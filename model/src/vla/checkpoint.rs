//! Checkpoint files: released `pytorch_model.bin` (PyTorch zip pickle) and `.safetensors`,
//! under the upstream key names (spec §10). Everything is validated before a model is built:
//! one error lists every missing, extra, mis-shaped or wrongly typed tensor.

use super::config::Config;
use super::model::UniWorldVla;
use candle_core::{DType, Device, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

pub use crate::weights::{read_tensors, CheckpointError};

/// The safetensors metadata key under which uniworld's checkpoints record the model `Config`
/// they were trained with (JSON). Options such as `ego_in_action_queries` change no tensor, so
/// the key check alone cannot tell a checkpoint from another config apart.
/// The card a training run writes beside its checkpoint (`FILE.card.json`).
pub fn card_path(ckpt: &Path) -> PathBuf {
    ckpt.with_extension("card.json")
}

pub const CONFIG_METADATA_KEY: &str = "uniworld.model_config";

/// Every tensor the backbone and heads need, with its shape (PyTorch order).
pub fn expected_tensors(cfg: &Config) -> Vec<(String, Vec<usize>)> {
    let h = cfg.phi.hidden_size;
    let i = cfg.phi.intermediate_size;
    let v = cfg.total_vocab();
    let hd = cfg.phi.head_dim();
    let mut out = vec![("showo.model.embed_tokens.weight".to_string(), vec![v, h])];
    let mut lin = |name: String, o: usize, inp: usize| {
        out.push((format!("{name}.weight"), vec![o, inp]));
        out.push((format!("{name}.bias"), vec![o]));
    };
    for l in 0..cfg.phi.num_hidden_layers {
        let p = format!("showo.model.layers.{l}");
        for proj in ["q_proj", "k_proj", "v_proj", "dense"] {
            lin(format!("{p}.self_attn.{proj}"), h, h);
        }
        lin(format!("{p}.mlp.fc1"), i, h);
        lin(format!("{p}.mlp.fc2"), h, i);
    }
    lin("showo.lm_head".into(), v, h);
    lin("pred_act_mlps.0".into(), h / 2, h);
    lin("pred_act_mlps.2".into(), h / 2, h / 2);
    lin("pred_trajectory".into(), cfg.waypoint_dim, h / 2);
    lin("ego_mlps.0".into(), h / 2, cfg.ego_dim);
    lin("ego_mlps.2".into(), h, h / 2);
    let mut norm = |name: String, n: usize| {
        out.push((format!("{name}.weight"), vec![n]));
        out.push((format!("{name}.bias"), vec![n]));
    };
    for l in 0..cfg.phi.num_hidden_layers {
        norm(format!("showo.model.layers.{l}.input_layernorm"), h);
        if cfg.phi.qk_layernorm {
            norm(format!("showo.model.layers.{l}.self_attn.q_layernorm"), hd);
            norm(format!("showo.model.layers.{l}.self_attn.k_layernorm"), hd);
        }
    }
    norm("showo.model.final_layernorm".into(), h);
    out.push(("action_queries.weight".into(), vec![cfg.action_queries, h]));
    out
}

/// Every tensor of the depth encoder for `cfg`, under `depth_encoder.`.
pub fn expected_depth_tensors(cfg: &crate::depth::DepthConfig) -> candle_core::Result<Vec<crate::weights::Expected>> {
    let mut e = crate::weights::probe(|vb| crate::depth::DepthEncoder::load(cfg, vb))?;
    e.iter_mut().for_each(|t| t.key = format!("depth_encoder.{}", t.key));
    Ok(e)
}

/// Compares tensors against a preset; returns a report of every problem, or `None` if it fits.
/// Depth tensors are checked when the file has any (they are optional: released inference
/// does not need them).
pub fn check_against(tensors: &impl crate::weights::Shapes, cfg: &Config) -> Option<String> {
    use crate::weights::{report, Expected};
    let mut expected: Vec<Expected> =
        expected_tensors(cfg).into_iter().map(|(key, shape)| Expected { key, shape, dtype: DType::F32 }).collect();
    let has_depth = tensors.names().iter().any(|k| k.starts_with("depth_encoder."));
    let mut tolerated: Vec<String> = vec!["depth_encoder.".into()];
    if let (Some(d), true) = (&cfg.depth, has_depth) {
        match expected_depth_tensors(d) {
            Ok(e) => expected.extend(e),
            Err(e) => return Some(format!("depth config `{}`: {e}", d.tokenizer.name)),
        }
        tolerated = crate::depth::encoder::UNREAD_PREFIXES.iter().map(|p| format!("depth_encoder.{p}")).collect();
    }
    let tolerated: Vec<&str> = tolerated.iter().map(|s| s.as_str()).collect();
    report(&expected, tensors, &tolerated)
}

/// Loads the backbone + heads from a checkpoint after validating it against `cfg`.
pub fn load_model(path: &Path, cfg: &Config, dtype: DType, device: &Device) -> Result<UniWorldVla, CheckpointError> {
    // Cast as read: one copy of the weights in the run dtype.
    let tensors = crate::weights::read_tensors_as(path, Some(dtype))?;
    if let Some(saved) = recorded_config(path)? {
        let differences = config_differences(&saved, cfg);
        if !differences.is_empty() {
            return Err(CheckpointError::ConfigMismatch {
                path: path.to_path_buf(),
                preset: cfg.name.clone(),
                differences: differences.join("; "),
            });
        }
    }
    load_model_from(tensors, path, cfg, dtype, device)
}

pub fn load_model_from(
    tensors: HashMap<String, Tensor>,
    path: &Path,
    cfg: &Config,
    dtype: DType,
    device: &Device,
) -> Result<UniWorldVla, CheckpointError> {
    if let Some(report) = check_against(&tensors, cfg) {
        return Err(CheckpointError::Mismatch { path: path.to_path_buf(), preset: cfg.name.clone(), report });
    }
    let bad = crate::weights::non_finite(&tensors).map_err(|source| CheckpointError::Build { path: path.to_path_buf(), source })?;
    if !bad.is_empty() {
        return Err(CheckpointError::NotFinite {
            path: path.to_path_buf(),
            count: bad.len(),
            keys: bad.into_iter().take(10).collect::<Vec<_>>().join(", "),
        });
    }
    // Cast one tensor at a time, dropping each original as it goes: the VarBuilder would keep
    // every f32 tensor alive beside its cast (peak = both copies).
    let build = |source| CheckpointError::Build { path: path.to_path_buf(), source };
    let mut cast = HashMap::with_capacity(tensors.len());
    for (key, t) in tensors {
        let t = if t.dtype().is_float() && t.dtype() != dtype { t.to_dtype(dtype).map_err(build)? } else { t };
        cast.insert(key, t);
    }
    let vb = crate::weights::handing_out(cast, dtype, device);
    UniWorldVla::load(cfg, vb).map_err(build)
}

/// A human-readable listing: tensors grouped by module, element counts, and which presets fit.
pub fn inspect(path: &Path) -> Result<String, CheckpointError> {
    // The index alone: names, shapes and dtypes, no tensor data.
    let tensors = crate::weights::read_index(path)?;
    let mut groups: BTreeMap<String, (usize, usize, BTreeMap<String, usize>)> = BTreeMap::new();
    for (k, t) in &tensors {
        let parts: Vec<&str> = k.split('.').collect();
        let group = match parts.as_slice() {
            ["showo", "model", "layers", ..] => "showo.model.layers.*".to_string(),
            [a, b, ..] if *a == "showo" || *a == "depth_encoder" => format!("{a}.{b}"),
            [a, ..] => a.to_string(),
            [] => String::new(),
        };
        let e = groups.entry(group).or_default();
        e.0 += 1;
        e.1 += t.shape.iter().product::<usize>();
        *e.2.entry(format!("{:?}", t.dtype)).or_default() += 1;
    }
    let total: usize = tensors.values().map(|t| t.shape.iter().product::<usize>()).sum();
    let mut out = format!("{}: {} tensors, {:.3} M elements\n", path.display(), tensors.len(), total as f64 / 1e6);
    for (g, (n, elems, dtypes)) in &groups {
        let dt: Vec<String> = dtypes.iter().map(|(d, c)| format!("{d}x{c}")).collect();
        out.push_str(&format!("  {g:<36} {n:>5} tensors {:>12.3} M  [{}]\n", *elems as f64 / 1e6, dt.join(", ")));
    }
    let recorded = recorded_config(path)?;
    if let Some(c) = &recorded {
        out.push_str(&format!(
            "records the model config it was trained with (`{}`)\n",
            c.get("name").and_then(|n| n.as_str()).unwrap_or("?")
        ));
    }
    let scheme = recorded_scheme(path)?;
    if let Some(s) = scheme {
        out.push_str(&format!("laid out in scheme {s} ({}); compared below with each preset in that scheme\n", s.paper_name()));
    }
    for name in Config::PRESETS {
        let cfg = Config::preset(name).expect("listed preset");
        let cfg = match scheme {
            Some(s) => cfg.with_scheme(s),
            None => cfg,
        };
        let differences = recorded.as_ref().map(|c| config_differences(c, &cfg)).unwrap_or_default();
        match check_against(&tensors, &cfg) {
            None if differences.is_empty() => out.push_str(&format!("matches preset `{name}`\n")),
            None => out.push_str(&format!("has the tensors of preset `{name}` but another config: {}\n", differences.join("; "))),
            Some(r) => {
                let mut lines = r.lines();
                let count = lines.next().unwrap_or("");
                let first = lines.next().unwrap_or("").trim();
                out.push_str(&format!("does not match `{name}` ({count} first: {first})\n"))
            }
        }
    }
    Ok(out)
}

/// Writes model tensors as safetensors under the same key names the loader reads, with `cfg`
/// recorded under `CONFIG_METADATA_KEY` when given.
pub fn save_safetensors(tensors: &HashMap<String, Tensor>, cfg: Option<&Config>, path: &Path) -> candle_core::Result<()> {
    let metadata = match cfg {
        Some(cfg) => Some(HashMap::from([(
            CONFIG_METADATA_KEY.to_string(),
            serde_json::to_string(cfg).map_err(|e| candle_core::Error::Msg(format!("config to JSON: {e}")))?,
        )])),
        None => None,
    };
    let mut sorted: Vec<(&String, &Tensor)> = tensors.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(b.0)); // a stable file for the same tensors
    safetensors::serialize_to_file(sorted, metadata, path).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))
}

/// The model config a safetensors checkpoint recorded (`CONFIG_METADATA_KEY`), as JSON; `None`
/// for files without it (PyTorch checkpoints, released or older files).
pub fn recorded_config(path: &Path) -> Result<Option<serde_json::Value>, CheckpointError> {
    let unreadable = |message: String| CheckpointError::Unreadable { path: path.to_path_buf(), message };
    // Only uniworld's own safetensors record a config; anything else reads as none here.
    let Ok(header) = crate::weights::safetensors_header(path) else { return Ok(None) };
    let Some(text) = header.get("__metadata__").and_then(|m| m.get(CONFIG_METADATA_KEY)).and_then(|v| v.as_str()) else { return Ok(None) };
    serde_json::from_str(text).map(Some).map_err(|e| unreadable(format!("metadata `{CONFIG_METADATA_KEY}` is not JSON: {e}")))
}

/// The scheme a checkpoint recorded in its config (`None`: no recorded config, or one from
/// before schemes, i.e. E).
pub fn recorded_scheme(path: &Path) -> Result<Option<super::scheme::Scheme>, CheckpointError> {
    let Some(saved) = recorded_config(path)? else { return Ok(None) };
    match saved.get("scheme") {
        None => Ok(None),
        Some(v) => serde_json::from_value(v.clone()).map(Some).map_err(|e| CheckpointError::NotACheckpoint {
            path: path.to_path_buf(),
            message: format!("recorded config field `scheme` is {v}, expected one of \"a\"..\"e\": {e}"),
        }),
    }
}

/// The config fields (dotted paths) where `saved` and `cfg` differ, each with both values;
/// the preset's `name` is not compared, nor its `depth` when the checkpoint has none.
pub fn config_differences(saved: &serde_json::Value, cfg: &Config) -> Vec<String> {
    fn walk(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
        match (a, b) {
            (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                for k in keys {
                    let null = serde_json::Value::Null;
                    let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                    walk(&p, x.get(k).unwrap_or(&null), y.get(k).unwrap_or(&null), out);
                }
            }
            _ if a != b => out.push(format!("`{path}`: checkpoint {a}, preset {b}")),
            _ => {}
        }
    }
    let mut ours = serde_json::to_value(cfg).expect("Config serialises");
    // A field the checkpoint predates reads as its serde default (the round trip needs `name`).
    let mut saved =
        serde_json::from_value::<Config>(saved.clone()).ok().and_then(|c| serde_json::to_value(c).ok()).unwrap_or_else(|| saved.clone());
    for v in [&mut ours, &mut saved] {
        if let Some(o) = v.as_object_mut() {
            o.remove("name");
        }
    }
    // A model saved without depth loads into a depth preset as a depth-free model (its file has
    // no `depth_encoder.*`), so the preset's depth config is not a difference.
    let (mut saved, mut ours) = (saved, ours);
    if saved.get("depth").is_some_and(|d| d.is_null()) {
        for v in [&mut saved, &mut ours] {
            v.as_object_mut().map(|o| o.remove("depth"));
        }
    }
    let mut out = Vec::new();
    walk("", &saved, &ours, &mut out);
    out
}
