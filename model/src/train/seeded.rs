//! Reproducible fresh weights: every new variable drawn from an RNG seeded by the run's seed and
//! the variable's name.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarMap;

/// A `VarBuilder` over `varmap` whose fresh variables are drawn from an RNG seeded by `seed` and
/// the variable's name (candle's CPU RNG cannot be seeded). A run is therefore reproducible, and
/// a variable starts the same in two models that share it (a depth and a no-depth model).
pub fn seeded_var_builder(varmap: &VarMap, seed: u64, dtype: DType, device: &Device) -> candle_nn::VarBuilder<'static> {
    candle_nn::VarBuilder::from_backend(Box::new(SeededVars { map: varmap.clone(), seed }), dtype, device.clone())
}

struct SeededVars {
    map: VarMap,
    seed: u64,
}

impl candle_nn::var_builder::SimpleBackend for SeededVars {
    fn get(&self, s: candle_core::Shape, name: &str, h: candle_nn::Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        if !self.map.data().lock().expect("varmap lock").contains_key(name) {
            let t = seeded_init(&s, h, self.seed, name)?.to_dtype(dtype)?.to_device(dev)?;
            self.map.data().lock().expect("varmap lock").insert(name.to_string(), Var::from_tensor(&t)?);
        }
        self.map.get(s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("`{name}`: a fresh model has no tensor without a shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.map.data().lock().expect("varmap lock").contains_key(name)
    }
}

/// `init` sampled with a ChaCha RNG seeded by (seed, FNV-1a of `name`), the same distributions
/// as candle's `Init::var`.
fn seeded_init(shape: &candle_core::Shape, init: candle_nn::Init, seed: u64, name: &str) -> Result<Tensor> {
    use candle_nn::init::{Init, NormalOrUniform};
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let name_hash = name.bytes().fold(0xcbf29ce484222325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100000001b3));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ name_hash);
    let n = shape.elem_count();
    let normal = |rng: &mut rand_chacha::ChaCha8Rng, mean: f64, std: f64| -> Vec<f32> {
        let d = rand_distr::Normal::new(mean, std.max(0.0)).expect("finite std");
        (0..n).map(|_| d.sample(rng) as f32).collect()
    };
    let uniform = |rng: &mut rand_chacha::ChaCha8Rng, lo: f64, up: f64| -> Vec<f32> {
        let d = rand_distr::Uniform::new(lo, up.max(lo + f64::EPSILON)).expect("lo < up");
        (0..n).map(|_| d.sample(rng) as f32).collect()
    };
    let values = match init {
        Init::Const(v) => vec![v as f32; n],
        Init::Randn { mean, stdev } => normal(&mut rng, mean, stdev),
        Init::Uniform { lo, up } => uniform(&mut rng, lo, up),
        Init::Kaiming { dist, fan, non_linearity } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Normal => normal(&mut rng, 0.0, std),
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(&mut rng, -bound, bound)
                }
            }
        }
    };
    Tensor::from_vec(values, shape.clone(), &Device::Cpu)
}
