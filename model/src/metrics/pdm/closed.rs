//! The PDM-Closed reference planner (metrics reference §1.13; upstream pdm_planner
//! `PDMClosedPlanner`): 3 lateral paths (centreline, ±1 m) × 5 IDM target speeds, each
//! simulated by the tracker and scored; the best proposal is the EP reference.
//!
//! This is uniworld's re-implementation from the reference text; no fixture pins it down.
//! Simplifications, all moot on the synthetic world: no red lights, no route correction or lane
//! search (the scene's route centreline is the path), and the observation forecast is sampled
//! every 0.1 s instead of 0.2 s.

use super::interpolate::NUM_SAMPLES;
use super::scorer::{aggregate, ObservedObject, ScoringScene, SubScores};
use super::state::{footprint, pacifica, EgoState};
use super::tracker;
use crate::world::geometry::{Path, Pose2};
use geo::{Distance, Euclidean, Intersects, LineString, Polygon};

const LATERAL_OFFSETS: [f64; 3] = [-1.0, 0.0, 1.0];
const SPEED_FRACTIONS: [f64; 5] = [0.2, 0.4, 0.6, 0.8, 1.0];
const MIN_GAP: f64 = 1.0;
const HEADWAY: f64 = 1.5;
const ACCEL_MAX: f64 = 1.5;
const DECEL_MAX: f64 = 3.0;
const EXPONENT: i32 = 10;
const DT: f64 = 0.1;
const LOOKAHEAD_S: f64 = 5.0;

/// Constant-velocity forecast of the agents seen at t0, skipping those overlapping the ego.
fn forecast(objects: &[ObservedObject], initial: &EgoState, frames: usize) -> Vec<Vec<ObservedObject>> {
    let ego = ring(initial);
    let keep: Vec<&ObservedObject> = objects.iter().filter(|o| !o.polygon().intersects(&ego)).collect();
    (0..frames)
        .map(|i| {
            let t = i as f64 * DT;
            keep.iter()
                .map(|o| {
                    // Agents whose velocity points backwards relative to their heading are flipped.
                    let backwards = o.vx * o.heading.cos() + o.vy * o.heading.sin() < 0.0;
                    let heading = if backwards { o.heading + std::f64::consts::PI } else { o.heading };
                    ObservedObject { x: o.x + o.vx * t, y: o.y + o.vy * t, heading, ..(*o).clone() }
                })
                .collect()
        })
        .collect()
}

fn ring(s: &EgoState) -> Polygon<f64> {
    let f = footprint(s.x, s.y, s.heading);
    Polygon::new(
        LineString::from(vec![(f[0][0], f[0][1]), (f[1][0], f[1][1]), (f[2][0], f[2][1]), (f[3][0], f[3][1]), (f[0][0], f[0][1])]),
        vec![],
    )
}

/// (lead progress, lead speed along the ego heading, lead rear length) on `path` ahead of `s`.
fn leading(path: &Path, s: f64, pose: &Pose2, objects: &[ObservedObject], max_speed: f64) -> (f64, f64, f64) {
    let end = (s + max_speed * LOOKAHEAD_S).min(path.length());
    let corridor: Vec<Pose2> = std::iter::successors(Some(s), |v| Some(v + 1.0))
        .take_while(|v| *v < end)
        .chain(std::iter::once(end))
        .map(|v| path.sample(v))
        .collect();
    let hw = pacifica::WIDTH / 2.0;
    // The corridor as a polygon: both sides of the substring, square caps.
    let left = corridor.iter().map(|p| (p.x - hw * p.heading.sin(), p.y + hw * p.heading.cos()));
    let right: Vec<(f64, f64)> = corridor.iter().rev().map(|p| (p.x + hw * p.heading.sin(), p.y - hw * p.heading.cos())).collect();
    let mut ring_pts: Vec<(f64, f64)> = left.chain(right).collect();
    ring_pts.push(ring_pts[0]);
    let corridor_poly = Polygon::new(LineString::from(ring_pts), vec![]);
    let ego = ring(&EgoState { x: pose.x, y: pose.y, heading: pose.heading, ..Default::default() });
    let mut best: Option<(f64, f64)> = None;
    for o in objects {
        let poly = o.polygon();
        if !poly.intersects(&corridor_poly) || path.project(o.x, o.y).s <= s {
            continue;
        }
        let d = Euclidean.distance(&poly, &ego);
        let v = o.vx * pose.heading.cos() + o.vy * pose.heading.sin();
        if best.is_none_or(|(bd, _)| d < bd) {
            best = Some((d, if o.kind.is_agent() { v } else { 0.0 }));
        }
    }
    match best {
        Some((d, v)) => (s + d, v, 0.0),
        None => (path.length(), 0.0, pacifica::LENGTH / 2.0),
    }
}

/// IDM rollout along `path` for 40 steps: 41 reference states.
fn idm_rollout(path: &Path, initial: &EgoState, target: f64, observation: &[Vec<ObservedObject>], max_speed: f64) -> Vec<EgoState> {
    let mut s = path.project(initial.x, initial.y).s;
    let mut v = initial.velocity_x;
    // The zero-initialised first lead entry (upstream quirk): the first step brakes.
    let mut lead = (0.0, 0.0, 0.0);
    let mut out = vec![*initial];
    for step in 1..NUM_SAMPLES {
        let pose = path.sample(s);
        if step % 2 == 0 {
            lead = leading(path, s, &pose, &observation[step.min(observation.len() - 1)], max_speed);
        }
        let (lead_s, lead_v, l_rear) = lead;
        let s_star = MIN_GAP + v * HEADWAY + v * (v - lead_v) / (2.0 * (ACCEL_MAX * DECEL_MAX).sqrt());
        let gap = (lead_s - s - l_rear).max(MIN_GAP);
        let accel = (ACCEL_MAX * (1.0 - (v / target.max(1e-6)).powi(EXPONENT) - (s_star / gap).powi(2))).clamp(-DECEL_MAX, ACCEL_MAX);
        s += v * DT;
        v = (v + accel * DT).max(0.0);
        let p = path.sample(s);
        out.push(EgoState { x: p.x, y: p.y, heading: p.heading, velocity_x: v, acceleration_x: accel, ..Default::default() });
    }
    out
}

/// The PDM-Closed reference: the best of the 15 proposals, as 41 reference states.
pub fn reference(scene: &ScoringScene, initial: &EgoState, speed_limit: f64) -> Vec<EgoState> {
    let observation = forecast(scene.observation.first().map(|f| f.as_slice()).unwrap_or(&[]), initial, scene.observation.len());
    let planner_scene = ScoringScene { observation: observation.clone(), ..scene.clone() };
    let max_speed = speed_limit * SPEED_FRACTIONS[SPEED_FRACTIONS.len() - 1];
    let mut proposals = Vec::new();
    for off in LATERAL_OFFSETS {
        let path = scene.centerline.offset(off);
        for frac in SPEED_FRACTIONS {
            proposals.push(idm_rollout(&path, initial, frac * speed_limit, &observation, max_speed));
        }
    }
    let scored: Vec<SubScores> = proposals.iter().map(|p| planner_scene.evaluate(&tracker::simulate(initial, p).0).scores).collect();
    let results = aggregate(&scored);
    let best = results.iter().enumerate().fold(0, |b, (i, r)| if r.score > results[b].score { i } else { b });
    proposals.swap_remove(best)
}
