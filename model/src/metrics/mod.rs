//! Metrics: the NAVSIM v1.1 PDM score and the video metrics (metrics reference).

pub mod i3d;
pub mod pdm;
pub mod savgol;
pub mod video;
