//! Checkpoint validation shared by every component: the module tree is the key tree, so the
//! expected tensors of a component are found by building it against a recording backend.

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use std::collections::HashMap;
use std::sync::Mutex;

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
pub fn report(expected: &[Expected], tensors: &HashMap<String, Tensor>, tolerated: &[&str]) -> Option<String> {
    let mut lines = Vec::new();
    let names: std::collections::HashSet<&str> = expected.iter().map(|e| e.key.as_str()).collect();
    for e in expected {
        match tensors.get(&e.key) {
            None => lines.push(format!("  missing  {}: expected {:?}", e.key, e.shape)),
            Some(t) if t.dims() != e.shape.as_slice() => lines.push(format!("  shape    {}: expected {:?}, found {:?}", e.key, e.shape, t.dims())),
            Some(t) if e.dtype.is_float() && !t.dtype().is_float() => lines.push(format!("  dtype    {}: expected a float tensor, found {:?}", e.key, t.dtype())),
            _ => {}
        }
    }
    let mut extra: Vec<&String> = tensors.keys().filter(|k| !names.contains(k.as_str()) && !tolerated.iter().any(|p| k.starts_with(p))).collect();
    extra.sort();
    for k in extra {
        lines.push(format!("  extra    {k}: {:?}", tensors[k].dims()));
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
            let v: Vec<f32> = (0..e.shape[0]).flat_map(|code| (0..bits).map(move |c| if code >> (bits - 1 - c) & 1 == 1 { 1.0 } else { -1.0 })).collect();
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
