//! Ego states as the PDM code stores them (nuPlan `StateIndex`), the Pacifica footprint, and
//! angle helpers with nuPlan's conventions (metrics reference §1.3–1.5).

use std::f64::consts::PI;

/// One row of a simulated or reference trajectory: rear-axle pose (global), body-frame
/// rear-axle velocity and acceleration, front-tyre steering, yaw rate and its derivative.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct EgoState {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub velocity_x: f64,
    pub velocity_y: f64,
    pub acceleration_x: f64,
    pub acceleration_y: f64,
    pub steering_angle: f64,
    pub steering_rate: f64,
    pub angular_velocity: f64,
    pub angular_acceleration: f64,
}

impl EgoState {
    /// The 11 columns in `StateIndex` order.
    pub fn to_row(&self) -> [f64; 11] {
        [
            self.x,
            self.y,
            self.heading,
            self.velocity_x,
            self.velocity_y,
            self.acceleration_x,
            self.acceleration_y,
            self.steering_angle,
            self.steering_rate,
            self.angular_velocity,
            self.angular_acceleration,
        ]
    }
    pub fn from_row(r: &[f64; 11]) -> Self {
        EgoState {
            x: r[0],
            y: r[1],
            heading: r[2],
            velocity_x: r[3],
            velocity_y: r[4],
            acceleration_x: r[5],
            acceleration_y: r[6],
            steering_angle: r[7],
            steering_rate: r[8],
            angular_velocity: r[9],
            angular_acceleration: r[10],
        }
    }
    pub fn speed(&self) -> f64 {
        self.velocity_x.hypot(self.velocity_y)
    }
}

/// nuPlan `get_pacifica_parameters()`.
pub mod pacifica {
    pub const WIDTH: f64 = 2.297;
    pub const FRONT_LENGTH: f64 = 4.049;
    pub const REAR_LENGTH: f64 = 1.127;
    pub const LENGTH: f64 = 5.176;
    pub const WHEEL_BASE: f64 = 3.089;
    /// Box centre ahead of the rear axle: LENGTH/2 - REAR_LENGTH.
    pub const REAR_AXLE_TO_CENTER: f64 = LENGTH / 2.0 - REAR_LENGTH;
}

/// nuPlan `principal_value`: the angle in [-π, π).
pub fn principal_value(a: f64) -> f64 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// `atan2(sin a, cos a)`: the angle in (-π, π].
pub fn wrap_atan2(a: f64) -> f64 {
    a.sin().atan2(a.cos())
}

/// numpy `unwrap` (period 2π, discont π).
pub fn unwrap(angles: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(angles.len());
    let mut correction = 0.0;
    for (i, &a) in angles.iter().enumerate() {
        if i > 0 {
            let d = a - angles[i - 1];
            let mut dd = (d + PI).rem_euclid(2.0 * PI) - PI;
            if dd == -PI && d > 0.0 {
                dd = PI;
            }
            if d.abs() >= PI {
                correction += dd - d;
            }
        }
        out.push(a + correction);
    }
    out
}

/// Footprint points of the ego box at a rear-axle pose, in the order FL, RL, RR, FR, centre.
pub fn footprint(x: f64, y: f64, heading: f64) -> [[f64; 2]; 5] {
    let (s, c) = heading.sin_cos();
    let cx = x + pacifica::REAR_AXLE_TO_CENTER * c;
    let cy = y + pacifica::REAR_AXLE_TO_CENTER * s;
    let (hl, hw) = (pacifica::LENGTH / 2.0, pacifica::WIDTH / 2.0);
    let p = |l: f64, w: f64| [cx + l * c - w * s, cy + l * s + w * c];
    [p(hl, hw), p(-hl, hw), p(-hl, -hw), p(hl, -hw), [cx, cy]]
}
