//! Recording rollouts to Rerun, the only part of uniworld that names rerun. A session steps
//! the model on the calling thread and sends what each pair produced over a bounded channel to
//! the recorder thread, which logs it under one entity hierarchy; the file is written as
//! `FILE.partial` and renamed when whole.
//!
//! `session` drives the branches, `recorder` logs (with `bev` for the ego-centred BEV and
//! `mask` for the attention-mask pictures, `heatmaps` for where the action query looks), `blueprint` lays out the viewer, `sinks` opens the
//! file/server/viewer streams, `signals` handles Ctrl-C, `launch` turns the CLI's arguments
//! into a session.

mod bev;
pub mod blueprint;
pub mod common;
mod heatmaps;
pub mod launch;
mod mask;
pub mod recorder;
pub mod session;
pub mod signals;
pub mod sinks;

pub use session::{BranchSpec, FrameSource, Pace};
