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

fn state_rows(v: &Value) -> Vec<EgoState> {
    rows(v).iter().map(|r| EgoState::from_row(&r.as_slice().try_into().unwrap())).collect()
}

#[test]
fn comfort_signals_and_checks_match_navsim() {
    use uniworld_model::metrics::pdm::comfort;
    let fx = fixture("comfort.json");
    for case in fx["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let states = state_rows(&case["states"]);
        let s = comfort::signals(&states);
        let e = &case["expected"];
        let fl = &e["filtered"];
        for (key, got, tol) in [
            ("lon_acceleration_filtered", &s.lon_acceleration_filtered, 1e-12),
            ("lat_acceleration_filtered", &s.lat_acceleration_filtered, 1e-12),
            ("acceleration_magnitude_raw", &s.acceleration_magnitude_raw, 1e-12),
            ("acceleration_magnitude_presmoothed_w8", &s.acceleration_magnitude_presmoothed_w8, 1e-12),
            ("jerk_magnitude", &s.jerk_magnitude, 1e-12),
            ("lon_acceleration_presmoothed_w8", &s.lon_acceleration_presmoothed_w8, 1e-12),
            ("lon_jerk", &s.lon_jerk, 1e-12),
            ("heading_unwrapped", &s.heading_unwrapped, 1e-12),
            ("yaw_rate", &s.yaw_rate, 1e-12),
            ("yaw_acceleration", &s.yaw_acceleration, 1e-12),
        ] {
            close(name, key, got, &vecf(&fl[key]), tol);
        }
        let (checks, c) = comfort::comfort(&states);
        for (check, ok) in checks {
            assert_eq!(ok, e["metrics_within_bounds"][check].as_bool().unwrap(), "{name}: {check}");
        }
        assert_eq!(c, f(&e["comfort"]), "{name}: comfort");
    }
}

#[test]
fn aggregation_and_dataset_mean_match_navsim() {
    use uniworld_model::metrics::pdm::scorer::{aggregate, dataset_mean, PdmResult, SubScores};
    let fx = fixture("aggregate.json");
    for case in fx["scene_cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let props: Vec<SubScores> = case["proposals"].as_array().unwrap().iter().map(|p| SubScores { nc: f(&p["nc"]), dac: f(&p["dac"]), ddc: f(&p["ddc"]), ttc: f(&p["ttc"]), comfort: f(&p["comfort"]), raw_progress_m: f(&p["raw_progress_m"]) }).collect();
        let r = aggregate(&props);
        close(name, "ep", &r.iter().map(|x| x.ep).collect::<Vec<_>>(), &vecf(&case["expected"]["ep_per_proposal"]), 1e-15);
        close(name, "score", &r.iter().map(|x| x.score).collect::<Vec<_>>(), &vecf(&case["expected"]["score_per_proposal"]), 1e-15);
    }
    let ex = &fx["dataset_example"];
    let rows: Vec<Option<PdmResult>> = ex["rows"].as_array().unwrap().iter().map(|r| {
        r["valid"].as_bool().unwrap().then(|| PdmResult {
            nc: f(&r["no_at_fault_collisions"]),
            dac: f(&r["drivable_area_compliance"]),
            ep: f(&r["ego_progress"]),
            ttc: f(&r["time_to_collision_within_bound"]),
            comfort: f(&r["comfort"]),
            ddc: f(&r["driving_direction_compliance"]),
            score: f(&r["score"]),
        })
    }).collect();
    let m = dataset_mean(&rows).unwrap();
    let a = &ex["expected"]["average"];
    close("dataset", "means", &[m.nc, m.dac, m.ep, m.ttc, m.comfort, m.ddc, m.score], &["no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound", "comfort", "driving_direction_compliance", "score"].map(|k| f(&a[k])), 1e-15);
    assert_eq!(m.score, f(&ex["expected"]["dataset_pdms"]));
}

fn scoring_scene(s: &Value) -> (uniworld_model::metrics::pdm::scorer::ScoringScene, EgoState, i64, Vec<[f64; 3]>) {
    use uniworld_model::metrics::pdm::scorer::{MapPolygon, ObservedObject, ScoringScene};
    let map = s["map_polygons"].as_array().unwrap().iter().map(|p| MapPolygon {
        token: p["token"].as_str().unwrap().into(),
        layer: serde_json::from_value(p["layer"].clone()).unwrap(),
        polygon: geo::Polygon::new(geo::LineString::from(rows(&p["exterior"]).iter().map(|r| (r[0], r[1])).collect::<Vec<_>>()), vec![]),
    }).collect();
    let observation = s["observation_frames"].as_array().unwrap().iter().map(|fr| serde_json::from_value::<Vec<ObservedObject>>(fr.clone()).unwrap()).collect();
    let scene = ScoringScene {
        map,
        route_lane_ids: s["route_lane_ids"].as_array().unwrap().iter().map(|v| v.as_str().unwrap().into()).collect(),
        centerline: uniworld_model::world::geometry::Path::new(rows(&s["centerline_xyh"]).iter().map(|r| uniworld_model::world::geometry::Pose2::new(r[0], r[1], r[2])).collect()),
        observation,
    };
    let stand_in = rows(&s["pdm_closed_stand_in_waypoints_ego_frame"]).iter().map(|r| [r[0], r[1], r[2]]).collect();
    (scene, ego(&s["initial_ego_state"]), s["initial_ego_state"]["time_us"].as_i64().unwrap(), stand_in)
}

#[test]
fn full_pdm_score_matches_navsim_on_crafted_scenes() {
    use uniworld_model::metrics::pdm::score_waypoints;
    let fx = fixture("scorer.json");
    let top = scoring_scene(&fx["scene"]);
    for case in fx["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let own = case.get("scene").map(scoring_scene);
        let (scene, init, t0, stand_in) = own.as_ref().unwrap_or(&top);
        let wps: Vec<[f64; 3]> = rows(&case["model_waypoints_ego_frame"]).iter().map(|r| [r[0], r[1], r[2]]).collect();
        let s = score_waypoints(scene, init, *t0, stand_in, &wps);
        let e = &case["expected"];
        let p = &e["proposals"];
        for i in 0..2 {
            let m = &s.metrics[i];
            let tag = format!("{name} proposal {i}");
            close(&tag, "simulated_states", &s.simulated[i].iter().flat_map(|x| x.to_row()).collect::<Vec<_>>(), &rows(&p["simulated_states"][i]).concat(), 1e-9);
            close(&tag, "corners", &m.corners_and_center.iter().flatten().flatten().copied().collect::<Vec<_>>(), &p["ego_corners_and_center"][i].as_array().unwrap().iter().flat_map(|r| rows(r).concat()).collect::<Vec<_>>(), 1e-9);
            let flags = |v: &Vec<bool>| v.iter().map(|&b| b as u8 as f64).collect::<Vec<_>>();
            close(&tag, "multiple_lanes", &flags(&m.multiple_lanes), &vecf(&p["ego_area_multiple_lanes"][i]), 0.0);
            close(&tag, "non_drivable", &flags(&m.non_drivable), &vecf(&p["ego_area_non_drivable"][i]), 0.0);
            close(&tag, "oncoming", &flags(&m.oncoming_traffic), &vecf(&p["ego_area_oncoming_traffic"][i]), 0.0);
            let r = &s.results[i];
            close(&tag, "nc dac ep ttc comfort ddc", &[r.nc, r.dac, r.ep, r.ttc, r.comfort, r.ddc], &[&p["nc"][i], &p["dac"][i], &p["ep"][i], &p["ttc"][i], &p["comfort"][i], &p["ddc"][i]].map(f), 1e-9);
            close(&tag, "raw progress", &[m.scores.raw_progress_m], &[f(&p["raw_progress_m"][i])], 1e-9);
            assert_eq!(m.first_at_fault_collision_step.map(|v| v as i64), p["first_at_fault_collision_step"][i].as_i64(), "{tag}: first at-fault step");
            assert_eq!(m.first_ttc_violation_step.map(|v| v as i64), p["first_ttc_violation_step"][i].as_i64(), "{tag}: first TTC step");
        }
        let want = &e["pdm_results"];
        let r = s.model();
        close(name, "pdm_results", &[r.nc, r.dac, r.ep, r.ttc, r.comfort, r.ddc, r.score], &["no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound", "comfort", "driving_direction_compliance", "score"].map(|k| f(&want[k])), 1e-12);
    }
}

#[test]
fn synthetic_expert_scores_high_and_a_trajectory_off_the_road_scores_zero() {
    use uniworld_model::metrics::pdm::score_scene;
    let mut scores = Vec::new();
    for seed in 0..12 {
        let meta = uniworld_model::world::scene::SyntheticScene::new(seed).meta;
        let expert: Vec<[f64; 3]> = meta.waypoints.iter().map(|w| [w.x, w.y, w.heading]).collect();
        let s = score_scene(&meta, &expert);
        let m = s.model();
        assert_eq!((m.nc, m.dac), (1.0, 1.0), "seed {seed}: the expert is collision-free and on the road: {m:?}");
        scores.push(m.score);
        // Veering 3 m per step to the right on a straight route: past the shoulder.
        if meta.maneuver != uniworld_model::world::road::Maneuver::Straight {
            continue;
        }
        let off: Vec<[f64; 3]> = expert.iter().enumerate().map(|(k, w)| [w[0], w[1] - 3.0 * (k + 1) as f64, w[2]]).collect();
        let o = score_scene(&meta, &off);
        assert_eq!(o.model().dac, 0.0, "seed {seed}: off-road: {:?}", o.model());
        assert_eq!(o.model().score, 0.0);
    }
    let mean = scores.iter().sum::<f64>() / scores.len() as f64;
    assert!(mean > 0.85, "expert PDMS {mean} ({scores:?})");
}
