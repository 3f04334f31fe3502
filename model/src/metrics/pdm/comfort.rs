//! Comfort (metrics reference §1.11; upstream pdm_comfort_metrics.py `ego_is_comfortable`):
//! six filtered signals of the 41 simulated states, rounded to 8 decimals, each strictly
//! inside its bounds at every sample. Includes upstream's quirks: window 5 for the yaw checks
//! and an even window 8 pre-smoothing inside the jerk checks.

use super::state::{unwrap, EgoState};
use crate::metrics::savgol::{round_decimals, savgol};

pub const DT: f64 = 0.1;
const DECIMALS: i32 = 8;

/// The checks in upstream's evaluation order, with their bounds.
pub const CHECKS: [(&str, f64, f64); 6] = [
    ("lon_acceleration", -4.05, 2.40),
    ("lat_acceleration", -4.89, 4.89),
    ("jerk_magnitude", -8.37, 8.37),
    ("lon_jerk", -4.13, 4.13),
    ("yaw_acceleration", -1.93, 1.93),
    ("yaw_rate", -0.95, 0.95),
];

/// Every intermediate signal, as the fixture names them.
#[derive(Debug, Clone, Default)]
pub struct Signals {
    pub lon_acceleration_filtered: Vec<f64>,
    pub lat_acceleration_filtered: Vec<f64>,
    pub acceleration_magnitude_raw: Vec<f64>,
    pub acceleration_magnitude_presmoothed_w8: Vec<f64>,
    pub jerk_magnitude: Vec<f64>,
    pub lon_acceleration_presmoothed_w8: Vec<f64>,
    pub lon_jerk: Vec<f64>,
    pub heading_unwrapped: Vec<f64>,
    pub yaw_rate: Vec<f64>,
    pub yaw_acceleration: Vec<f64>,
}

fn rounded(v: Vec<f64>) -> Vec<f64> {
    v.into_iter().map(|x| round_decimals(x, DECIMALS)).collect()
}

pub fn signals(states: &[EgoState]) -> Signals {
    let n = states.len();
    let ax: Vec<f64> = states.iter().map(|s| s.acceleration_x).collect();
    let ay: Vec<f64> = states.iter().map(|s| s.acceleration_y).collect();
    let mag: Vec<f64> = ax.iter().zip(&ay).map(|(a, b)| a.hypot(*b)).collect();
    let mag_w8 = rounded(savgol(&mag, 8, 2, 0, DT));
    let ax_w8 = rounded(savgol(&ax, 8, 2, 0, DT));
    let heading = unwrap(&states.iter().map(|s| s.heading).collect::<Vec<_>>());
    Signals {
        lon_acceleration_filtered: rounded(savgol(&ax, n, 2, 0, DT)),
        lat_acceleration_filtered: rounded(savgol(&ay, n, 2, 0, DT)),
        jerk_magnitude: rounded(savgol(&mag_w8, n, 2, 1, DT)),
        lon_jerk: rounded(savgol(&ax_w8, n, 2, 1, DT)),
        yaw_rate: rounded(savgol(&heading, 5, 2, 1, DT)),
        yaw_acceleration: rounded(savgol(&heading, 5, 3, 2, DT)),
        acceleration_magnitude_raw: mag,
        acceleration_magnitude_presmoothed_w8: mag_w8,
        lon_acceleration_presmoothed_w8: ax_w8,
        heading_unwrapped: heading,
    }
}

/// (check name, passes) in upstream order, and the comfort value (1 if all pass).
pub fn comfort(states: &[EgoState]) -> (Vec<(&'static str, bool)>, f64) {
    let s = signals(states);
    let signal = |name: &str| -> &Vec<f64> {
        match name {
            "lon_acceleration" => &s.lon_acceleration_filtered,
            "lat_acceleration" => &s.lat_acceleration_filtered,
            "jerk_magnitude" => &s.jerk_magnitude,
            "lon_jerk" => &s.lon_jerk,
            "yaw_acceleration" => &s.yaw_acceleration,
            _ => &s.yaw_rate,
        }
    };
    let results: Vec<(&str, bool)> =
        CHECKS.iter().map(|(name, lo, hi)| (*name, signal(name).iter().all(|v| *lo < *v && *v < *hi))).collect();
    let all = results.iter().all(|(_, ok)| *ok);
    (results, if all { 1.0 } else { 0.0 })
}
