//! From 8 waypoints at 2 Hz (ego rear-axle frame) to 41 reference states at 10 Hz (metrics
//! reference §1.3; upstream navsim/evaluate/pdm_score.py `transform_trajectory`,
//! `get_trajectory_as_array`, nuPlan `InterpolatedTrajectory`), with its µs timestamp arithmetic.

use super::state::{principal_value, unwrap, EgoState};

pub const WAYPOINT_DT: f64 = 0.5;
pub const SAMPLE_DT: f64 = 0.1;
pub const NUM_SAMPLES: usize = 41;

/// Composes an ego-frame pose with the rear-axle pose (x0, y0, h0) as SE(2) matrices.
pub fn to_global(origin: (f64, f64, f64), p: [f64; 3]) -> [f64; 3] {
    let (x0, y0, h0) = origin;
    let (s0, c0) = h0.sin_cos();
    let (sr, cr) = p[2].sin_cos();
    let cos_h = c0 * cr - s0 * sr;
    let sin_h = s0 * cr + c0 * sr;
    [c0 * p[0] - s0 * p[1] + x0, s0 * p[0] + c0 * p[1] + y0, sin_h.atan2(cos_h)]
}

/// Float-seconds round trip of upstream: trunc((offset_s + t0_us·1e-6)·1e6).
fn time_us(t0_us: i64, offset_s: f64) -> i64 {
    ((offset_s + t0_us as f64 * 1e-6) * 1e6).trunc() as i64
}

/// The interpolation knots' times: the initial state at t0, then t0 + 0.5 k.
pub fn knot_times(t0_us: i64, n: usize) -> Vec<i64> {
    std::iter::once(t0_us).chain((1..=n).map(|k| time_us(t0_us, WAYPOINT_DT * k as f64))).collect()
}

/// The 41 sample times t0 + 0.1 i, clipped to the knots' range.
pub fn sample_times(t0_us: i64, last_knot: i64) -> Vec<i64> {
    (0..NUM_SAMPLES).map(|i| time_us(t0_us, SAMPLE_DT * i as f64).clamp(t0_us, last_knot)).collect()
}

/// scipy `interp1d` (linear): interval from `searchsorted` (left), clipped to [1, n-1].
fn interp(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    let n = xs.len();
    let idx = xs.partition_point(|&v| v < x).clamp(1, n - 1);
    let (lo, hi) = (idx - 1, idx);
    let slope = (ys[hi] - ys[lo]) / (xs[hi] - xs[lo]);
    slope * (x - xs[lo]) + ys[lo]
}

/// The reference: `initial` followed by the waypoints composed with its pose, sampled at the
/// 41 times. Velocity, acceleration and steering fall linearly from `initial` to zero at the
/// first waypoint (the waypoint states carry zeros); only x, y, heading reach the tracker.
pub fn reference_states(initial: &EgoState, t0_us: i64, waypoints_ego: &[[f64; 3]]) -> Vec<EgoState> {
    let origin = (initial.x, initial.y, initial.heading);
    let global: Vec<[f64; 3]> = waypoints_ego.iter().map(|w| to_global(origin, *w)).collect();
    let knots = knot_times(t0_us, global.len());
    let xs: Vec<f64> = knots.iter().map(|&t| t as f64).collect();
    let samples = sample_times(t0_us, *knots.last().expect("at least the initial knot"));
    let col = |f: &dyn Fn(usize) -> f64| -> Vec<f64> { (0..knots.len()).map(f).collect() };
    let px = col(&|k| if k == 0 { initial.x } else { global[k - 1][0] });
    let py = col(&|k| if k == 0 { initial.y } else { global[k - 1][1] });
    let ph = unwrap(&col(&|k| if k == 0 { initial.heading } else { global[k - 1][2] }));
    let fade = |v: f64| col(&|k| if k == 0 { v } else { 0.0 });
    let (vx, vy, ax, ay, st) = (
        fade(initial.velocity_x),
        fade(initial.velocity_y),
        fade(initial.acceleration_x),
        fade(initial.acceleration_y),
        fade(initial.steering_angle),
    );
    samples
        .iter()
        .map(|&t| {
            let t = t as f64;
            EgoState {
                x: interp(&xs, &px, t),
                y: interp(&xs, &py, t),
                heading: principal_value(interp(&xs, &ph, t)),
                velocity_x: interp(&xs, &vx, t),
                velocity_y: interp(&xs, &vy, t),
                acceleration_x: interp(&xs, &ax, t),
                acceleration_y: interp(&xs, &ay, t),
                steering_angle: interp(&xs, &st, t),
                ..Default::default()
            }
        })
        .collect()
}
