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
    /// VLA stage: ego-status dropout, the chance that an example of a step trains without its
    /// ego velocity and acceleration (zeros at the ego MLP's input, so also in the action
    /// queries' ego embedding; the command stays, and the constant-velocity waypoint prior
    /// keeps the true speed). A planner that can read its kinematics off the ego status never
    /// needs the camera (the ego-status shortcut of open-loop planning); 0 = upstream's recipe.
    #[serde(default)]
    pub ego_dropout: f64,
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
            ego_dropout: 0.0,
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

    /// Whether training example `index` hides its ego kinematics at optimiser step `step`
    /// (`ego_dropout`): a draw seeded by (seed, step, index), so a resumed run and a rerun
    /// drop the same examples as the first run.
    pub fn ego_dropped(&self, step: usize, index: usize) -> bool {
        use rand::{Rng, SeedableRng};
        if self.ego_dropout <= 0.0 {
            return false;
        }
        let key = self.seed ^ (step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (index as u64).rotate_left(32);
        rand_chacha::ChaCha8Rng::seed_from_u64(key).random_bool(self.ego_dropout.min(1.0))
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

#[cfg(test)]
mod tests {
    use super::TrainConfig;

    #[test]
    fn ego_dropout_draws_its_fraction_the_same_way_every_run() {
        let draws = |p: f64| {
            let cfg = TrainConfig { ego_dropout: p, ..Default::default() };
            (0..100).flat_map(|step| (0..40).map(move |i| (step, i))).map(|(s, i)| cfg.ego_dropped(s, i)).collect::<Vec<bool>>()
        };
        assert!(draws(0.0).iter().all(|&d| !d), "0 keeps every ego status");
        assert!(draws(1.0).iter().all(|&d| d), "1 hides every one");
        let half = draws(0.5);
        let share = half.iter().filter(|&&d| d).count() as f64 / half.len() as f64;
        assert!((share - 0.5).abs() < 0.03, "dropped share {share}");
        assert_eq!(half, draws(0.5), "the same seed draws the same examples");
        // An example is not dropped at every step, nor every example at one step.
        assert!(half.chunks(40).any(|step| step.iter().any(|&d| d) && step.iter().any(|&d| !d)));
        assert!((0..40).any(|i| (0..100).map(|s| half[s * 40 + i]).collect::<std::collections::HashSet<_>>().len() == 2));
        let other = TrainConfig { ego_dropout: 0.5, seed: 7, ..Default::default() };
        assert_ne!(half, (0..4000).map(|k| other.ego_dropped(k / 40, k % 40)).collect::<Vec<_>>(), "another seed, another draw");
    }
}
