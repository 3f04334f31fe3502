//! The NAVSIM v1.1 PDM score (metrics reference §1): interpolation of the 2 Hz waypoints,
//! LQR + kinematic bicycle simulation, the scorer's sub-metrics and their aggregation.

pub mod interpolate;
pub mod state;
pub mod tracker;
