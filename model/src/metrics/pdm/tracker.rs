//! Tracking simulation (metrics reference §1.4; upstream pdm_planner/simulation
//! `BatchLQRTracker`, `batch_lqr_utils`, `BatchKinematicBicycleModel`): least-squares velocity
//! and curvature profiles of the reference, a one-step LQR per control step, and a kinematic
//! bicycle with first-order actuator lags.

use super::state::{pacifica::WHEEL_BASE, principal_value, wrap_atan2, EgoState};
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

pub const DT: f64 = 0.1;
const JERK_PENALTY: f64 = 1e-4;
const CURVATURE_RATE_PENALTY: f64 = 1e-2;
const INITIAL_CURVATURE_PENALTY: f64 = 1e-10;
const Q_LONGITUDINAL: f64 = 10.0;
const R_LONGITUDINAL: f64 = 1.0;
const Q_LATERAL: [f64; 3] = [1.0, 10.0, 0.0];
const R_LATERAL: f64 = 1.0;
const HORIZON: usize = 10;
const STOPPING_GAIN: f64 = 0.5;
const STOPPING_VELOCITY: f64 = 0.2;
const MAX_STEERING: f64 = std::f64::consts::PI / 3.0;
const ACCEL_TIME_CONSTANT: f64 = 0.2;
const STEERING_TIME_CONSTANT: f64 = 0.05;

/// The reference's fitted profiles.
#[derive(Debug, Clone, PartialEq)]
pub struct Profiles {
    pub velocity: Vec<f64>,
    pub acceleration: Vec<f64>,
    pub curvature: Vec<f64>,
    pub curvature_rate: Vec<f64>,
}

/// What the tracker computed at one control step (for inspection and parity).
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerStep {
    pub lateral_state: [f64; 3],
    pub reference_velocity: f64,
    pub curvature_window: Vec<f64>,
    pub stopping_controller: bool,
    pub command_accel: f64,
    pub command_steering_rate: f64,
}

/// Sweeps the SVD may take before it gives up (a well-posed 40x40 fit converges in tens; a
/// matrix with NaN or overflowed entries never does, and nalgebra's default is no cap).
const SVD_MAX_ITERATIONS: usize = 10_000;

/// x = pinv(AᵀA + P)·Aᵀy (numpy's pinv: SVD, rcond 1e-15). A system that is not finite, or
/// whose SVD does not converge within `SVD_MAX_ITERATIONS`, fits zeros (no motion) rather than
/// looping: the scene reader and the trajectory reader refuse such inputs before they get here.
fn regularised_lstsq(a: &DMatrix<f64>, y: &DVector<f64>, penalty: &DMatrix<f64>) -> DVector<f64> {
    let m = a.transpose() * a + penalty;
    let rhs = a.transpose() * y;
    if !m.iter().chain(rhs.iter()).all(|v| v.is_finite()) {
        return DVector::zeros(m.ncols());
    }
    let eps = 1e-15 * m.norm();
    // nalgebra's own pseudo_inverse: the unordered SVD at 5 ε, here with a cap.
    let pinv = nalgebra::SVD::try_new_unordered(m.clone(), true, true, f64::EPSILON * 5.0, SVD_MAX_ITERATIONS)
        .and_then(|svd| svd.pseudo_inverse(eps).ok())
        .unwrap_or_else(|| DMatrix::zeros(m.ncols(), m.nrows()));
    pinv * rhs
}

/// Velocity and curvature profiles from the reference poses (41 poses, dt 0.1).
pub fn fit_profiles(poses: &[[f64; 3]]) -> Profiles {
    let n = poses.len() - 1; // displacements
    let dxy: Vec<[f64; 2]> = (0..n).map(|i| [poses[i + 1][0] - poses[i][0], poses[i + 1][1] - poses[i][1]]).collect();
    // Velocity: Δxy_i = dt·v_i·[cos h_i, sin h_i], v_i = v0 + dt·Σ_{j<i} a_j; x = [v0, a_0..a_{n-2}].
    let mut a = DMatrix::<f64>::zeros(2 * n, n);
    let mut y = DVector::<f64>::zeros(2 * n);
    for i in 0..n {
        let (s, c) = poses[i][2].sin_cos();
        for (row, dir) in [(2 * i, c), (2 * i + 1, s)] {
            a[(row, 0)] = DT * dir;
            for j in 0..i {
                a[(row, j + 1)] = DT * DT * dir;
            }
        }
        y[2 * i] = dxy[i][0];
        y[2 * i + 1] = dxy[i][1];
    }
    // Upstream's banded difference matrix overwrites its own +1 band (reference §1.4 quirk):
    // -1 at (i, i+1) for i < n-2, and one +1 at (n-3, n-1).
    let mut r = DMatrix::<f64>::zeros(n - 2, n);
    for i in 0..n - 2 {
        r[(i, i + 1)] = -1.0;
    }
    r[(n - 3, n - 1)] = 1.0;
    let x = regularised_lstsq(&a, &y, &(r.transpose() * &r * JERK_PENALTY));
    let acceleration: Vec<f64> = x.iter().skip(1).copied().collect();
    let mut velocity = vec![x[0]];
    for a in &acceleration {
        velocity.push(velocity.last().copied().unwrap_or(0.0) + a * DT);
    }
    // Curvature: Δh_i = dt·v_i·κ_i, κ_i = κ0 + dt·Σ_{j<i} κ̇_j.
    let mut a = DMatrix::<f64>::zeros(n, n);
    let mut y = DVector::<f64>::zeros(n);
    for i in 0..n {
        a[(i, 0)] = DT * velocity[i];
        for j in 0..i {
            a[(i, j + 1)] = DT * DT * velocity[i];
        }
        y[i] = principal_value(poses[i + 1][2] - poses[i][2]);
    }
    let mut penalty = DMatrix::<f64>::from_diagonal_element(n, n, CURVATURE_RATE_PENALTY);
    penalty[(0, 0)] = INITIAL_CURVATURE_PENALTY;
    let x = regularised_lstsq(&a, &y, &penalty);
    let curvature_rate: Vec<f64> = x.iter().skip(1).copied().collect();
    let mut curvature = vec![x[0]];
    for k in &curvature_rate {
        curvature.push(curvature.last().copied().unwrap_or(0.0) + k * DT);
    }
    Profiles { velocity, acceleration, curvature, curvature_rate }
}

/// One control step of the LQR tracker against reference pose `k`.
fn control(state: &EgoState, k: usize, poses: &[[f64; 3]], p: &Profiles) -> TrackerStep {
    let last = p.velocity.len() - 1;
    let r = (k + HORIZON).min(last);
    let v_ref = p.velocity[r];
    let mut window: Vec<f64> = p.curvature[k..r].to_vec();
    window.resize(HORIZON, p.curvature[r]);
    let (hx, hy, hh) = (poses[k][0], poses[k][1], poses[k][2]);
    let lateral = [-(state.x - hx) * hh.sin() + (state.y - hy) * hh.cos(), principal_value(state.heading - hh), state.steering_angle];
    let v = state.velocity_x;
    if v_ref <= STOPPING_VELOCITY && v <= STOPPING_VELOCITY {
        return TrackerStep {
            lateral_state: lateral,
            reference_velocity: v_ref,
            curvature_window: window,
            stopping_controller: true,
            command_accel: -STOPPING_GAIN * (v - v_ref),
            command_steering_rate: 0.0,
        };
    }
    let b_lon = HORIZON as f64 * DT;
    let accel = -b_lon * Q_LONGITUDINAL * (v - v_ref) / (b_lon * b_lon * Q_LONGITUDINAL + R_LONGITUDINAL);
    let mut a_mat = Matrix3::<f64>::identity();
    let mut b_vec = Vector3::<f64>::zeros();
    let mut g = Vector3::<f64>::zeros();
    let input = Vector3::new(0.0, 0.0, DT);
    for (j, kappa) in window.iter().enumerate() {
        let vj = v + accel * DT * j as f64;
        let m = Matrix3::new(1.0, vj * DT, 0.0, 0.0, 1.0, vj * DT / WHEEL_BASE, 0.0, 0.0, 1.0);
        a_mat = m * a_mat;
        b_vec = m * b_vec + input;
        g = m * g + Vector3::new(0.0, -vj * kappa * DT, 0.0);
    }
    let mut z = a_mat * Vector3::from(lateral) + g;
    z[1] = wrap_atan2(z[1]);
    z[2] = wrap_atan2(z[2]);
    let q = Matrix3::from_diagonal(&Vector3::from(Q_LATERAL));
    let steering_rate = -(b_vec.transpose() * q * z)[0] / ((b_vec.transpose() * q * b_vec)[0] + R_LATERAL);
    TrackerStep {
        lateral_state: lateral,
        reference_velocity: v_ref,
        curvature_window: window,
        stopping_controller: false,
        command_accel: accel,
        command_steering_rate: steering_rate,
    }
}

/// Kinematic bicycle step (rear-axle reference point) with the actuator lags.
fn propagate(s: &EgoState, accel_cmd: f64, steering_rate_cmd: f64) -> EgoState {
    // The TimePoint difference 100000 µs read back as seconds: one ulp below 0.1.
    let dt = 100_000.0 * 1e-6;
    let accel = s.acceleration_x + dt / (dt + ACCEL_TIME_CONSTANT) * (accel_cmd - s.acceleration_x);
    let ideal_steering = s.steering_angle + dt * steering_rate_cmd;
    let lagged = s.steering_angle + dt / (dt + STEERING_TIME_CONSTANT) * (ideal_steering - s.steering_angle);
    let steering_rate = (lagged - s.steering_angle) / dt;
    let v = s.velocity_x;
    let velocity_x = v + accel * dt;
    let steering_angle = (s.steering_angle + steering_rate * dt).clamp(-MAX_STEERING, MAX_STEERING);
    let angular_velocity = velocity_x * steering_angle.tan() / WHEEL_BASE;
    EgoState {
        x: s.x + v * s.heading.cos() * dt,
        y: s.y + v * s.heading.sin() * dt,
        heading: principal_value(s.heading + v * s.steering_angle.tan() / WHEEL_BASE * dt),
        velocity_x,
        velocity_y: 0.0,
        acceleration_x: accel,
        acceleration_y: 0.0,
        steering_angle,
        steering_rate,
        angular_velocity,
        angular_acceleration: (angular_velocity - s.angular_velocity) / dt,
    }
}

/// Simulates tracking `reference` (41 states) from `initial`: 41 states, initial first.
pub fn simulate(initial: &EgoState, reference: &[EgoState]) -> (Vec<EgoState>, Profiles, Vec<TrackerStep>) {
    let poses: Vec<[f64; 3]> = reference.iter().map(|s| [s.x, s.y, s.heading]).collect();
    let profiles = fit_profiles(&poses);
    let mut states = vec![*initial];
    let mut steps = Vec::with_capacity(poses.len() - 1);
    for k in 0..poses.len() - 1 {
        let cur = *states.last().expect("initial state");
        let c = control(&cur, k, &poses, &profiles);
        states.push(propagate(&cur, c.command_accel, c.command_steering_rate));
        steps.push(c);
    }
    (states, profiles, steps)
}
