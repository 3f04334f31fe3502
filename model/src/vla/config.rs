//! Model configuration: Phi backbone, unified vocabulary and sequence layout, as one plain
//! struct with presets (upstream: Showo + microsoft/phi-1_5 config, configs/sft_navsim).

use super::scheme::{Scheme, StepPlan};
pub use super::sequence::LayoutConfig;
pub use super::tokens::VocabConfig;
use serde::{Deserialize, Serialize};

/// Phi decoder hyper-parameters (HF `PhiConfig` names).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhiConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub partial_rotary_factor: f64,
    pub rope_theta: f64,
    pub layer_norm_eps: f64,
    /// Per-head LayerNorm on q and k before RoPE; upstream forces it on.
    pub qk_layernorm: bool,
    pub max_position_embeddings: usize,
}

impl PhiConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
    pub fn rotary_dim(&self) -> usize {
        (self.head_dim() as f64 * self.partial_rotary_factor) as usize
    }
}

/// The whole model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub name: String,
    pub phi: PhiConfig,
    pub vocab: VocabConfig,
    pub layout: LayoutConfig,
    /// Ego MLP input width: [vx, vy, ax, ay, command one-hot x4].
    pub ego_dim: usize,
    /// Action head output per waypoint: (x, y, heading).
    pub waypoint_dim: usize,
    /// Rows of `action_queries` (upstream `init_action(8, 3)`: 8 whatever the rollout length).
    #[serde(default = "default_action_queries")]
    pub action_queries: usize,
    /// The depth encoder under `depth_encoder.*` (spec §8); `None` = a depth-free model.
    #[serde(default)]
    pub depth: Option<crate::depth::DepthConfig>,
    /// What the action head's output is added to (upstream: nothing).
    #[serde(default)]
    pub waypoint_prior: WaypointPrior,
    /// Add the ego MLP output to every action query's input embedding (upstream: no, the ego
    /// status reaches the queries only through attention to its one token). From scratch on a
    /// CPU budget, attention that starts uniform over ~1.5 k tokens hands the query 1/1500 of
    /// the ego token, and 300 steps learn only the mean trajectory; with the ego status in the
    /// query's own residual stream the head reads it from step one.
    #[serde(default)]
    pub ego_in_action_queries: bool,
    /// The order of future frames and actions (upstream: E).
    #[serde(default)]
    pub scheme: Scheme,
}

/// A fixed trajectory the action head predicts the residual to. Upstream regresses absolute
/// waypoints (`None`); a model trained from scratch on a CPU budget learns far faster as a
/// correction to constant velocity, so the small presets use `ConstantVelocity`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WaypointPrior {
    #[default]
    None,
    /// Waypoint k at (|v| · 0.5(k+1), 0, 0): the ego speed held along the current heading.
    ConstantVelocity,
}

fn default_action_queries() -> usize {
    8
}

impl Config {
    /// The released Uni-World VLA (Phi-1.5, 1.3 B parameters, 66 690-row vocabulary).
    pub fn uniworld_vla() -> Config {
        Config {
            name: "uniworld_vla".into(),
            phi: PhiConfig {
                hidden_size: 2048,
                intermediate_size: 8192,
                num_hidden_layers: 24,
                num_attention_heads: 32,
                partial_rotary_factor: 0.5,
                rope_theta: 10000.0,
                layer_norm_eps: 1e-5,
                qk_layernorm: true,
                max_position_embeddings: 2048,
            },
            vocab: VocabConfig { text_vocab: 50295, endoftext_id: 50256, codebook_size: 8192, dynamic_size: 8192 },
            layout: LayoutConfig {
                system_prompt_len: 28,
                user_prompt_len: 18,
                prev_1s_dynamic_frames: 9,
                prev_2s_dynamic_frames: 9,
                context_tokens: 448,
                dynamic_tokens: 28,
                actions: 8,
                context_grid: (16, 28),
                dynamic_grid: (4, 7),
            },
            ego_dim: 8,
            waypoint_dim: 3,
            action_queries: 8,
            depth: Some(crate::depth::DepthConfig::released()),
            waypoint_prior: WaypointPrior::None,
            ego_in_action_queries: false,
            scheme: Scheme::E,
        }
    }

    /// A small model for CPU training and the default demo: the real sequence layout and
    /// token space shape, with a narrow backbone and small codebooks.
    pub fn small() -> Config {
        let mut c = Config::uniworld_vla();
        c.name = "small".into();
        c.phi = PhiConfig { hidden_size: 128, intermediate_size: 512, num_hidden_layers: 4, num_attention_heads: 4, ..c.phi };
        c.vocab = VocabConfig { text_vocab: 64, endoftext_id: 63, codebook_size: 512, dynamic_size: 512 };
        c.depth = Some(crate::depth::DepthConfig { width: 128, heads: 8, tokenizer: crate::tokenizer::MagvitConfig::small() });
        c.waypoint_prior = WaypointPrior::ConstantVelocity;
        c.ego_in_action_queries = true;
        c
    }

    /// A very small model for tests.
    pub fn tiny() -> Config {
        let mut c = Config::small();
        c.name = "tiny".into();
        c.phi = PhiConfig { hidden_size: 32, intermediate_size: 64, num_hidden_layers: 2, num_attention_heads: 2, ..c.phi };
        c.vocab = VocabConfig { text_vocab: 40, endoftext_id: 39, codebook_size: 64, dynamic_size: 64 };
        c.layout.prev_1s_dynamic_frames = 2;
        c.layout.prev_2s_dynamic_frames = 2;
        c.layout.context_tokens = 16;
        c.layout.context_grid = (4, 4);
        c.layout.system_prompt_len = 6;
        c.layout.user_prompt_len = 5;
        c.depth = None;
        c
    }

    pub fn preset(name: &str) -> Option<Config> {
        match name {
            "uniworld_vla" | "uniworld-vla" => Some(Config::uniworld_vla()),
            "small" => Some(Config::small()),
            "tiny" => Some(Config::tiny()),
            _ => None,
        }
    }

    pub const PRESETS: [&'static str; 3] = ["uniworld_vla", "small", "tiny"];

    /// The same model laid out in another scheme: one action query per predicted waypoint (at
    /// least upstream's 8), and RoPE positions for the whole sequence.
    pub fn with_scheme(mut self, scheme: Scheme) -> Config {
        self.scheme = scheme;
        self.action_queries = scheme.queries(self.layout.actions).max(8);
        self.phi.max_position_embeddings = self.phi.max_position_embeddings.max(self.sequence_len());
        self
    }

    /// The steps of this model's rollout.
    pub fn plan(&self) -> Vec<StepPlan> {
        self.scheme.plan(self.layout.actions)
    }

    /// Tokens of the full (training-form) sequence: prompt and history, then per step a frame
    /// slot and an action group.
    pub fn sequence_len(&self) -> usize {
        let l = &self.layout;
        let prefix = 2
            + l.system_prompt_len
            + (l.dynamic_tokens + 2) * (l.prev_1s_dynamic_frames + l.prev_2s_dynamic_frames)
            + 2 * (l.context_tokens + 2)
            + 3
            + l.user_prompt_len;
        prefix + self.plan().iter().map(|s| l.dynamic_tokens + 2 + s.waypoints.len() + 2).sum::<usize>()
    }

    pub fn tokens(&self) -> super::tokens::TokenSpace {
        super::tokens::TokenSpace::new(self.vocab)
    }

    /// Embedding / lm_head rows.
    pub fn total_vocab(&self) -> usize {
        self.tokens().total_rows() as usize
    }

    pub fn from_json(text: &str) -> Result<Config, serde_json::Error> {
        serde_json::from_str(text)
    }
}
