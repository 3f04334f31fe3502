//! The embedded synthetic driving world: roads, traffic, the front camera, and the scene
//! format shared with real data exported from NAVSIM.

pub mod camera;
pub mod geometry;
pub mod io;
pub mod provenance;
pub mod render;
pub mod road;
pub mod scene;
pub mod sheet;
pub mod traffic;

pub use camera::CameraModel;
pub use geometry::Pose2;
pub use scene::{generate, Command, EgoStatus, Scene, SceneMeta, SyntheticScene};
