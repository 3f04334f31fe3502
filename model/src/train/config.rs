//! What a training run is configured with and what each step measures (spec §9; upstream
//! training/fine-tune_navsim.py): the loss weights, AdamW's hyper-parameters and the schedule.

use serde::{Deserialize, Serialize};

/// One training sample: a full sequence (its scheme's layout) and its targets.
#[derive(Debug, Clone)]
pub struct Example {
    pub ids: Vec<u32>,
    /// Position-aligned labels (-100 where no loss).
    pub labels: Vec<i64>,
    pub ego: [f32; 8],
    /// GT (x, y, heading) at each action query's time, in order (scheme E: the 8 waypoints).
    pub waypoints: Vec<[f32; 3]>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainConfig {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub warmup: usize,
    /// Floor of the cosine as a fraction of `lr` (upstream 0.1).
    pub min_lr_ratio: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub clip: f64,
    pub video_coeff: f64,
    pub traj_coeff: f64,
    pub alpha: f32,
    pub beta: f32,
    pub seed: u64,
    /// Learning-rate multiplier for the action head (`HEAD_PREFIXES`). Adam moves each weight
    /// by about `lr` per step, and the zero-initialised output layer must grow to metre-scale
    /// outputs: a linear probe on the head's input after 100 steps reads the waypoints far
    /// better than the head does (the small presets' recipe uses 10).
    #[serde(default = "one")]
    pub head_lr_mult: f64,
    /// Start the action head's output layer at the mean training residual (bias) with zero
    /// weights, instead of candle's random init.
    #[serde(default)]
    pub init_head_bias: bool,
    /// Tokenizer stage: weight of LFQ's commitment mean((z − sign z)²) (upstream 0.25).
    #[serde(default = "quarter")]
    pub commitment_weight: f64,
    /// Tokenizer stage: weight of MagVIT-v2's entropy penalty (upstream 0.1; cards written
    /// before it existed read 0, which is how those runs trained).
    #[serde(default)]
    pub entropy_weight: f64,
    /// Its softmax temperature over the codebook (upstream 0.01).
    #[serde(default = "hundredth")]
    pub entropy_temperature: f64,
}

fn one() -> f64 {
    1.0
}

fn quarter() -> f64 {
    0.25
}

fn hundredth() -> f64 {
    0.01
}

/// Parameters in the learning-rate group of `TrainConfig::head_lr_mult`.
pub const HEAD_PREFIXES: [&str; 2] = ["pred_act_mlps.", "pred_trajectory."];

pub(crate) fn in_head_group(name: &str) -> bool {
    HEAD_PREFIXES.iter().any(|p| name.starts_with(p))
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 1000,
            batch: 2,
            lr: 1e-3,
            warmup: 50,
            min_lr_ratio: 0.1,
            weight_decay: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            clip: 2.0,
            video_coeff: 0.3,
            traj_coeff: 1.0,
            alpha: 1.0,
            beta: 0.4,
            seed: 10086,
            head_lr_mult: 1.0,
            init_head_bias: true,
            commitment_weight: quarter(),
            entropy_weight: 0.1,
            entropy_temperature: hundredth(),
        }
    }
}

impl TrainConfig {
    /// Linear warm-up, then half-cosine down to `min_lr_ratio · lr` at `steps`.
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let progress = (step - self.warmup) as f64 / (self.steps.saturating_sub(self.warmup)).max(1) as f64;
        let floor = self.lr * self.min_lr_ratio;
        floor + (self.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
    }
}

/// What one step measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepLog {
    pub step: usize,
    pub lr: f64,
    pub loss: f64,
    pub frame_loss: f64,
    pub traj_loss: f64,
    pub grad_norm: f64,
}
