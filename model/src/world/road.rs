//! Procedural road network: a main road of straight and curved pieces, an optional four-way
//! intersection, lanes, markings, drivable-area polygons and the ego's route.

use super::geometry::{point_in_polygon, Path, PathBuilder, Pose2};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::FRAC_PI_2;

pub const LANE_WIDTH: f64 = 3.5;
pub const SHOULDER: f64 = 2.5;
pub const SIDEWALK: f64 = 3.0;
/// Curb radius of the intersection corners.
pub const CURB_RADIUS: f64 = 8.0;

/// What the route does at the intersection (or on an open road: `Straight`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Maneuver {
    Left,
    Straight,
    Right,
}

/// A two-way road: its centerline divides the directions; forward lanes lie to its right.
#[derive(Debug, Clone)]
pub struct RoadStrip {
    pub centerline: Path,
    pub lanes_forward: usize,
    pub lanes_backward: usize,
}

impl RoadStrip {
    /// Lateral extent (right, left) of the paved strip including shoulders.
    pub fn half_widths(&self) -> (f64, f64) {
        (self.lanes_forward as f64 * LANE_WIDTH + SHOULDER, self.lanes_backward as f64 * LANE_WIDTH + SHOULDER)
    }

    /// Centerline of forward lane `k` (0 = next to the divider).
    pub fn forward_lane(&self, k: usize) -> Path {
        self.centerline.offset(-(k as f64 + 0.5) * LANE_WIDTH)
    }

    /// Centerline of backward lane `k`, in its own driving direction.
    pub fn backward_lane(&self, k: usize) -> Path {
        self.centerline.offset((k as f64 + 0.5) * LANE_WIDTH).reversed()
    }
}

/// NAVSIM/nuPlan map layer of a polygon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolygonKind {
    Roadblock,
    Lane,
    LaneConnector,
    Intersection,
    /// nuPlan's CARPARK_AREA (scene format v2): drivable, not a lane.
    CarparkArea,
}

impl PolygonKind {
    /// Counts for drivable-area compliance (ROADBLOCK, INTERSECTION, CARPARK_AREA).
    pub fn is_drivable_area(self) -> bool {
        matches!(self, PolygonKind::Roadblock | PolygonKind::Intersection | PolygonKind::CarparkArea)
    }
    pub fn is_lane(self) -> bool {
        matches!(self, PolygonKind::Lane | PolygonKind::LaneConnector)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct MapPolygon {
    pub id: String,
    pub kind: PolygonKind,
    /// Closed ring without the repeated first point, metres.
    pub points: Vec<[f64; 2]>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LineKind {
    /// Divider between the two directions.
    Center,
    /// Between lanes of one direction.
    Dashed,
    /// Outer edge of the lanes.
    Edge,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LaneLine {
    pub kind: LineKind,
    pub points: Vec<[f64; 2]>,
}

/// The whole static map of a scene.
#[derive(Debug, Clone)]
pub struct RoadMap {
    pub strips: Vec<RoadStrip>,
    /// Corner fillets and the junction square, drivable.
    pub junction_polygons: Vec<Vec<(f64, f64)>>,
    /// Square where the strips overlap (no markings are painted there).
    pub junction_box: Option<Vec<(f64, f64)>>,
    pub maneuver: Maneuver,
    /// Rear-axle path of the ego (lane centerline through the maneuver).
    pub route: Path,
    /// Lanes agents may drive on: (path, direction id) pairs, not including the route.
    pub traffic_lanes: Vec<TrafficLane>,
    /// Frame of the intersection centre (x along the main road), if any.
    pub junction_frame: Option<Pose2>,
}

#[derive(Debug, Clone)]
pub struct TrafficLane {
    pub path: Path,
    pub role: LaneRole,
}

/// How a lane relates to the ego, which decides where agents may be placed on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LaneRole {
    /// The ego's own lane on the main road.
    Ego,
    SameDirection,
    /// Main road, against the ego's direction.
    Oncoming,
    /// Crossing road; agents start past the junction and drive away from it.
    LeavingJunction,
}

impl RoadMap {
    /// Random map. The main road starts at the origin heading +x.
    pub fn generate(rng: &mut impl Rng) -> RoadMap {
        let lanes_forward = rng.random_range(1..=3usize);
        let lanes_backward = rng.random_range(1..=3usize);
        let has_junction = rng.random_bool(0.65);
        let curve_angle = if rng.random_bool(0.7) { rng.random_range(-0.6..0.6f64) } else { 0.0 };
        let curve_radius = rng.random_range(70.0..220.0);
        let before = rng.random_range(50.0..90.0);
        let mid = rng.random_range(35.0..70.0);
        let after = 170.0;
        let main_center = PathBuilder::new(Pose2::new(0.0, 0.0, 0.0), 1.0)
            .straight(before)
            .arc(curve_radius, curve_angle)
            .straight(mid)
            .straight(after)
            .build();
        let junction_s = before + curve_radius * curve_angle.abs() + mid;
        let main = RoadStrip { centerline: main_center, lanes_forward, lanes_backward };

        let maneuver = if has_junction {
            match rng.random_range(0..3) {
                0 => Maneuver::Left,
                1 => Maneuver::Straight,
                _ => Maneuver::Right,
            }
        } else {
            Maneuver::Straight
        };
        let ego_lane = match maneuver {
            Maneuver::Left => 0,
            Maneuver::Right => lanes_forward - 1,
            Maneuver::Straight => rng.random_range(0..lanes_forward),
        };

        let mut strips = vec![main.clone()];
        let mut junction_polygons = Vec::new();
        let mut junction_box = None;
        let mut junction_frame = None;
        let ego_lane_path = main.forward_lane(ego_lane);
        let mut route = ego_lane_path.clone();
        let mut traffic_lanes: Vec<TrafficLane> = Vec::new();
        for k in 0..lanes_forward {
            traffic_lanes.push(TrafficLane {
                path: main.forward_lane(k),
                role: if k == ego_lane { LaneRole::Ego } else { LaneRole::SameDirection },
            });
        }
        for k in 0..lanes_backward {
            traffic_lanes.push(TrafficLane { path: main.backward_lane(k), role: LaneRole::Oncoming });
        }

        if has_junction {
            let frame = main.centerline.sample(junction_s);
            let cross_fwd = rng.random_range(1..=2usize);
            let cross_bwd = rng.random_range(1..=2usize);
            let half_len = 90.0;
            // Crossing road heads to the left of the main road (+y in the junction frame).
            let cross_center =
                PathBuilder::new(Pose2::new(0.0, -half_len, FRAC_PI_2), 1.0).straight(2.0 * half_len).build().transformed(&frame);
            let cross = RoadStrip { centerline: cross_center, lanes_forward: cross_fwd, lanes_backward: cross_bwd };
            let (ey_r, ey_l) = main.half_widths();
            // Crossing road: its right side (forward lanes) is +x in the junction frame.
            let (ex_r, ex_l) = cross.half_widths();
            let square = [(-ex_l, -ey_r), (ex_r, -ey_r), (ex_r, ey_l), (-ex_l, ey_l)];
            junction_box = Some(square.iter().map(|&(x, y)| frame.transform_point(x, y)).collect());
            junction_polygons.push(junction_box.clone().unwrap());
            for (sx, sy, ex, ey) in [(1.0, 1.0, ex_r, ey_l), (-1.0, 1.0, ex_l, ey_l), (-1.0, -1.0, ex_l, ey_r), (1.0, -1.0, ex_r, ey_r)] {
                junction_polygons.push(fillet(sx * ex, sy * ey, sx, sy).into_iter().map(|(x, y)| frame.transform_point(x, y)).collect());
            }
            let y_e = -(ego_lane as f64 + 0.5) * LANE_WIDTH;
            let turn = match maneuver {
                Maneuver::Right => {
                    let radius = 0.5 * LANE_WIDTH + SHOULDER + CURB_RADIUS;
                    let x0 = -ex_l - CURB_RADIUS;
                    Some((Pose2::new(x0, y_e, 0.0), radius, -FRAC_PI_2))
                }
                Maneuver::Left => {
                    let x_t = 0.5 * LANE_WIDTH;
                    let radius = ex_l + 0.5 * LANE_WIDTH;
                    Some((Pose2::new(x_t - radius, y_e, 0.0), radius, FRAC_PI_2))
                }
                Maneuver::Straight => None,
            };
            if let Some((start_local, radius, angle)) = turn {
                let start = frame.compose(&start_local);
                let cut = ego_lane_path.project(start.x, start.y).s;
                let mut pts: Vec<Pose2> =
                    ego_lane_path.points.iter().zip(&ego_lane_path.s).filter(|(_, &s)| s < cut - 0.05).map(|(p, _)| *p).collect();
                let tail = PathBuilder::new(start, 1.0).arc(radius, angle).straight(half_len - 5.0).build();
                pts.extend(tail.points);
                route = Path::new(pts);
            }
            for k in 0..cross_fwd {
                traffic_lanes.push(TrafficLane { path: cross.forward_lane(k), role: LaneRole::LeavingJunction });
            }
            for k in 0..cross_bwd {
                traffic_lanes.push(TrafficLane { path: cross.backward_lane(k), role: LaneRole::LeavingJunction });
            }
            strips.push(cross);
            junction_frame = Some(frame);
        }

        RoadMap { strips, junction_polygons, junction_box, maneuver, route, traffic_lanes, junction_frame }
    }

    /// Whether a world point lies on the paved drivable surface (strips, junction, fillets).
    pub fn is_drivable(&self, x: f64, y: f64) -> bool {
        self.strips.iter().any(|s| {
            let p = s.centerline.project(x, y);
            let (r, l) = s.half_widths();
            p.s > 0.0 && p.s < s.centerline.length() && p.lateral > -r && p.lateral < l
        }) || self.junction_polygons.iter().any(|poly| point_in_polygon(x, y, poly))
    }

    /// Map polygons in NAVSIM layers: a ROADBLOCK per strip, a LANE per lane, the junction as
    /// INTERSECTION, the route through the junction as a LANE_CONNECTOR.
    pub fn polygons(&self) -> (Vec<MapPolygon>, Vec<String>) {
        let mut out = Vec::new();
        let mut route_ids = Vec::new();
        for (si, strip) in self.strips.iter().enumerate() {
            let (r, l) = strip.half_widths();
            out.push(MapPolygon { id: format!("roadblock_{si}"), kind: PolygonKind::Roadblock, points: band(&strip.centerline, -r, l) });
            for k in 0..strip.lanes_forward {
                let id = format!("lane_{si}_f{k}");
                let lo = -((k + 1) as f64) * LANE_WIDTH;
                out.push(MapPolygon { id: id.clone(), kind: PolygonKind::Lane, points: band(&strip.centerline, lo, lo + LANE_WIDTH) });
                if si == 0 {
                    route_ids.push(id);
                }
            }
            for k in 0..strip.lanes_backward {
                let lo = k as f64 * LANE_WIDTH;
                out.push(MapPolygon {
                    id: format!("lane_{si}_b{k}"),
                    kind: PolygonKind::Lane,
                    points: band(&strip.centerline, lo, lo + LANE_WIDTH),
                });
            }
        }
        for (ji, poly) in self.junction_polygons.iter().enumerate() {
            out.push(MapPolygon {
                id: format!("intersection_{ji}"),
                kind: PolygonKind::Intersection,
                points: poly.iter().map(|&(x, y)| [x, y]).collect(),
            });
        }
        if self.maneuver != Maneuver::Straight {
            // The turning part of the route, as a lane connector one lane wide.
            if let Some(frame) = &self.junction_frame {
                let near: Vec<Pose2> = self
                    .route
                    .points
                    .iter()
                    .filter(|p| {
                        let q = frame.relative(p);
                        q.x.abs() < 40.0 && q.y.abs() < 40.0
                    })
                    .copied()
                    .collect();
                if near.len() > 2 {
                    let id = "lane_connector_route".to_string();
                    out.push(MapPolygon {
                        id: id.clone(),
                        kind: PolygonKind::LaneConnector,
                        points: band(&Path::new(near), -LANE_WIDTH / 2.0, LANE_WIDTH / 2.0),
                    });
                    route_ids.push(id);
                }
            }
            // Lanes of the crossing road in the route's exit direction are on the route too.
            let exit = if self.maneuver == Maneuver::Left { "f" } else { "b" };
            for p in &out {
                if p.kind == PolygonKind::Lane && p.id.starts_with(&format!("lane_1_{exit}")) {
                    route_ids.push(p.id.clone());
                }
            }
        }
        (out, route_ids)
    }

    /// Painted lines, as polylines (markings inside the junction square are left out).
    pub fn lane_lines(&self) -> Vec<LaneLine> {
        let mut out = Vec::new();
        for strip in &self.strips {
            let mut push = |kind, offset: f64| {
                let path = strip.centerline.offset(offset);
                let mut run: Vec<[f64; 2]> = Vec::new();
                for p in &path.points {
                    let inside = self.junction_box.as_ref().is_some_and(|b| point_in_polygon(p.x, p.y, b));
                    if inside {
                        if run.len() > 1 {
                            out.push(LaneLine { kind, points: std::mem::take(&mut run) });
                        }
                        run.clear();
                    } else {
                        run.push([p.x, p.y]);
                    }
                }
                if run.len() > 1 {
                    out.push(LaneLine { kind, points: run });
                }
            };
            push(LineKind::Center, 0.0);
            for k in 1..strip.lanes_forward {
                push(LineKind::Dashed, -(k as f64) * LANE_WIDTH);
            }
            for k in 1..strip.lanes_backward {
                push(LineKind::Dashed, k as f64 * LANE_WIDTH);
            }
            push(LineKind::Edge, -(strip.lanes_forward as f64) * LANE_WIDTH);
            push(LineKind::Edge, strip.lanes_backward as f64 * LANE_WIDTH);
        }
        out
    }
}

/// Polygon of the band between lateral offsets `lo` and `hi` of a path.
fn band(path: &Path, lo: f64, hi: f64) -> Vec<[f64; 2]> {
    let a = path.offset(lo);
    let b = path.offset(hi);
    a.points.iter().map(|p| [p.x, p.y]).chain(b.points.iter().rev().map(|p| [p.x, p.y])).collect()
}

/// Corner fillet at road-edge corner (cx, cy): the square of side CURB_RADIUS outside the corner,
/// minus the quarter disc of the curb. (sx, sy) point away from the junction centre.
fn fillet(cx: f64, cy: f64, sx: f64, sy: f64) -> Vec<(f64, f64)> {
    let r = CURB_RADIUS;
    let (ox, oy) = (cx + sx * r, cy + sy * r);
    let mut pts = vec![(cx, cy), (cx + sx * r, cy)];
    let n = 12;
    for i in 0..=n {
        // From (cx + sx r, cy) to (cx, cy + sy r) along the circle around (ox, oy).
        let a = FRAC_PI_2 * i as f64 / n as f64;
        pts.push((ox - sx * r * a.sin(), oy - sy * r * a.cos()));
    }
    pts.push((cx, cy + sy * r));
    pts
}
