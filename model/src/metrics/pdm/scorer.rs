//! `PDMScorer` (metrics reference §1.5–1.12; upstream pdm_planner/scoring/pdm_scorer.py):
//! ego-area flags, no at-fault collisions, drivable-area compliance, time to collision,
//! ego progress, comfort and driving-direction compliance of simulated proposals, and the
//! per-scene aggregate NC·DAC·(5·EP + 5·TTC + 2·C)/12.

use super::comfort;
use super::state::{footprint, EgoState};
use crate::world::geometry::Path;
use geo::{Centroid, Contains, Coord, Intersects, Line, LineString, Point, Polygon};
use serde::{Deserialize, Serialize};

/// nuPlan `SemanticMapLayer` names the scorer distinguishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum MapLayer {
    Roadblock,
    Lane,
    LaneConnector,
    Intersection,
    DrivableArea,
    CarparkArea,
}

impl MapLayer {
    fn is_lane(self) -> bool {
        matches!(self, MapLayer::Lane | MapLayer::LaneConnector)
    }
    fn is_drivable(self) -> bool {
        matches!(self, MapLayer::Roadblock | MapLayer::Intersection | MapLayer::DrivableArea | MapLayer::CarparkArea)
    }
}

#[derive(Debug, Clone)]
pub struct MapPolygon {
    pub token: String,
    pub layer: MapLayer,
    pub polygon: Polygon<f64>,
}

/// nuPlan `TrackedObjectType` names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum ObjectType {
    Vehicle,
    Pedestrian,
    Bicycle,
    Ego,
    TrafficCone,
    Barrier,
    CzoneSign,
    GenericObject,
}

impl ObjectType {
    /// Dynamic agents (nuPlan `Agent`); the rest are static objects.
    pub fn is_agent(self) -> bool {
        matches!(self, ObjectType::Vehicle | ObjectType::Pedestrian | ObjectType::Bicycle | ObjectType::Ego)
    }
}

/// One box of the observation (global frame, box centre).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObservedObject {
    pub token: String,
    #[serde(rename = "type")]
    pub kind: ObjectType,
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub length: f64,
    pub width: f64,
    #[serde(default)]
    pub height: f64,
    pub vx: f64,
    pub vy: f64,
}

impl ObservedObject {
    pub fn polygon(&self) -> Polygon<f64> {
        let (s, c) = self.heading.sin_cos();
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        let p = |l: f64, w: f64| Coord { x: self.x + l * c - w * s, y: self.y + l * s + w * c };
        Polygon::new(LineString::new(vec![p(hl, hw), p(-hl, hw), p(-hl, -hw), p(hl, -hw), p(hl, hw)]), vec![])
    }
}

/// What the scorer needs of a scene (the NAVSIM metric cache, minus the reference trajectory).
#[derive(Debug, Clone)]
pub struct ScoringScene {
    pub map: Vec<MapPolygon>,
    pub route_lane_ids: Vec<String>,
    /// Route centreline, for progress (shapely `LineString.project` = `Path::project`).
    pub centerline: Path,
    /// 10 Hz frames from t0, at least 50 (TTC looks 0.9 s past the 41st state).
    pub observation: Vec<Vec<ObservedObject>>,
}

pub const NUM_STATES: usize = 41;
const STOPPED_SPEED_COLLISION: f64 = 0.05;
const STOPPED_SPEED_TTC: f64 = 5e-3;
const TTC_FUTURE_STEPS: [usize; 4] = [0, 3, 6, 9];
const PROGRESS_THRESHOLD_M: f64 = 5.0;
const DDC_HORIZON: usize = 10;
const DDC_COMPLIANCE_M: f64 = 2.0;
const DDC_VIOLATION_M: f64 = 6.0;
pub const WEIGHT_PROGRESS: f64 = 5.0;
pub const WEIGHT_TTC: f64 = 5.0;
pub const WEIGHT_COMFORT: f64 = 2.0;
pub const WEIGHT_DDC: f64 = 0.0;

/// Per-proposal sub-scores before EP normalisation, with what explains them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProposalMetrics {
    pub scores: SubScores,
    pub first_at_fault_collision_step: Option<usize>,
    pub first_ttc_violation_step: Option<usize>,
    pub multiple_lanes: Vec<bool>,
    pub non_drivable: Vec<bool>,
    pub oncoming_traffic: Vec<bool>,
    pub corners_and_center: Vec<[[f64; 2]; 5]>,
}

/// A proposal's final scores (PDMResults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PdmResult {
    pub nc: f64,
    pub dac: f64,
    pub ep: f64,
    pub ttc: f64,
    pub comfort: f64,
    pub ddc: f64,
    pub score: f64,
}

fn ring(points: &[[f64; 2]; 5]) -> Polygon<f64> {
    let c = |p: [f64; 2]| Coord { x: p[0], y: p[1] };
    Polygon::new(LineString::new(vec![c(points[0]), c(points[1]), c(points[2]), c(points[3]), c(points[0])]), vec![])
}

/// nuPlan `get_agent_relative_angle`: angle between the heading and the direction to `p`.
fn relative_angle(ego: &EgoState, p: Point<f64>) -> f64 {
    let (dx, dy) = (p.x() - ego.x, p.y() - ego.y);
    let norm = dx.hypot(dy);
    (ego.heading.cos() * dx / norm + ego.heading.sin() * dy / norm).acos()
}

fn is_ahead(ego: &EgoState, p: Point<f64>) -> bool {
    relative_angle(ego, p) < 30f64.to_radians()
}

fn is_behind(ego: &EgoState, p: Point<f64>) -> bool {
    relative_angle(ego, p) > 150f64.to_radians()
}

impl ScoringScene {
    fn polygons(&self, pred: impl Fn(&MapPolygon) -> bool) -> Vec<&MapPolygon> {
        self.map.iter().filter(|p| pred(p)).collect()
    }

    /// Scores one simulated proposal (41 states) before EP normalisation.
    pub fn evaluate(&self, states: &[EgoState]) -> ProposalMetrics {
        let lanes = self.polygons(|p| p.layer.is_lane());
        let drivable = self.polygons(|p| p.layer.is_drivable());
        let route_lanes = self.polygons(|p| p.layer.is_lane() && self.route_lane_ids.contains(&p.token));
        let intersections = self.polygons(|p| p.layer == MapLayer::Intersection);
        let pts: Vec<[[f64; 2]; 5]> = states.iter().map(|s| footprint(s.x, s.y, s.heading)).collect();
        let point = |p: [f64; 2]| Point::new(p[0], p[1]);
        let mut multiple_lanes = Vec::with_capacity(states.len());
        let mut non_drivable = Vec::with_capacity(states.len());
        let mut oncoming = Vec::with_capacity(states.len());
        for f in &pts {
            let corners = &f[..4];
            let touched = lanes.iter().filter(|l| corners.iter().any(|c| l.polygon.contains(&point(*c)))).count();
            let one_holds_all = lanes.iter().any(|l| corners.iter().all(|c| l.polygon.contains(&point(*c))));
            multiple_lanes.push(touched > 1 && !one_holds_all);
            non_drivable.push(corners.iter().filter(|c| drivable.iter().any(|d| d.polygon.contains(&point(**c)))).count() < 4);
            oncoming.push(!route_lanes.iter().any(|l| l.polygon.contains(&point(f[4]))));
        }
        let ego_polys: Vec<Polygon<f64>> = pts.iter().map(ring).collect();
        let frames: Vec<Vec<(Polygon<f64>, &ObservedObject)>> =
            self.observation.iter().map(|fr| fr.iter().map(|o| (o.polygon(), o)).collect()).collect();
        // The "unique object" of a token: as first seen.
        let first_seen = |token: &str| self.observation.iter().flatten().find(|o| o.token == token);

        // NC.
        let (mut nc, mut first_fault) = (1.0f64, None);
        let mut ignore: Vec<String> = Vec::new();
        for (t, s) in states.iter().enumerate() {
            let Some(frame) = frames.get(t) else { break };
            for (poly, obj) in frame {
                if obj.token.contains("red_light") || ignore.contains(&obj.token) || !poly.intersects(&ego_polys[t]) {
                    continue;
                }
                let unique = first_seen(&obj.token).unwrap_or(obj);
                let centroid = poly.centroid().unwrap_or(Point::new(obj.x, obj.y));
                let at_fault = if s.speed() <= STOPPED_SPEED_COLLISION {
                    false // stopped ego
                } else if !unique.kind.is_agent() || unique.vx.hypot(unique.vy) <= STOPPED_SPEED_COLLISION {
                    true // stopped track
                } else if is_behind(s, centroid) {
                    false // active rear
                } else if Line::new(Coord { x: pts[t][0][0], y: pts[t][0][1] }, Coord { x: pts[t][3][0], y: pts[t][3][1] }).intersects(poly)
                {
                    true // active front
                } else {
                    multiple_lanes[t] || non_drivable[t] // active lateral
                };
                if at_fault {
                    nc = nc.min(if unique.kind.is_agent() { 0.0 } else { 0.5 });
                    first_fault.get_or_insert(t);
                } else {
                    ignore.push(obj.token.clone());
                }
            }
        }

        // TTC.
        let (mut ttc, mut first_ttc) = (1.0f64, None);
        let mut ttc_ignore: Vec<String> = Vec::new();
        for (t, s) in states.iter().enumerate() {
            let in_intersection = intersections.iter().any(|p| p.polygon.contains(&Point::new(s.x, s.y)));
            for &dt_idx in &TTC_FUTURE_STEPS {
                let Some(frame) = frames.get(t + dt_idx) else { continue };
                let delta = dt_idx as f64 * 0.1;
                let speed = s.speed();
                let (dx, dy) = (speed * s.heading.cos() * delta, speed * s.heading.sin() * delta);
                let moved = pts[t].map(|p| [p[0] + dx, p[1] + dy]);
                let poly_t = ring(&moved);
                for (poly, obj) in frame {
                    if obj.token.contains("red_light")
                        || ttc_ignore.contains(&obj.token)
                        || speed < STOPPED_SPEED_TTC
                        || !poly.intersects(&poly_t)
                    {
                        continue;
                    }
                    let centroid = poly.centroid().unwrap_or(Point::new(obj.x, obj.y));
                    let side = multiple_lanes[t] || non_drivable[t] || in_intersection;
                    if is_ahead(s, centroid) || (side && !is_behind(s, centroid)) {
                        ttc = 0.0;
                        first_ttc = Some(first_ttc.map_or(t, |f: usize| f.min(t)));
                    } else {
                        ttc_ignore.push(obj.token.clone());
                    }
                }
            }
        }

        // DDC: oncoming distance over 11-value windows.
        let d: Vec<f64> = (0..states.len())
            .map(|i| if i > 0 && oncoming[i] { (pts[i][4][0] - pts[i - 1][4][0]).hypot(pts[i][4][1] - pts[i - 1][4][1]) } else { 0.0 })
            .collect();
        let worst = (0..d.len()).map(|t| d[t.saturating_sub(DDC_HORIZON)..=t].iter().sum::<f64>()).fold(0.0, f64::max);
        let ddc = if worst < DDC_COMPLIANCE_M {
            1.0
        } else if worst < DDC_VIOLATION_M {
            0.5
        } else {
            0.0
        };

        let progress = |i: usize| self.centerline.project(pts[i][4][0], pts[i][4][1]).s;
        let raw_progress_m = (progress(states.len() - 1) - progress(0)).max(0.0);
        ProposalMetrics {
            scores: SubScores {
                nc,
                dac: if non_drivable.iter().any(|&b| b) { 0.0 } else { 1.0 },
                ddc,
                ttc,
                comfort: comfort::comfort(states).1,
                raw_progress_m,
            },
            first_at_fault_collision_step: first_fault,
            first_ttc_violation_step: first_ttc,
            multiple_lanes,
            non_drivable,
            oncoming_traffic: oncoming,
            corners_and_center: pts,
        }
    }
}

/// The sub-scores the aggregation reads.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SubScores {
    pub nc: f64,
    pub dac: f64,
    pub ddc: f64,
    pub ttc: f64,
    pub comfort: f64,
    pub raw_progress_m: f64,
}

/// `_aggregate_scores`: EP normalised over all proposals, then each proposal's score.
pub fn aggregate(proposals: &[SubScores]) -> Vec<PdmResult> {
    let weighted: Vec<f64> = proposals.iter().map(|p| p.raw_progress_m * p.nc * p.dac).collect();
    let max = weighted.iter().copied().fold(0.0, f64::max);
    proposals
        .iter()
        .zip(&weighted)
        .map(|(p, w)| {
            let multiplier = p.nc * p.dac;
            let ep = if max > PROGRESS_THRESHOLD_M {
                w / max
            } else if multiplier > 0.0 {
                1.0
            } else {
                0.0
            };
            let weighted_sum = WEIGHT_PROGRESS * ep + WEIGHT_TTC * p.ttc + WEIGHT_COMFORT * p.comfort + WEIGHT_DDC * p.ddc;
            let score = weighted_sum / (WEIGHT_PROGRESS + WEIGHT_TTC + WEIGHT_COMFORT + WEIGHT_DDC) * multiplier;
            PdmResult { nc: p.nc, dac: p.dac, ep, ttc: p.ttc, comfort: p.comfort, ddc: p.ddc, score }
        })
        .collect()
}

/// Dataset PDMS and sub-score means over the valid scenes (NaN-skipping, as upstream).
pub fn dataset_mean(results: &[Option<PdmResult>]) -> Option<PdmResult> {
    let valid: Vec<&PdmResult> = results.iter().flatten().collect();
    if valid.is_empty() {
        return None;
    }
    let n = valid.len() as f64;
    let mean = |f: fn(&PdmResult) -> f64| valid.iter().map(|r| f(r)).sum::<f64>() / n;
    Some(PdmResult {
        nc: mean(|r| r.nc),
        dac: mean(|r| r.dac),
        ep: mean(|r| r.ep),
        ttc: mean(|r| r.ttc),
        comfort: mean(|r| r.comfort),
        ddc: mean(|r| r.ddc),
        score: mean(|r| r.score),
    })
}
