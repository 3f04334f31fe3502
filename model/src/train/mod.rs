//! Training on the synthetic world (spec §9; upstream training/fine-tune_navsim.py): the VLA
//! (teacher-forced, any scheme, with or without depth), the MagVIT-v2 tokenizer, and the patch
//! tokenizer's decoder — each a stage over `driver::train`, the one loop, writing a checkpoint,
//! its optimizer state and a card; every run is seeded and resumable.
//!
//! Files: `config` (hyper-parameters, examples, step logs) and `spec` (what a run trains) are
//! leaves; `adamw`, `seeded` and `objectives` are the numerics; `driver` the loop; `card` what
//! a run writes about itself; `init` where weights start; `vla`, `tokenizer` and
//! `patch_decoder` the stages.

pub mod adamw;
pub mod card;
pub mod config;
pub mod driver;
pub mod init;
pub mod objectives;
pub mod patch_decoder;
pub mod seeded;
pub mod spec;
pub mod tokenizer;
pub mod vla;

pub use adamw::{optim_path, save, AdamW};
pub use card::{Card, DecoderValidation, HeadRefit};
pub use config::{Example, StepLog, TrainConfig, HEAD_PREFIXES};
pub use objectives::{patch_decoder_step, tokenizer_loss, tokenizer_step, TokenizerSample, Trainer};
pub use seeded::seeded_var_builder;
pub use spec::TrainSpec;
pub use vla::build_example;
