//! The front pinhole camera (CAM_F0-like): intrinsics and the mount on the ego.

use super::geometry::Pose2;
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics plus the camera's mount relative to the ego rear axle.
/// Camera axes are RDF (x right, y down, z forward); the camera looks along the ego's heading.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Mount position in the ego rear-axle frame (x forward, y left, z up), metres.
    pub position: [f64; 3],
}

impl CameraModel {
    /// Horizontal field of view of 64 degrees (close to NAVSIM's CAM_F0), 1.5 m above the road.
    pub fn front(width: u32, height: u32) -> Self {
        let hfov = 64f64.to_radians();
        let fx = width as f64 / 2.0 / (hfov / 2.0).tan();
        CameraModel { width, height, fx, fy: fx, cx: width as f64 / 2.0, cy: height as f64 / 2.0, position: [1.5, 0.0, 1.5] }
    }

    /// The same camera for an image resized to `width` x `height`.
    pub fn scaled(&self, width: u32, height: u32) -> Self {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        CameraModel { width, height, fx: self.fx * sx, fy: self.fy * sy, cx: self.cx * sx, cy: self.cy * sy, position: self.position }
    }

    /// 3x3 intrinsics, row-major.
    pub fn intrinsics(&self) -> [[f64; 3]; 3] {
        [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]
    }

    /// A point in the ego rear-axle frame (x fwd, y left, z up) to camera RDF coordinates.
    pub fn ego_to_camera(&self, p: [f64; 3]) -> [f64; 3] {
        let [x, y, z] = [p[0] - self.position[0], p[1] - self.position[1], p[2] - self.position[2]];
        [-y, -z, x]
    }

    /// Pixel (u, v) and depth of a point in the ego rear-axle frame, if in front of the camera.
    pub fn project_ego_point(&self, p: [f64; 3]) -> Option<(f64, f64, f64)> {
        let [xc, yc, zc] = self.ego_to_camera(p);
        (zc > 0.1).then(|| (self.fx * xc / zc + self.cx, self.fy * yc / zc + self.cy, zc))
    }

    /// Pixel and depth of a scene-frame point seen from the ego at `ego_pose` (road height z).
    pub fn project_world_point(&self, ego_pose: &Pose2, x: f64, y: f64, z: f64) -> Option<(f64, f64, f64)> {
        let rel = ego_pose.relative(&Pose2::new(x, y, 0.0));
        self.project_ego_point([rel.x, rel.y, z])
    }
}
