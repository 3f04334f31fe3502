//! Planar geometry shared by the world, the renderer and the metrics: SE(2) poses and
//! arc-length parameterised polylines.

use serde::{Deserialize, Serialize};

/// Wrap an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = (a + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
    if a <= -std::f64::consts::PI {
        a += 2.0 * std::f64::consts::PI;
    }
    a
}

/// A planar pose: position in metres, heading in radians (CCW positive, x forward / y left in
/// the local frame, as NAVSIM stores poses).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
}

impl Pose2 {
    pub const fn new(x: f64, y: f64, heading: f64) -> Self {
        Self { x, y, heading }
    }

    /// `self ∘ rel`: a pose given relative to `self` mapped into the frame `self` lives in.
    pub fn compose(&self, rel: &Pose2) -> Pose2 {
        let (s, c) = self.heading.sin_cos();
        Pose2 { x: self.x + c * rel.x - s * rel.y, y: self.y + s * rel.x + c * rel.y, heading: wrap_angle(self.heading + rel.heading) }
    }

    /// `self⁻¹ ∘ other`: `other` expressed in the frame of `self`.
    pub fn relative(&self, other: &Pose2) -> Pose2 {
        let (s, c) = self.heading.sin_cos();
        let (dx, dy) = (other.x - self.x, other.y - self.y);
        Pose2 { x: c * dx + s * dy, y: -s * dx + c * dy, heading: wrap_angle(other.heading - self.heading) }
    }

    /// A point given in this pose's frame, in the parent frame.
    pub fn transform_point(&self, px: f64, py: f64) -> (f64, f64) {
        let (s, c) = self.heading.sin_cos();
        (self.x + c * px - s * py, self.y + s * px + c * py)
    }

    /// The four corners of a box of `length` x `width` centred `center_offset` ahead of this
    /// pose, in NAVSIM order FL, RL, RR, FR.
    pub fn box_corners(&self, center_offset: f64, length: f64, width: f64) -> [(f64, f64); 4] {
        let (hl, hw) = (length / 2.0, width / 2.0);
        [
            self.transform_point(center_offset + hl, hw),
            self.transform_point(center_offset - hl, hw),
            self.transform_point(center_offset - hl, -hw),
            self.transform_point(center_offset + hl, -hw),
        ]
    }
}

/// A polyline with cumulative arc length, used for lane centerlines and routes.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Path {
    pub points: Vec<Pose2>,
    #[serde(skip)]
    pub s: Vec<f64>,
}

/// Where a point projects onto a path.
#[derive(Debug, Clone, Copy)]
pub struct Projection {
    /// Arc length of the nearest point.
    pub s: f64,
    /// Signed lateral offset, positive to the left of the path direction.
    pub lateral: f64,
    pub heading: f64,
}

impl Path {
    pub fn new(points: Vec<Pose2>) -> Self {
        let mut p = Path { points, s: Vec::new() };
        p.rebuild_arclength();
        p
    }

    pub fn rebuild_arclength(&mut self) {
        self.s.clear();
        let mut acc = 0.0;
        for (i, p) in self.points.iter().enumerate() {
            if i > 0 {
                let q = &self.points[i - 1];
                acc += ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt();
            }
            self.s.push(acc);
        }
    }

    pub fn length(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }

    /// The pose at arc length `s` (clamped to the path; linear position, interpolated heading).
    pub fn sample(&self, s: f64) -> Pose2 {
        let n = self.points.len();
        if n == 1 || s <= 0.0 {
            return self.points[0];
        }
        if s >= self.length() {
            return self.points[n - 1];
        }
        let i = self.s.partition_point(|&v| v <= s).clamp(1, n - 1);
        let (a, b) = (&self.points[i - 1], &self.points[i]);
        let t = (s - self.s[i - 1]) / (self.s[i] - self.s[i - 1]).max(1e-12);
        Pose2 { x: a.x + t * (b.x - a.x), y: a.y + t * (b.y - a.y), heading: wrap_angle(a.heading + t * wrap_angle(b.heading - a.heading)) }
    }

    /// Nearest point on the path to (x, y), over segments `range` (all when `None`).
    pub fn project(&self, x: f64, y: f64) -> Projection {
        self.project_segments(x, y, 0..self.points.len().saturating_sub(1))
    }

    pub fn project_segments(&self, x: f64, y: f64, segments: impl IntoIterator<Item = usize>) -> Projection {
        let mut best = (f64::INFINITY, Projection { s: 0.0, lateral: 0.0, heading: 0.0 });
        for i in segments {
            let (a, b) = (&self.points[i], &self.points[i + 1]);
            let (dx, dy) = (b.x - a.x, b.y - a.y);
            let len2 = dx * dx + dy * dy;
            if len2 <= 0.0 {
                continue;
            }
            let t = (((x - a.x) * dx + (y - a.y) * dy) / len2).clamp(0.0, 1.0);
            let (px, py) = (a.x + t * dx, a.y + t * dy);
            let d2 = (x - px).powi(2) + (y - py).powi(2);
            if d2 < best.0 {
                let len = len2.sqrt();
                let cross = (dx * (y - a.y) - dy * (x - a.x)) / len;
                best = (d2, Projection { s: self.s[i] + t * len, lateral: cross.signum() * d2.sqrt(), heading: dy.atan2(dx) });
            }
        }
        best.1
    }

    /// Curvature (1/m) estimated from the heading change around arc length `s`.
    pub fn curvature_at(&self, s: f64) -> f64 {
        let ds = 2.0;
        let a = self.sample(s - ds);
        let b = self.sample(s + ds);
        wrap_angle(b.heading - a.heading) / (2.0 * ds)
    }

    /// The path shifted laterally by `offset` (positive = left).
    pub fn offset(&self, offset: f64) -> Path {
        Path::new(
            self.points.iter().map(|p| Pose2::new(p.x - offset * p.heading.sin(), p.y + offset * p.heading.cos(), p.heading)).collect(),
        )
    }

    /// The same path driven the other way.
    pub fn reversed(&self) -> Path {
        Path::new(self.points.iter().rev().map(|p| Pose2::new(p.x, p.y, wrap_angle(p.heading + std::f64::consts::PI))).collect())
    }

    pub fn transformed(&self, frame: &Pose2) -> Path {
        Path::new(self.points.iter().map(|p| frame.compose(p)).collect())
    }
}

/// Builds a path from straight and circular pieces, sampled every `step` metres.
pub struct PathBuilder {
    points: Vec<Pose2>,
    step: f64,
}

impl PathBuilder {
    pub fn new(start: Pose2, step: f64) -> Self {
        Self { points: vec![start], step }
    }

    fn last(&self) -> Pose2 {
        *self.points.last().expect("builder starts with one point")
    }

    pub fn straight(mut self, length: f64) -> Self {
        let p0 = self.last();
        let n = (length / self.step).ceil().max(1.0) as usize;
        for i in 1..=n {
            let d = length * i as f64 / n as f64;
            self.points.push(Pose2::new(p0.x + d * p0.heading.cos(), p0.y + d * p0.heading.sin(), p0.heading));
        }
        self
    }

    /// A circular arc of `radius` turning by `angle` (positive = left).
    pub fn arc(mut self, radius: f64, angle: f64) -> Self {
        let p0 = self.last();
        let length = radius * angle.abs();
        let n = (length / self.step).ceil().max(1.0) as usize;
        let side = angle.signum();
        // Centre of the turn, to the left for a left turn.
        let (cx, cy) = (p0.x - side * radius * p0.heading.sin(), p0.y + side * radius * p0.heading.cos());
        for i in 1..=n {
            let h = p0.heading + angle * i as f64 / n as f64;
            self.points.push(Pose2::new(cx + side * radius * h.sin(), cy - side * radius * h.cos(), wrap_angle(h)));
        }
        self
    }

    pub fn build(self) -> Path {
        Path::new(self.points)
    }
}

/// Even-odd point-in-polygon; points exactly on an edge may go either way.
pub fn point_in_polygon(x: f64, y: f64, poly: &[(f64, f64)]) -> bool {
    let mut inside = false;
    let n = poly.len();
    let mut j = n.wrapping_sub(1);
    for i in 0..n {
        let (xi, yi) = poly[i];
        let (xj, yj) = poly[j];
        if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
            inside = !inside;
        }
        j = i;
    }
    inside
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compose_and_relative_are_inverse() {
        let a = Pose2::new(3.0, -2.0, 0.7);
        let b = Pose2::new(-1.0, 5.0, -2.9);
        let r = a.relative(&b);
        let back = a.compose(&r);
        assert!((back.x - b.x).abs() < 1e-12 && (back.y - b.y).abs() < 1e-12);
        assert!(wrap_angle(back.heading - b.heading).abs() < 1e-12);
    }

    #[test]
    fn arc_ends_where_geometry_says() {
        let p = PathBuilder::new(Pose2::default(), 0.5).arc(10.0, std::f64::consts::FRAC_PI_2).build();
        let end = p.points.last().unwrap();
        assert!((end.x - 10.0).abs() < 1e-9 && (end.y - 10.0).abs() < 1e-9, "{end:?}");
        assert!((p.length() - 10.0 * std::f64::consts::FRAC_PI_2).abs() < 0.01);
        let proj = p.project(0.0, 10.0);
        assert!(proj.lateral > 0.0, "centre of a left turn lies to the left");
    }
}
