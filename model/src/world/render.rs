//! Ray-cast renderer for the front camera: RGB and exact metric depth per pixel.
//!
//! Depth is the camera-frame z distance (along the optical axis) to the first surface the
//! pixel-centre ray hits, as a pinhole depth map (and Rerun's DepthImage) defines it. Pixels
//! whose ray hits nothing within [`MAX_RANGE`] are `f32::INFINITY` (sky).

use super::camera::CameraModel;
use super::geometry::{point_in_polygon, Path, Pose2};
use super::road::{RoadMap, LANE_WIDTH, SIDEWALK};
use image::RgbImage;

/// Farthest ground or object distance rendered as a surface (metres along the optical axis).
pub const MAX_RANGE: f64 = 250.0;

/// An axis-aligned-in-its-frame box standing on the road.
#[derive(Debug, Clone, Copy)]
pub struct SolidBox {
    pub center: Pose2,
    pub length: f64,
    pub width: f64,
    pub height: f64,
    pub color: [u8; 3],
}

/// A rendered frame: RGB and depth in metres (row-major, `width * height`).
#[derive(Debug, Clone)]
pub struct RenderedFrame {
    pub rgb: RgbImage,
    pub depth: Vec<f32>,
}

#[derive(Clone, Copy, PartialEq)]
enum Ground {
    Asphalt,
    Shoulder,
    White,
    Yellow,
    Sidewalk,
    Grass,
}

/// Ground lookup over the map's road strips with warm-started nearest-segment search.
pub struct GroundShader<'a> {
    map: &'a RoadMap,
    /// Bounding boxes (min x, min y, max x, max y) of the junction box and fillet polygons:
    /// most ground points are far from the junction and skip the polygon tests.
    junction_bounds: Option<[f64; 4]>,
}

fn bounds<'p>(polys: impl Iterator<Item = &'p Vec<(f64, f64)>>) -> Option<[f64; 4]> {
    polys
        .flatten()
        .fold(None, |b: Option<[f64; 4]>, &(x, y)| Some(b.map_or([x, y, x, y], |b| [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)])))
}

impl<'a> GroundShader<'a> {
    pub fn new(map: &'a RoadMap) -> Self {
        let junction_bounds = bounds(map.junction_box.iter().chain(map.junction_polygons.iter().skip(1)));
        Self { map, junction_bounds }
    }

    fn classify(&self, x: f64, y: f64, hints: &mut [usize]) -> Ground {
        let mut best = Ground::Grass;
        let near_junction = self.junction_bounds.is_some_and(|b| x >= b[0] && y >= b[1] && x <= b[2] && y <= b[3]);
        if near_junction {
            let in_junction = self.map.junction_box.as_ref().is_some_and(|b| point_in_polygon(x, y, b));
            if in_junction || self.map.junction_polygons.iter().skip(1).any(|p| point_in_polygon(x, y, p)) {
                return Ground::Asphalt;
            }
        }
        for (i, strip) in self.map.strips.iter().enumerate() {
            let (s, lat) = local_projection(&strip.centerline, x, y, &mut hints[i]);
            if s <= 0.0 || s >= strip.centerline.length() {
                continue;
            }
            let (r, l) = strip.half_widths();
            let lanes_r = strip.lanes_forward as f64 * LANE_WIDTH;
            let lanes_l = strip.lanes_backward as f64 * LANE_WIDTH;
            let g = if lat > -lanes_r && lat < lanes_l {
                let mut g = Ground::Asphalt;
                if lat.abs() < 0.15 {
                    g = Ground::Yellow;
                } else if (lat + lanes_r).abs() < 0.12 || (lat - lanes_l).abs() < 0.12 {
                    g = Ground::White;
                } else if s.rem_euclid(9.0) < 3.0 {
                    let k = lat / LANE_WIDTH;
                    if (k - k.round()).abs() * LANE_WIDTH < 0.08 && k.round() != 0.0 {
                        g = Ground::White;
                    }
                }
                g
            } else if lat > -r && lat < l {
                Ground::Shoulder
            } else if lat > -r - SIDEWALK && lat < l + SIDEWALK {
                Ground::Sidewalk
            } else {
                Ground::Grass
            };
            best = rank_max(best, g);
        }
        best
    }
}

/// Road surfaces take precedence over roadside ones where strips overlap.
fn rank_max(a: Ground, b: Ground) -> Ground {
    let rank = |g: Ground| match g {
        Ground::Grass => 0,
        Ground::Sidewalk => 1,
        Ground::Shoulder => 2,
        Ground::Asphalt => 3,
        Ground::White | Ground::Yellow => 4,
    };
    if rank(b) > rank(a) {
        b
    } else {
        a
    }
}

/// Nearest point on `path` by local descent from segment `hint` (updated), for smooth paths.
fn local_projection(path: &Path, x: f64, y: f64, hint: &mut usize) -> (f64, f64) {
    let n = path.points.len() - 1;
    let dist = |i: usize| {
        let p = &path.points[i];
        (p.x - x).powi(2) + (p.y - y).powi(2)
    };
    let mut i = (*hint).min(n);
    // Coarse restart when the hint is far off.
    if dist(i) > 2500.0 {
        i = (0..=n).step_by(8).min_by(|&a, &b| dist(a).total_cmp(&dist(b))).unwrap_or(0);
    }
    loop {
        if i > 0 && dist(i - 1) < dist(i) {
            i -= 1;
        } else if i < n && dist(i + 1) < dist(i) {
            i += 1;
        } else {
            break;
        }
    }
    *hint = i;
    let lo = i.saturating_sub(1);
    let hi = (i + 1).min(n);
    let p = path.project_segments(x, y, lo..hi);
    (p.s, p.lateral)
}

fn hash2(x: i64, y: i64) -> u32 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h ^= h >> 29;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    (h >> 40) as u32
}

fn ground_color(g: Ground, x: f64, y: f64) -> [f32; 3] {
    let n = (hash2((x * 4.0).floor() as i64, (y * 4.0).floor() as i64) % 21) as f32 - 10.0;
    match g {
        Ground::Asphalt => [72.0 + n * 0.5, 72.0 + n * 0.5, 76.0 + n * 0.5],
        Ground::Shoulder => [88.0 + n * 0.5, 86.0 + n * 0.5, 84.0 + n * 0.5],
        Ground::White => [225.0, 225.0, 220.0],
        Ground::Yellow => [220.0, 185.0, 45.0],
        Ground::Sidewalk => [158.0 + n * 0.4, 154.0 + n * 0.4, 148.0 + n * 0.4],
        Ground::Grass => [70.0 + n, 118.0 + n * 1.5, 52.0 + n * 0.5],
    }
}

const HAZE: [f32; 3] = [196.0, 208.0, 224.0];

fn sky_color(v: f64, height: f64) -> [f32; 3] {
    let t = (v / height).clamp(0.0, 1.0) as f32;
    [110.0 + 90.0 * t, 160.0 + 50.0 * t, 225.0 + 5.0 * t]
}

/// Ray-box hit: distance along the ray and the hit face's normal in the box frame.
fn ray_box(origin: [f64; 3], dir: [f64; 3], b: &SolidBox) -> Option<(f64, usize, f64)> {
    let (s, c) = b.center.heading.sin_cos();
    let (ox, oy) = (origin[0] - b.center.x, origin[1] - b.center.y);
    let o = [c * ox + s * oy, -s * ox + c * oy, origin[2] - b.height / 2.0];
    let d = [c * dir[0] + s * dir[1], -s * dir[0] + c * dir[1], dir[2]];
    let half = [b.length / 2.0, b.width / 2.0, b.height / 2.0];
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    let mut axis = 0;
    let mut sign = 1.0;
    for k in 0..3 {
        if d[k].abs() < 1e-12 {
            if o[k].abs() > half[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[k];
        let (mut a, mut bb) = ((-half[k] - o[k]) * inv, (half[k] - o[k]) * inv);
        let mut sg = -1.0;
        if a > bb {
            std::mem::swap(&mut a, &mut bb);
            sg = 1.0;
        }
        if a > t0 {
            t0 = a;
            axis = k;
            sign = sg;
        }
        t1 = t1.min(bb);
        if t0 > t1 {
            return None;
        }
    }
    (t0 > 0.0).then_some((t0, axis, sign))
}

/// Renders one frame seen from the ego at `ego_pose` (rear axle, scene frame).
pub fn render_frame(map: &RoadMap, boxes: &[SolidBox], camera: &CameraModel, ego_pose: &Pose2) -> RenderedFrame {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut rgb = RgbImage::new(camera.width, camera.height);
    let mut depth = vec![f32::INFINITY; w * h];
    let cam = ego_pose.compose(&Pose2::new(camera.position[0], camera.position[1], 0.0));
    let (sh, ch) = cam.heading.sin_cos();
    let origin = [cam.x, cam.y, camera.position[2]];
    let shader = GroundShader::new(map);

    // Screen-space bounds of each box, so that each pixel tests only the boxes that cover it.
    let rects: Vec<(usize, [f64; 4])> = boxes
        .iter()
        .enumerate()
        .filter_map(|(i, b)| {
            let mut r = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
            let mut behind = false;
            let mut any_front = false;
            for c in b.center.box_corners(0.0, b.length, b.width) {
                for z in [0.0, b.height] {
                    match camera.project_world_point(ego_pose, c.0, c.1, z) {
                        Some((u, v, d)) if d < MAX_RANGE + 20.0 => {
                            any_front = true;
                            r = [r[0].min(u), r[1].min(v), r[2].max(u), r[3].max(v)];
                        }
                        Some(_) => {}
                        None => behind = true,
                    }
                }
            }
            if !any_front {
                return None;
            }
            if behind {
                r = [f64::NEG_INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::INFINITY];
            }
            (r[2] >= 0.0 && r[0] <= w as f64 && r[3] >= 0.0 && r[1] <= h as f64).then_some((i, r))
        })
        .collect();
    let light = [0.45f64, 0.3, 0.84];

    let mut hints = vec![0usize; map.strips.len()];
    for v in 0..h {
        let yd = (v as f64 + 0.5 - camera.cy) / camera.fy;
        let row_boxes: Vec<usize> =
            rects.iter().filter(|(_, r)| (v as f64 + 0.5) >= r[1] && (v as f64 - 0.5) <= r[3]).map(|(i, _)| *i).collect();
        for u in 0..w {
            let xr = (u as f64 + 0.5 - camera.cx) / camera.fx;
            // Ray in the scene frame with unit forward component: the hit parameter is z-depth.
            let dir = [ch + sh * xr, sh - ch * xr, -yd];
            let mut t_hit = if yd > 1e-9 { origin[2] / yd } else { f64::INFINITY };
            let mut color: Option<[f32; 3]> = None;
            for &bi in &row_boxes {
                let b = &boxes[bi];
                if let Some((t, axis, sign)) = ray_box(origin, dir, b) {
                    if t < t_hit && t < MAX_RANGE {
                        t_hit = t;
                        let (s, c) = b.center.heading.sin_cos();
                        let n_local = match axis {
                            0 => [sign, 0.0, 0.0],
                            1 => [0.0, sign, 0.0],
                            _ => [0.0, 0.0, sign],
                        };
                        let n = [c * n_local[0] - s * n_local[1], s * n_local[0] + c * n_local[1], n_local[2]];
                        let lambert = (n[0] * light[0] + n[1] * light[1] + n[2] * light[2]).max(0.0);
                        let shade = (0.45 + 0.55 * lambert) as f32;
                        // Darker band: windows on the upper part of vehicles.
                        let z = origin[2] + t * dir[2];
                        let glass = axis != 2 && b.height < 3.5 && z > b.height * 0.55 && z < b.height * 0.9;
                        let base = if glass { [40.0, 50.0, 60.0] } else { b.color.map(|c| c as f32) };
                        color = Some(base.map(|c| c * shade));
                    }
                }
            }
            let idx = v * w + u;
            let c = match color {
                Some(c) => Some(c),
                None if t_hit < MAX_RANGE => {
                    let (gx, gy) = (origin[0] + t_hit * dir[0], origin[1] + t_hit * dir[1]);
                    Some(ground_color(shader.classify(gx, gy, &mut hints), gx, gy))
                }
                None => {
                    t_hit = f64::INFINITY;
                    None
                }
            };
            let px = match c {
                Some(c) => {
                    depth[idx] = t_hit as f32;
                    let fog = (1.0 - (-t_hit / 180.0).exp()) as f32;
                    [0, 1, 2].map(|k| c[k] + (HAZE[k] - c[k]) * fog)
                }
                None => sky_color(v as f64, camera.cy),
            };
            rgb.put_pixel(u as u32, v as u32, image::Rgb(px.map(|c| c.clamp(0.0, 255.0) as u8)));
        }
    }
    RenderedFrame { rgb, depth }
}
