//! The argument groups several subcommands share, and their translation from clap's types to
//! the library's (`uniworld_model`).

use anyhow::{bail, Context, Result};
use std::path::PathBuf;
use uniworld_model::depth::DepthMode;
use uniworld_model::pipeline::codec::{DecodeContext, TokenizerChoice};
use uniworld_model::pipeline::load::{shipped_checkpoint, FrameDecodeChoice};
use uniworld_model::pipeline::text::prompts_from_tokenizer;
use uniworld_model::vla::prompts::Prompts;
use uniworld_model::vla::scheme::Scheme;
use uniworld_model::vla::Config;
use uniworld_model::world::scene::Command as DrivingCommand;

/// A model preset by name, or an error that lists the known ones.
pub fn preset(name: &str) -> Result<Config> {
    Config::preset(name).with_context(|| format!("unknown preset `{name}` (known: {:?})", Config::PRESETS))
}

/// Where upstream's SETUP.md puts the released files, under `--release DIR`.
pub const RELEASE_CHECKPOINT: &str = "ckpt_sft_navsim/unwrapped_model/pytorch_model.bin";
pub const RELEASE_TOKENIZER: &str = "tokenizer/diffusion_pytorch_model.safetensors";
pub const RELEASE_TEXT_TOKENIZER: &str = "phi-1_5/tokenizer.json";

/// A file of the release folder, which must be there.
fn release_file(dir: &std::path::Path, rel: &str) -> Result<PathBuf> {
    let p = dir.join(rel);
    if !p.is_file() {
        bail!("--release {}: {} is missing (upstream's layout: {RELEASE_CHECKPOINT}, {RELEASE_TOKENIZER}, optional {RELEASE_TEXT_TOKENIZER}); give the file with --checkpoint / --tokenizer", dir.display(), p.display());
    }
    Ok(p)
}

/// `START..END` (a non-empty range of seeds) from the flag `--what`.
pub fn seed_range(s: &str, what: &str) -> Result<(u64, u64)> {
    let (a, b) = s.split_once("..").with_context(|| format!("--{what} {s}: expected START..END"))?;
    let r: (u64, u64) = (
        a.trim().parse().with_context(|| format!("--{what} {s}: bad start `{a}`"))?,
        b.trim().parse().with_context(|| format!("--{what} {s}: bad end `{b}`"))?,
    );
    if r.0 >= r.1 {
        bail!("--{what} {s}: empty range (START must be below END)");
    }
    Ok(r)
}

/// `value` of the flag `--name`, which must be finite and in `lo..=hi`.
pub fn in_range(name: &str, value: f64, lo: f64, hi: f64) -> Result<f64> {
    if !(value.is_finite() && (lo..=hi).contains(&value)) {
        bail!("--{name} {value}: expected a finite number in [{lo:e}, {hi:e}]");
    }
    Ok(value)
}

/// `value` of the flag `--name`, which must be at least 1.
pub fn at_least_one(name: &str, value: usize) -> Result<usize> {
    if value == 0 {
        bail!("--{name} 0: expected at least 1");
    }
    Ok(value)
}

#[derive(clap::Args, Clone)]
pub struct ModelArgs {
    /// Model preset: uniworld_vla (the released 1.3 B model), small, tiny. Default: small, or
    /// uniworld_vla with --release.
    #[arg(long)]
    pub preset: Option<String>,
    /// The released Uni-World VLA as upstream's SETUP.md lays it out: DIR/tokenizer/
    /// diffusion_pytorch_model.safetensors, DIR/ckpt_sft_navsim/unwrapped_model/pytorch_model.bin
    /// and optionally DIR/phi-1_5/tokenizer.json. --checkpoint, --tokenizer and --text-tokenizer
    /// override its files.
    #[arg(long)]
    pub release: Option<PathBuf>,
    /// A Hugging Face tokenizer.json (Phi-1.5's) to tokenise the prompts with; refused if its ids
    /// differ from the preset's unless --prompt-ids-from-tokenizer.
    #[arg(long)]
    pub text_tokenizer: Option<PathBuf>,
    /// Use the ids --text-tokenizer gives even where they differ from the preset's.
    #[arg(long)]
    pub prompt_ids_from_tokenizer: bool,
    /// Model config JSON (overrides --preset).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Checkpoint (.safetensors or PyTorch .bin, upstream key names), or `random` for random
    /// weights. Default: the shipped trained model of preset `small` (with depth), random
    /// weights for the other presets.
    #[arg(long)]
    pub checkpoint: Option<CheckpointArg>,
    /// Seed for random weights and the synthetic scene.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Generation scheme A–E (paper Table 4; E = upstream's) for random weights; a checkpoint
    /// brings the scheme it was trained in.
    #[arg(long)]
    pub scheme: Option<Scheme>,
    /// Frame tokenizer: `patch` (the placeholder patch codes with the shipped trained decoder),
    /// `patch:FILE` (with that decoder), `placeholder` (the same codes, colour-shift decoding, no
    /// weights), `random[:PRESET]` (MagVIT-v2 with random weights; presets small, released) or a
    /// MagVIT-v2 .safetensors file.
    /// Default: `patch`, or the release's tokenizer with --release.
    #[arg(long)]
    pub tokenizer: Option<TokenizerChoice>,
    /// Which context pair decodes predicted frames: upstream-eval (ground-truth future pairs,
    /// as upstream's evaluation) or causal (only the observed pair).
    #[arg(long, default_value = "upstream-eval")]
    pub decode_context: DecodeContext,
    /// How frame logits become codes: argmax (upstream) or unweighted (the training loss's
    /// dynamic weighting undone: + ln(α/β) on the logit of the code a position holds now).
    #[arg(long, default_value = "argmax")]
    pub frame_decode: FrameDecodeChoice,
    /// Depth: auto (paper when the model has a depth encoder and the scene has depth maps),
    /// paper (fused context embeddings feed the LLM), upstream-release (fusion computed and
    /// discarded, as released), off.
    #[arg(long, value_enum, default_value = "auto")]
    pub depth: DepthArg,
    #[command(flatten)]
    pub convs: ConvArgs,
}

/// The precision of the MagVIT-v2 tokenizer's convolutions.
#[derive(clap::Args, Clone, Default)]
pub struct ConvArgs {
    /// Tokenizer convolutions: f32, or bf16 operands on the AMX tile unit (Intel Sapphire Rapids
    /// and later; f32 sums, x2-2.3 faster per frame there, codes near a sign change can flip);
    /// refused where the CPU has no AMX-BF16. The recording's `tokenizer_convs` says which ran.
    #[arg(long, value_enum, default_value = "f32")]
    pub tokenizer_convs: ConvPrecision,
}

#[derive(Clone, Copy, PartialEq, Eq, Debug, Default, clap::ValueEnum)]
pub enum ConvPrecision {
    #[default]
    F32,
    Bf16,
}

impl ConvArgs {
    /// Selects the precision for this process (`kernels::conv::set_bf16`).
    pub fn apply(&self) -> Result<()> {
        let bf16 = self.tokenizer_convs == ConvPrecision::Bf16;
        if bf16 && !uniworld_model::kernels::amx::available() {
            bail!("--tokenizer-convs bf16: this CPU has no AMX-BF16 tile unit (or the kernel did not grant it); use f32");
        }
        uniworld_model::kernels::conv::set_bf16(bf16);
        Ok(())
    }
}

impl ModelArgs {
    /// The checkpoint to load (None: random weights); without `--checkpoint`, the shipped model
    /// of the preset (`depth`: the depth model, else the no-depth one).
    pub fn checkpoint(&self, depth: bool) -> Result<Option<PathBuf>> {
        match (&self.checkpoint, &self.release) {
            (Some(CheckpointArg::Random), _) => Ok(None),
            (Some(CheckpointArg::File(p)), _) => Ok(Some(p.clone())),
            (None, Some(dir)) => Ok(Some(release_file(dir, RELEASE_CHECKPOINT)?)),
            (None, None) if self.config.is_some() => Ok(None),
            (None, None) => Ok(shipped_checkpoint(&self.preset_name(), depth)?),
        }
    }

    /// `--preset`, else `uniworld_vla` with `--release`, else `small`.
    pub fn preset_name(&self) -> String {
        match (&self.preset, &self.release) {
            (Some(p), _) => p.clone(),
            (None, Some(_)) => "uniworld_vla".into(),
            (None, None) => "small".into(),
        }
    }

    /// `--tokenizer`, else the release's MagVIT-v2, else the patch tokenizer.
    pub fn tokenizer(&self) -> Result<TokenizerChoice> {
        Ok(match (&self.tokenizer, &self.release) {
            (Some(t), _) => t.clone(),
            (None, Some(dir)) => TokenizerChoice::File(release_file(dir, RELEASE_TOKENIZER)?),
            (None, None) => TokenizerChoice::Patch(None),
        })
    }

    /// The prompt ids from `--text-tokenizer` (or the release's `phi-1_5/tokenizer.json`), if
    /// one is given; else the preset's own (`None`).
    pub fn prompts(&self, cfg: &Config) -> Result<Option<Prompts>> {
        let file = match (&self.text_tokenizer, &self.release) {
            (Some(f), _) => Some(f.clone()),
            (None, Some(dir)) => Some(dir.join(RELEASE_TEXT_TOKENIZER)).filter(|p| p.exists()),
            (None, None) => None,
        };
        Ok(match file {
            Some(f) => Some(prompts_from_tokenizer(&f, cfg, self.prompt_ids_from_tokenizer)?),
            None => None,
        })
    }

    /// The model config: `--config FILE`, else the preset, in `--scheme` when given.
    pub fn config(&self) -> Result<Config> {
        let cfg = match &self.config {
            Some(p) => {
                let text = uniworld_model::files::read_text(p, uniworld_model::files::MAX_SMALL_JSON, "model config")?;
                Config::from_json(&text).with_context(|| format!("{}: not a model config", p.display()))?
            }
            None => preset(&self.preset_name())?,
        };
        Ok(match self.scheme {
            Some(s) => cfg.with_scheme(s),
            None => cfg,
        })
    }
}

/// What every recorded rollout takes besides its output file: the model, overwriting, live
/// viewing.
#[derive(clap::Args, Clone)]
pub struct SessionArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Overwrite an existing output file.
    #[arg(long)]
    pub force: bool,
    #[command(flatten)]
    pub live: LiveArgs,
}

/// Live viewing, in addition to the file.
#[derive(clap::Args, Clone, Default)]
pub struct LiveArgs {
    /// Serve the recording over gRPC while it is made (and until Ctrl-C) for a viewer on
    /// another machine: `rerun --connect rerun+http://127.0.0.1:PORT/proxy` through an SSH tunnel.
    #[arg(long)]
    pub serve: bool,
    /// Address the server binds (127.0.0.1 = reachable only through a tunnel). Use 0.0.0.0 to
    /// expose it on every interface.
    #[arg(long, default_value = "127.0.0.1", requires = "serve")]
    pub bind: String,
    #[arg(long, default_value_t = 9876, requires = "serve")]
    pub port: u16,
    /// Also stream to a running viewer: HOST:PORT or rerun+http://HOST:PORT/proxy.
    #[arg(long)]
    pub connect: Option<String>,
}

impl LiveArgs {
    pub fn live(&self) -> crate::record::sinks::Live {
        crate::record::sinks::Live { serve: self.serve.then(|| format!("{}:{}", self.bind, self.port)), connect: self.connect.clone() }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Debug, clap::ValueEnum)]
pub enum CommandArg {
    Left,
    Straight,
    Right,
}

impl CommandArg {
    pub fn command(self) -> DrivingCommand {
        match self {
            CommandArg::Left => DrivingCommand::Left,
            CommandArg::Straight => DrivingCommand::Straight,
            CommandArg::Right => DrivingCommand::Right,
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Debug, clap::ValueEnum)]
pub enum DepthArg {
    Auto,
    Paper,
    UpstreamRelease,
    Off,
}

impl DepthArg {
    pub fn mode(self) -> Option<DepthMode> {
        match self {
            DepthArg::Auto => None,
            DepthArg::Paper => Some(DepthMode::Paper),
            DepthArg::UpstreamRelease => Some(DepthMode::UpstreamRelease),
            DepthArg::Off => Some(DepthMode::Off),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DTypeArg {
    F32,
    Bf16,
}

impl DTypeArg {
    pub fn dtype(self) -> candle_core::DType {
        match self {
            DTypeArg::F32 => candle_core::DType::F32,
            DTypeArg::Bf16 => candle_core::DType::BF16,
        }
    }
}

/// `--checkpoint FILE | random`.
#[derive(Debug, Clone, PartialEq)]
pub enum CheckpointArg {
    Random,
    File(PathBuf),
}

impl std::str::FromStr for CheckpointArg {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(if s == "random" { CheckpointArg::Random } else { CheckpointArg::File(s.into()) })
    }
}
