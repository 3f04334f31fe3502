//! From a scene and a checkpoint to a rollout that a debugger or an evaluation can drive:
//! `load` (weights and the shipped files), `codec` (the frame tokenizer a session runs),
//! `prepare` (tokenised history, sequence, ego, depth, prefill), `layout` (the sequence
//! as the model sees it) and `runner` (one branch stepped
//! pair by pair, its frames decoded and measured).

pub mod attention_maps;
pub mod codec;
pub mod layout;
pub mod load;
pub mod prepare;
pub mod runner;
pub mod text;
