//! Checkpoint validation shared by every component: the module tree is the key tree, so the
//! expected tensors of a component are found by building it against a recording backend.

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: cannot read checkpoint: {message}")]
    Unreadable { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    NotACheckpoint { path: PathBuf, message: String },
    #[error("{path}: does not match preset `{preset}`:\n{report}")]
    Mismatch { path: PathBuf, preset: String, report: String },
    #[error("{path}: {source}")]
    Build { path: PathBuf, source: candle_core::Error },
    #[error(transparent)]
    File(#[from] crate::files::FileError),
    #[error("{path}: {count} tensor(s) hold NaN or infinite values (a diverged run?): {keys}")]
    NotFinite { path: PathBuf, count: usize, keys: String },
    #[error("{path}: was saved with a model config that differs from preset `{preset}` ({differences}); load it with the config it was trained with, or retrain")]
    ConfigMismatch { path: PathBuf, preset: String, differences: String },
}

/// A safetensors header is at most this long (the format's own limit).
const MAX_SAFETENSORS_HEADER: u64 = 100 << 20;
/// A PyTorch checkpoint's `data.pkl` (the index; the tensors are in separate entries) larger
/// than this is refused: a real state dict's is ~100 KB, and the parser needs ~130 bytes of stack
/// per byte of a pickle that nests all the way down (2 MB took 270 MB).
const MAX_PICKLE_BYTES: u64 = 4 << 20;
/// The stack the pickle parser runs on: it recurses once per nesting level of the pickle, so a
/// hostile file of nested lists could overflow a thread's default 2-8 MiB (only touched pages
/// are committed).
const PICKLE_STACK_BYTES: usize = 1 << 30;

/// Name, shape and dtype of a tensor in a file, without its data.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorMeta {
    pub shape: Vec<usize>,
    pub dtype: DType,
}

/// A checkpoint's tensors by name, shapes and dtypes only.
pub type TensorIndex = BTreeMap<String, TensorMeta>;

/// Shapes by name: a loaded state dict or a file's index (what `report` checks).
pub trait Shapes {
    fn meta(&self, key: &str) -> Option<TensorMeta>;
    fn names(&self) -> Vec<String>;
}

impl Shapes for HashMap<String, Tensor> {
    fn meta(&self, key: &str) -> Option<TensorMeta> {
        self.get(key).map(|t| TensorMeta { shape: t.dims().to_vec(), dtype: t.dtype() })
    }
    fn names(&self) -> Vec<String> {
        self.keys().cloned().collect()
    }
}

impl Shapes for TensorIndex {
    fn meta(&self, key: &str) -> Option<TensorMeta> {
        self.get(key).cloned()
    }
    fn names(&self) -> Vec<String> {
        self.keys().cloned().collect()
    }
}

enum Format {
    Safetensors,
    PyTorchZip,
}

/// What kind of checkpoint `path` is, refusing anything else with the reason.
fn format_of(path: &Path) -> std::result::Result<Format, CheckpointError> {
    // A pipe or device would be read twice (header, then tensors) or without end.
    let file_len = crate::files::regular_file(path)?.len();
    let unreadable = |message: String| CheckpointError::Unreadable { path: path.to_path_buf(), message };
    let mut head = [0u8; 8];
    let n = {
        use std::io::Read;
        std::fs::File::open(path).and_then(|mut f| f.read(&mut head)).map_err(|e| unreadable(e.to_string()))?
    };
    if head.starts_with(b"PK") {
        return Ok(Format::PyTorchZip);
    }
    if n < 8 {
        return Err(CheckpointError::NotACheckpoint { path: path.to_path_buf(), message: "file is too short to be a checkpoint".into() });
    }
    let header_len = u64::from_le_bytes(head);
    if header_len == 0 || header_len > file_len.saturating_sub(8) || header_len > MAX_SAFETENSORS_HEADER {
        return Err(CheckpointError::NotACheckpoint {
            path: path.to_path_buf(),
            message: format!(
                "neither a safetensors file (header length {header_len} does not fit the file's {file_len} bytes) nor a PyTorch zip"
            ),
        });
    }
    Ok(Format::Safetensors)
}

/// Runs the pickle parser over `path`'s `data.pkl` on a thread with a large stack, after
/// checking the pickle's size.
fn with_pickle<T: Send + 'static>(
    path: &Path,
    parse: impl FnOnce(PathBuf) -> candle_core::Result<T> + Send + 'static,
) -> std::result::Result<T, CheckpointError> {
    let unreadable = |message: String| CheckpointError::Unreadable { path: path.to_path_buf(), message };
    let file = std::fs::File::open(path).map_err(|e| unreadable(e.to_string()))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file)).map_err(|e| unreadable(format!("PyTorch zip: {e}")))?;
    let names: Vec<String> = zip
        .file_names()
        .map(|n| n.map(|n| n.into_owned()))
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| unreadable(format!("PyTorch zip: {e}")))?;
    let pickles: Vec<String> = names.into_iter().filter(|n| n.ends_with("data.pkl")).collect();
    if pickles.is_empty() {
        return Err(CheckpointError::NotACheckpoint {
            path: path.to_path_buf(),
            message: "a zip without `data.pkl`: not a PyTorch checkpoint".into(),
        });
    }
    for name in &pickles {
        let size = zip.by_name(name).map_err(|e| unreadable(format!("{name}: {e}")))?.size();
        if size > MAX_PICKLE_BYTES {
            return Err(CheckpointError::NotACheckpoint {
                path: path.to_path_buf(),
                message: format!("{name} is {size} bytes, more than a state dict's index may have ({MAX_PICKLE_BYTES})"),
            });
        }
    }
    let owned = path.to_path_buf();
    let worker = std::thread::Builder::new().name("pickle".into()).stack_size(PICKLE_STACK_BYTES).spawn(move || parse(owned));
    match worker.map_err(|e| unreadable(format!("starting the pickle reader: {e}")))?.join() {
        Ok(r) => r.map_err(|e| unreadable(format!("PyTorch pickle: {e}"))),
        Err(_) => Err(unreadable("PyTorch pickle: the reader failed on this file".into())),
    }
}

fn dtype_of_safetensors(d: &str) -> Option<DType> {
    Some(match d {
        "F32" => DType::F32,
        "F16" => DType::F16,
        "BF16" => DType::BF16,
        "F64" => DType::F64,
        "U8" => DType::U8,
        "U32" => DType::U32,
        "I64" => DType::I64,
        _ => return None,
    })
}

/// A PyTorch zip whose pickle has no tensors at its top level.
fn not_a_state_dict(path: &Path) -> CheckpointError {
    CheckpointError::NotACheckpoint {
        path: path.to_path_buf(),
        message: "no tensors at the top level of its pickle; the state dict may be wrapped under a key such as `module` or `state_dict`, or the pickle holds no state dict".into(),
    }
}

/// The names, shapes and dtypes of `path`'s tensors, read from the safetensors header or the
/// PyTorch pickle alone: no tensor data is read.
pub fn read_index(path: &Path) -> std::result::Result<TensorIndex, CheckpointError> {
    let not_ckpt = |message: String| CheckpointError::NotACheckpoint { path: path.to_path_buf(), message };
    match format_of(path)? {
        Format::PyTorchZip => {
            let infos = with_pickle(path, |p| candle_core::pickle::read_pth_tensor_info(p, false, None))?;
            if infos.is_empty() {
                return Err(not_a_state_dict(path));
            }
            Ok(infos.into_iter().map(|i| (i.name, TensorMeta { shape: i.layout.shape().dims().to_vec(), dtype: i.dtype })).collect())
        }
        Format::Safetensors => {
            let header = safetensors_header(path)?;
            let obj = header.as_object().ok_or_else(|| not_ckpt("safetensors header is not a JSON object".into()))?;
            let mut index = TensorIndex::new();
            for (name, v) in obj.iter().filter(|(k, _)| *k != "__metadata__") {
                let dtype = v.get("dtype").and_then(|d| d.as_str()).and_then(dtype_of_safetensors);
                let shape: Option<Vec<usize>> =
                    v.get("shape").and_then(|s| s.as_array()).and_then(|a| a.iter().map(|x| x.as_u64().map(|x| x as usize)).collect());
                match (dtype, shape) {
                    (Some(dtype), Some(shape)) => index.insert(name.clone(), TensorMeta { shape, dtype }),
                    _ => return Err(not_ckpt(format!("safetensors header entry `{name}` has no known dtype and shape: {v}"))),
                };
            }
            Ok(index)
        }
    }
}

/// The JSON header of a safetensors file (bounded by the format's limit).
pub fn safetensors_header(path: &Path) -> std::result::Result<serde_json::Value, CheckpointError> {
    use std::io::Read;
    let unreadable = |message: String| CheckpointError::Unreadable { path: path.to_path_buf(), message };
    let mut f = std::fs::File::open(path).map_err(|e| unreadable(e.to_string()))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(|e| unreadable(e.to_string()))?;
    let n = u64::from_le_bytes(len);
    let file_len = f.metadata().map_err(|e| unreadable(e.to_string()))?.len();
    if n == 0 || n > file_len.saturating_sub(8) || n > MAX_SAFETENSORS_HEADER {
        return Err(CheckpointError::NotACheckpoint {
            path: path.to_path_buf(),
            message: format!("safetensors header length {n} does not fit the file's {file_len} bytes"),
        });
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(|e| unreadable(e.to_string()))?;
    serde_json::from_slice(&header)
        .map_err(|e| CheckpointError::NotACheckpoint { path: path.to_path_buf(), message: format!("safetensors header is not JSON: {e}") })
}

/// Reads every tensor of a `.safetensors` or PyTorch `.bin`/`.pt` file.
pub fn read_tensors(path: &Path) -> std::result::Result<HashMap<String, Tensor>, CheckpointError> {
    read_tensors_as(path, None)
}

/// Reads every tensor, each cast to `dtype` (floats only) as it is read, so that at most one
/// tensor exists in both dtypes at once: a checkpoint stored in f32 and run in bf16 (or the
/// reverse) peaks at its size in the run dtype plus one tensor. Safetensors files are memory
/// mapped; PyTorch zips are read one tensor at a time.
pub fn read_tensors_as(path: &Path, dtype: Option<DType>) -> std::result::Result<HashMap<String, Tensor>, CheckpointError> {
    let unreadable = |message: String| CheckpointError::Unreadable { path: path.to_path_buf(), message };
    let cast = |t: Tensor| -> candle_core::Result<Tensor> {
        match dtype {
            Some(d) if t.dtype().is_float() && t.dtype() != d => t.to_dtype(d),
            _ => Ok(t),
        }
    };
    match format_of(path)? {
        Format::PyTorchZip => {
            // One parse of the pickle: the lazy reader holds the index.
            let lazy = with_pickle(path, |p| candle_core::pickle::PthTensors::new(p, None))?;
            if lazy.tensor_infos().is_empty() {
                return Err(not_a_state_dict(path));
            }
            let mut names: Vec<&String> = lazy.tensor_infos().keys().collect();
            names.sort();
            let mut out = HashMap::with_capacity(names.len());
            for name in names {
                let t = lazy.get(name).map_err(|e| unreadable(format!("tensor `{name}`: {e}")))?;
                let t = t.ok_or_else(|| unreadable(format!("tensor `{name}` is in the index but has no storage")))?;
                out.insert(name.clone(), cast(t).map_err(|e| unreadable(format!("tensor `{name}`: {e}")))?);
            }
            Ok(out)
        }
        Format::Safetensors => {
            // SAFETY: the file is mapped read-only; uniworld never writes a checkpoint it is reading.
            let mapped =
                unsafe { candle_core::safetensors::MmapedSafetensors::new(path) }.map_err(|e| unreadable(format!("safetensors: {e}")))?;
            let mut out = HashMap::new();
            for (name, _) in mapped.tensors() {
                let t = mapped.load(&name, &Device::Cpu).map_err(|e| unreadable(format!("safetensors tensor `{name}`: {e}")))?;
                out.insert(name.clone(), cast(t).map_err(|e| unreadable(format!("tensor `{name}`: {e}")))?);
            }
            Ok(out)
        }
    }
}

/// One tensor a module reads: key, shape (PyTorch order), dtype it asks for.
#[derive(Debug, Clone, PartialEq)]
pub struct Expected {
    pub key: String,
    pub shape: Vec<usize>,
    pub dtype: DType,
}

/// A VarBuilder backend that hands out zeros and remembers what was asked for.
#[derive(Default)]
struct Probe {
    seen: Mutex<Vec<Expected>>,
}

impl candle_nn::var_builder::SimpleBackend for Probe {
    fn get(&self, s: Shape, name: &str, _: candle_nn::Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        self.seen.lock().expect("probe lock").push(Expected { key: name.to_string(), shape: s.dims().to_vec(), dtype });
        Tensor::zeros(s, dtype, dev)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> Result<Tensor> {
        candle_core::bail!("probe: `{name}` requested without a shape")
    }
    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// A `VarBuilder` over `tensors` that hands each one out once, removing it from the map, so
/// that a layer which keeps a transformed copy (a backbone linear's W packed at load) frees
/// the original as it goes instead of both living until the whole model is built (at real
/// size, f32: 4.9 GB of backbone weights twice at the peak).
pub fn handing_out(tensors: HashMap<String, Tensor>, dtype: DType, device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(HandOut { left: Mutex::new(tensors), taken: Mutex::new(Default::default()) }), dtype, device.clone())
}

struct HandOut {
    left: Mutex<HashMap<String, Tensor>>,
    taken: Mutex<std::collections::HashSet<String>>,
}

impl candle_nn::var_builder::SimpleBackend for HandOut {
    fn get(&self, s: Shape, name: &str, _: candle_nn::Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let t = self.get_unchecked(name, dtype, dev)?;
        if t.shape() != &s {
            candle_core::bail!("tensor `{name}`: expected shape {:?}, found {:?}", s.dims(), t.dims());
        }
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
        let t = self.left.lock().unwrap_or_else(|e| e.into_inner()).remove(name);
        let Some(t) = t else {
            if self.taken.lock().unwrap_or_else(|e| e.into_inner()).contains(name) {
                candle_core::bail!("tensor `{name}` read twice while building the model (each is handed out once)");
            }
            candle_core::bail!("cannot find tensor `{name}`");
        };
        self.taken.lock().unwrap_or_else(|e| e.into_inner()).insert(name.to_string());
        t.to_dtype(dtype)?.to_device(dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.left.lock().unwrap_or_else(|e| e.into_inner()).contains_key(name)
    }
}

/// Every tensor `build` reads, in the order it reads them.
pub fn probe<T>(build: impl FnOnce(VarBuilder) -> Result<T>) -> Result<Vec<Expected>> {
    let probe = std::sync::Arc::new(Probe::default());
    struct Shared(std::sync::Arc<Probe>);
    impl candle_nn::var_builder::SimpleBackend for Shared {
        fn get(&self, s: Shape, name: &str, h: candle_nn::Init, dtype: DType, dev: &Device) -> Result<Tensor> {
            self.0.get(s, name, h, dtype, dev)
        }
        fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
            self.0.get_unchecked(name, dtype, dev)
        }
        fn contains_tensor(&self, name: &str) -> bool {
            self.0.contains_tensor(name)
        }
    }
    let vb = VarBuilder::from_backend(Box::new(Shared(probe.clone())), DType::F32, Device::Cpu);
    build(vb)?;
    let seen = probe.seen.lock().expect("probe lock").clone();
    Ok(seen)
}

/// Every problem of `tensors` against `expected` in one report, or `None` when it fits.
/// Keys under `tolerated` prefixes may be present without being expected.
pub fn report(expected: &[Expected], tensors: &impl Shapes, tolerated: &[&str]) -> Option<String> {
    let mut lines = Vec::new();
    let names: std::collections::HashSet<&str> = expected.iter().map(|e| e.key.as_str()).collect();
    for e in expected {
        match tensors.meta(&e.key) {
            None => lines.push(format!("  missing  {}: expected {:?}", e.key, e.shape)),
            Some(t) if t.shape != e.shape => lines.push(format!("  shape    {}: expected {:?}, found {:?}", e.key, e.shape, t.shape)),
            Some(t) if e.dtype.is_float() && !t.dtype.is_float() => {
                lines.push(format!("  dtype    {}: expected a float tensor, found {:?}", e.key, t.dtype))
            }
            _ => {}
        }
    }
    let mut extra: Vec<String> =
        tensors.names().into_iter().filter(|k| !names.contains(k.as_str()) && !tolerated.iter().any(|p| k.starts_with(p))).collect();
    extra.sort();
    for k in extra {
        let shape = tensors.meta(&k).map(|m| m.shape).unwrap_or_default();
        lines.push(format!("  extra    {k}: {shape:?}"));
    }
    (!lines.is_empty()).then(|| format!("{} problem(s):\n{}", lines.len(), lines.join("\n")))
}

/// Seeded random weights for what `build` reads: N(0, 1/fan_in) for matrices and kernels,
/// N(0, 0.05^2) for biases, 1 + N(0, 0.1^2) for norm weights, N(0, 0.1^2) otherwise.
/// LFQ buffers get their fixed values. For demos and benchmarks before training.
pub fn random_tensors(expected: &[Expected], seed: u64) -> Result<HashMap<String, Tensor>> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = HashMap::new();
    for e in expected {
        let n: usize = e.shape.iter().product();
        let t = if e.key.ends_with("quantize.power_vals") {
            let bits = n;
            Tensor::from_vec((0..bits).map(|c| 1i64 << (bits - 1 - c)).collect::<Vec<_>>(), n, &Device::Cpu)?
        } else if e.key.ends_with("quantize.embedding") {
            let bits = e.shape[1];
            let v: Vec<f32> =
                (0..e.shape[0]).flat_map(|code| (0..bits).map(move |c| if code >> (bits - 1 - c) & 1 == 1 { 1.0 } else { -1.0 })).collect();
            Tensor::from_vec(v, e.shape.clone(), &Device::Cpu)?
        } else {
            let leaf = e.key.rsplit('.').next().unwrap_or("");
            let is_norm = e.key.contains("norm") && leaf == "weight";
            let (mean, std) = if is_norm {
                (1.0, 0.1)
            } else if leaf == "weight" && e.shape.len() >= 2 {
                (0.0, (1.0 / e.shape[1..].iter().product::<usize>() as f64).sqrt())
            } else if leaf == "bias" {
                (0.0, 0.05)
            } else {
                (0.0, 0.1)
            };
            let dist = Normal::new(mean as f32, std as f32).map_err(|err| candle_core::Error::Msg(err.to_string()))?;
            Tensor::from_vec((0..n).map(|_| dist.sample(&mut rng)).collect::<Vec<_>>(), e.shape.clone(), &Device::Cpu)?
        };
        out.insert(e.key.clone(), t);
    }
    Ok(out)
}

/// The keys (sorted) of the floating-point tensors that hold a NaN or an infinity. One pass per
/// tensor: `0 · t` is zero everywhere exactly when every value is finite (0 · ∞ is NaN).
pub fn non_finite(tensors: &HashMap<String, Tensor>) -> Result<Vec<String>> {
    let mut bad = Vec::new();
    for (key, t) in tensors {
        if !t.dtype().is_float() || t.elem_count() == 0 {
            continue;
        }
        let s = (t * 0.0)?.sum_all()?.to_dtype(DType::F32)?.to_scalar::<f32>()?;
        if s != 0.0 {
            bad.push(key.clone());
        }
    }
    bad.sort();
    Ok(bad)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_handed_out_tensor_leaves_the_map_and_a_second_read_says_so() {
        let dev = Device::Cpu;
        let w = Tensor::arange(0f32, 6.0, &dev).unwrap().reshape((2, 3)).unwrap();
        let b = Tensor::zeros(3, DType::F32, &dev).unwrap();
        let vb = handing_out(HashMap::from([("a.w".to_string(), w), ("a.b".to_string(), b)]), DType::F32, &dev).pp("a");
        assert_eq!(vb.get((2, 3), "w").unwrap().to_vec2::<f32>().unwrap(), vec![vec![0., 1., 2.], vec![3., 4., 5.]]);
        assert!(!vb.contains_tensor("w") && vb.contains_tensor("b"));
        let again = vb.get((2, 3), "w").unwrap_err().to_string();
        assert!(again.contains("`a.w` read twice"), "{again}");
        let shape = vb.get((4,), "b").unwrap_err().to_string();
        assert!(shape.contains("`a.b`") && shape.contains("[4]") && shape.contains("[3]"), "{shape}");
        let missing = vb.get((1,), "c").unwrap_err().to_string();
        assert!(missing.contains("cannot find tensor `a.c`"), "{missing}");
    }
}
