//! The PDM score pieces against the real NAVSIM v1.1 code's outputs (../shared/fixtures/pdm).

use serde_json::Value;
use std::path::PathBuf;
use uniworld_model::metrics::pdm::interpolate;
use uniworld_model::metrics::pdm::state::EgoState;
use uniworld_model::metrics::pdm::tracker;

fn fixture(name: &str) -> Value {
    let dir = std::env::var_os("UNIWORLD_PDM_FIXTURES").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures/pdm"));
    let p = dir.join(name);
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn vecf(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(f).collect()
}

fn rows(v: &Value) -> Vec<Vec<f64>> {
    v.as_array().unwrap().iter().map(vecf).collect()
}

pub fn ego(v: &Value) -> EgoState {
    let g = |k: &str| f(&v[k]);
    EgoState {
        x: g("x"),
        y: g("y"),
        heading: g("heading"),
        velocity_x: g("velocity_x"),
        velocity_y: g("velocity_y"),
        acceleration_x: g("acceleration_x"),
        acceleration_y: g("acceleration_y"),
        steering_angle: g("steering_angle"),
        steering_rate: g("steering_rate"),
        angular_velocity: g("angular_velocity"),
        angular_acceleration: g("angular_acceleration"),
    }
}

fn close(case: &str, what: &str, got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{case}: {what} length");
    let worst = got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(worst <= tol, "{case}: {what} differs by {worst:e} (tolerance {tol:e})\n got  {got:?}\n want {want:?}");
}

#[test]
fn interpolation_tracking_and_bicycle_match_navsim() {
    let sim = fixture("simulation.json");
    for case in sim["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let init = ego(&case["initial_ego_state"]);
        let t0 = case["initial_ego_state"]["time_us"].as_i64().unwrap();
        let wps: Vec<[f64; 3]> = rows(&case["waypoints_ego_frame"]).iter().map(|r| [r[0], r[1], r[2]]).collect();
        let e = &case["expected"];
        let global: Vec<f64> = wps.iter().flat_map(|w| interpolate::to_global((init.x, init.y, init.heading), *w)).collect();
        close(name, "waypoints_global", &global, &rows(&e["waypoints_global"]).concat(), 1e-12);
        let knots = interpolate::knot_times(t0, 8);
        assert_eq!(knots, e["knot_times_us"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect::<Vec<_>>(), "{name}: knot times");
        let samples = interpolate::sample_times(t0, knots[8]);
        assert_eq!(samples, e["sample_times_us"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect::<Vec<_>>(), "{name}: sample times");
        let reference = interpolate::reference_states(&init, t0, &wps);
        let got: Vec<f64> = reference.iter().flat_map(|s| s.to_row()).collect();
        close(name, "reference_states", &got, &rows(&e["reference_states"]).concat(), 1e-9);
        let (states, profiles, steps) = tracker::simulate(&init, &reference);
        let p = &e["profiles"];
        close(name, "velocity profile", &profiles.velocity, &vecf(&p["velocity"]), 1e-9);
        close(name, "acceleration profile", &profiles.acceleration, &vecf(&p["acceleration"]), 1e-9);
        close(name, "curvature profile", &profiles.curvature, &vecf(&p["curvature"]), 1e-9);
        close(name, "curvature_rate profile", &profiles.curvature_rate, &vecf(&p["curvature_rate"]), 1e-9);
        let ts = &e["tracker_steps"];
        close(name, "lateral_state", &steps.iter().flat_map(|s| s.lateral_state).collect::<Vec<_>>(), &rows(&ts["lateral_state"]).concat(), 1e-9);
        close(name, "reference_velocity", &steps.iter().map(|s| s.reference_velocity).collect::<Vec<_>>(), &vecf(&ts["reference_velocity"]), 1e-9);
        close(name, "curvature_window", &steps.iter().flat_map(|s| s.curvature_window.clone()).collect::<Vec<_>>(), &rows(&ts["curvature_window"]).concat(), 1e-9);
        let stop: Vec<bool> = ts["stopping_controller"].as_array().unwrap().iter().map(|v| v.as_bool().unwrap()).collect();
        assert_eq!(steps.iter().map(|s| s.stopping_controller).collect::<Vec<_>>(), stop, "{name}: stopping controller");
        close(name, "command_accel_x", &steps.iter().map(|s| s.command_accel).collect::<Vec<_>>(), &vecf(&ts["command_accel_x"]), 1e-9);
        close(name, "command_steering_rate", &steps.iter().map(|s| s.command_steering_rate).collect::<Vec<_>>(), &vecf(&ts["command_steering_rate"]), 1e-9);
        close(name, "simulated_states", &states.iter().flat_map(|s| s.to_row()).collect::<Vec<_>>(), &rows(&e["simulated_states"]).concat(), 1e-9);
    }
}
