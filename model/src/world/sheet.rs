//! A contact sheet PNG of a scene for a person to look at: camera frames, depth, and a BEV
//! sketch of the map, agents and the expert's waypoints.

use super::geometry::Pose2;
use super::road::{LineKind, PolygonKind};
use super::scene::{colorize_depth, resize_frame, Scene, SceneMeta};
use super::traffic::ego_dims;
use image::{imageops, Rgb, RgbImage};

/// A top-down raster: x forward is up, y left is left, `scale` pixels per metre.
pub struct BevCanvas {
    pub img: RgbImage,
    scale: f64,
    /// Scene coordinates of the image centre.
    center: (f64, f64),
}

impl BevCanvas {
    pub fn new(size: u32, metres: f64, center: (f64, f64)) -> Self {
        Self { img: RgbImage::from_pixel(size, size, Rgb([34, 94, 40])), scale: size as f64 / metres, center }
    }

    fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        let half = self.img.width() as f64 / 2.0;
        (half - (y - self.center.1) * self.scale, half - (x - self.center.0) * self.scale)
    }

    /// Scanline fill of a polygon given in scene metres.
    pub fn fill_polygon(&mut self, pts: &[[f64; 2]], color: [u8; 3]) {
        let px: Vec<(f64, f64)> = pts.iter().map(|p| self.to_px(p[0], p[1])).collect();
        let (w, h) = self.img.dimensions();
        let y_min = px.iter().map(|p| p.1).fold(f64::INFINITY, f64::min).max(0.0) as u32;
        let y_max = (px.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max).min(h as f64 - 1.0)).max(0.0) as u32;
        let mut xs = Vec::new();
        for row in y_min..=y_max {
            let yc = row as f64 + 0.5;
            xs.clear();
            for i in 0..px.len() {
                let (a, b) = (px[i], px[(i + 1) % px.len()]);
                if (a.1 > yc) != (b.1 > yc) {
                    xs.push(a.0 + (yc - a.1) * (b.0 - a.0) / (b.1 - a.1));
                }
            }
            xs.sort_by(f64::total_cmp);
            for pair in xs.chunks(2) {
                if let [x0, x1] = pair {
                    let (a, b) = (x0.max(0.0) as u32, (x1.min(w as f64 - 1.0)).max(0.0) as u32);
                    for col in a..=b.min(w - 1) {
                        self.img.put_pixel(col, row, Rgb(color));
                    }
                }
            }
        }
    }

    pub fn polyline(&mut self, pts: &[[f64; 2]], color: [u8; 3]) {
        for seg in pts.windows(2) {
            let (a, b) = (self.to_px(seg[0][0], seg[0][1]), self.to_px(seg[1][0], seg[1][1]));
            let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
            for i in 0..=n {
                let t = i as f64 / n as f64;
                let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
                if x >= 0.0 && y >= 0.0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
                    self.img.put_pixel(x as u32, y as u32, Rgb(color));
                }
            }
        }
    }

    pub fn dot(&mut self, x: f64, y: f64, radius: f64, color: [u8; 3]) {
        let (cx, cy) = self.to_px(x, y);
        let r = radius.max(1.0);
        for dy in -(r as i64)..=(r as i64) {
            for dx in -(r as i64)..=(r as i64) {
                let (px, py) = (cx as i64 + dx, cy as i64 + dy);
                if (dx * dx + dy * dy) as f64 <= r * r
                    && px >= 0
                    && py >= 0
                    && (px as u32) < self.img.width()
                    && (py as u32) < self.img.height()
                {
                    self.img.put_pixel(px as u32, py as u32, Rgb(color));
                }
            }
        }
    }

    pub fn boxed(&mut self, center: &Pose2, length: f64, width: f64, color: [u8; 3]) {
        let c = center.box_corners(0.0, length, width);
        let pts: Vec<[f64; 2]> = c.iter().map(|p| [p.0, p.1]).collect();
        self.fill_polygon(&pts, color);
    }
}

/// BEV sketch of a scene at t: drivable area, lines, agents, ego, GT waypoints.
pub fn bev_sketch(meta: &SceneMeta, size: u32) -> RgbImage {
    let mut c = BevCanvas::new(size, 100.0, (35.0, 0.0));
    for p in meta.map.polygons.iter().filter(|p| p.kind.is_drivable_area()) {
        c.fill_polygon(&p.points, [90, 90, 95]);
    }
    for p in meta.map.polygons.iter().filter(|p| p.kind == PolygonKind::LaneConnector) {
        c.fill_polygon(&p.points, [105, 105, 112]);
    }
    for l in &meta.map.lane_lines {
        let color = if l.kind == LineKind::Center { [220, 185, 45] } else { [225, 225, 220] };
        c.polyline(&l.points, color);
    }
    let now = meta.current_frame;
    for a in &meta.agents {
        let s = &a.states[now];
        c.boxed(&Pose2::new(s.x, s.y, s.heading), a.length, a.width, [70, 130, 220]);
    }
    let ego = meta.current_ego().pose();
    c.boxed(&ego.compose(&Pose2::new(ego_dims::REAR_AXLE_TO_CENTER, 0.0, 0.0)), ego_dims::LENGTH, ego_dims::WIDTH, [240, 240, 240]);
    for w in &meta.waypoints {
        c.dot(w.x, w.y, 2.5, [0x59, 0xa1, 0x4f]);
    }
    c.img
}

/// Contact sheet: 6 frames (t-1.9, t-1.0, t, t+1, t+2, t+4) over their depth maps, and the BEV.
pub fn contact_sheet(scene: &Scene) -> RgbImage {
    let (tw, th) = (224u32, 128u32);
    let picks: Vec<usize> = [0usize, 9, 19, 29, 39, 59].into_iter().filter(|&i| i < scene.frames.len()).collect();
    let bev = 2 * th;
    let mut sheet = RgbImage::from_pixel(tw * 3 + bev, th * 4, Rgb([16, 16, 16]));
    for (k, &i) in picks.iter().enumerate() {
        let f = resize_frame(&scene.frames[i], tw, th);
        let (col, row) = ((k % 3) as u32, (k / 3) as u32 * 2);
        imageops::replace(&mut sheet, &f.rgb, (col * tw) as i64, (row * th) as i64);
        let d = colorize_depth(&f.depth, tw, th, 80.0);
        imageops::replace(&mut sheet, &d, (col * tw) as i64, ((row + 1) * th) as i64);
    }
    let b = bev_sketch(&scene.meta, bev);
    imageops::replace(&mut sheet, &b, (tw * 3) as i64, 0);
    sheet
}
