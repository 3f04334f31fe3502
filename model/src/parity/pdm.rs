//! The PDM score's pieces against NAVSIM v1.1's own outputs (../shared/fixtures/pdm): the
//! fixture kinds `simulation` (interpolation, LQR, bicycle), `comfort`, `aggregate` (per-scene
//! aggregation and the dataset mean) and `scorer` (the whole PDM score on crafted scenes).
//! Tolerances as the fixture README suggests.

use super::{Check, FixtureReport};
use crate::error::{Context, Result};
use crate::metrics::pdm::scorer::{aggregate, dataset_mean, MapPolygon, ObservedObject, PdmResult, ScoringScene, SubScores};
use crate::metrics::pdm::state::EgoState;
use crate::metrics::pdm::{comfort, interpolate, score_waypoints, tracker};
use crate::world::geometry::{Path as GeoPath, Pose2};
use serde_json::Value;
use std::path::Path;

pub const KINDS: [&str; 4] = ["simulation", "comfort", "aggregate", "scorer"];

/// Field access that names the file and field of what is missing.
struct Fields<'a> {
    file: &'a Path,
}

impl Fields<'_> {
    fn num(&self, v: &Value, what: &str) -> Result<f64> {
        v.as_f64().with_context(|| format!("{}: `{what}` is not a number", self.file.display()))
    }
    fn list<'v>(&self, v: &'v Value, what: &str) -> Result<&'v Vec<Value>> {
        v.as_array().with_context(|| format!("{}: `{what}` is not a list", self.file.display()))
    }
    fn nums(&self, v: &Value, what: &str) -> Result<Vec<f64>> {
        self.list(v, what)?.iter().map(|x| self.num(x, what)).collect()
    }
    fn rows(&self, v: &Value, what: &str) -> Result<Vec<Vec<f64>>> {
        self.list(v, what)?.iter().map(|r| self.nums(r, what)).collect()
    }
    fn ints(&self, v: &Value, what: &str) -> Result<Vec<i64>> {
        self.list(v, what)?
            .iter()
            .map(|x| x.as_i64().with_context(|| format!("{}: `{what}` holds a non-integer", self.file.display())))
            .collect()
    }
    fn poses(&self, v: &Value, what: &str) -> Result<Vec<[f64; 3]>> {
        self.rows(v, what)?
            .into_iter()
            .map(|r| {
                <[f64; 3]>::try_from(r.as_slice())
                    .ok()
                    .with_context(|| format!("{}: `{what}` rows are not [x, y, heading]", self.file.display()))
            })
            .collect()
    }
    fn ego(&self, v: &Value) -> Result<EgoState> {
        let g = |k: &str| self.num(&v[k], k);
        Ok(EgoState {
            x: g("x")?,
            y: g("y")?,
            heading: g("heading")?,
            velocity_x: g("velocity_x")?,
            velocity_y: g("velocity_y")?,
            acceleration_x: g("acceleration_x")?,
            acceleration_y: g("acceleration_y")?,
            steering_angle: g("steering_angle")?,
            steering_rate: g("steering_rate")?,
            angular_velocity: g("angular_velocity")?,
            angular_acceleration: g("angular_acceleration")?,
        })
    }
    fn states(&self, v: &Value, what: &str) -> Result<Vec<EgoState>> {
        self.rows(v, what)?
            .iter()
            .map(|r| {
                Ok(EgoState::from_row(
                    r.as_slice().try_into().ok().with_context(|| format!("{}: `{what}` rows are not ego states", self.file.display()))?,
                ))
            })
            .collect()
    }
}

/// The checks of one fixture file.
#[derive(Default)]
struct Checks(Vec<Check>);

impl Checks {
    fn close(&mut self, case: &str, what: &str, got: &[f64], want: &[f64], tol: f64) {
        let name = format!("{case}: {what}");
        if got.len() != want.len() {
            return self.0.push(Check {
                name,
                max_abs_err: None,
                passed: false,
                note: format!("{} values, expected {}", got.len(), want.len()),
            });
        }
        let worst = got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        let passed = worst <= tol && got.iter().all(|v| v.is_finite());
        self.0.push(Check {
            name,
            max_abs_err: Some(worst),
            passed,
            note: if passed { String::new() } else { format!("tolerance {tol:e}") },
        });
    }
    fn exact<T: PartialEq + std::fmt::Debug>(&mut self, case: &str, what: &str, got: &[T], want: &[T]) {
        let passed = got == want;
        let note = if passed { String::new() } else { format!("got {got:?}, expected {want:?}") };
        self.0.push(Check { name: format!("{case}: {what}"), max_abs_err: None, passed, note });
    }
}

/// Runs the fixture `json` of PDM kind `kind`.
pub fn run(kind: &str, json: &Path) -> Result<FixtureReport> {
    let text = crate::files::read_text(json, crate::files::MAX_RESULTS_JSON, "fixture")?;
    let fx: Value = serde_json::from_str(&text).with_context(|| format!("{}: not JSON", json.display()))?;
    let f = Fields { file: json };
    let mut c = Checks::default();
    match kind {
        "simulation" => simulation(&fx, &f, &mut c)?,
        "comfort" => comfort_fixture(&fx, &f, &mut c)?,
        "aggregate" => aggregate_fixture(&fx, &f, &mut c)?,
        "scorer" => scorer(&fx, &f, &mut c)?,
        other => crate::bail!("{}: unknown PDM fixture kind `{other}` (known: {KINDS:?})", json.display()),
    }
    Ok(FixtureReport { kind: kind.to_string(), file: json.to_path_buf(), checks: c.0 })
}

fn name_of(case: &Value) -> String {
    case["name"].as_str().unwrap_or("?").to_string()
}

fn simulation(fx: &Value, f: &Fields, c: &mut Checks) -> Result<()> {
    for case in f.list(&fx["cases"], "cases")? {
        let name = name_of(case);
        let init = f.ego(&case["initial_ego_state"])?;
        let t0 = case["initial_ego_state"]["time_us"].as_i64().with_context(|| format!("{name}: initial_ego_state.time_us"))?;
        let wps = f.poses(&case["waypoints_ego_frame"], "waypoints_ego_frame")?;
        let e = &case["expected"];
        let global: Vec<f64> = wps.iter().flat_map(|w| interpolate::to_global((init.x, init.y, init.heading), *w)).collect();
        c.close(&name, "waypoints_global", &global, &f.rows(&e["waypoints_global"], "waypoints_global")?.concat(), 1e-12);
        let knots = interpolate::knot_times(t0, 8);
        c.exact(&name, "knot times", &knots, &f.ints(&e["knot_times_us"], "knot_times_us")?);
        let samples = interpolate::sample_times(t0, knots[8]);
        c.exact(&name, "sample times", &samples, &f.ints(&e["sample_times_us"], "sample_times_us")?);
        let reference = interpolate::reference_states(&init, t0, &wps);
        let got: Vec<f64> = reference.iter().flat_map(|s| s.to_row()).collect();
        c.close(&name, "reference_states", &got, &f.rows(&e["reference_states"], "reference_states")?.concat(), 1e-9);
        let (states, profiles, steps) = tracker::simulate(&init, &reference);
        let p = &e["profiles"];
        c.close(&name, "velocity profile", &profiles.velocity, &f.nums(&p["velocity"], "profiles.velocity")?, 1e-9);
        c.close(&name, "acceleration profile", &profiles.acceleration, &f.nums(&p["acceleration"], "profiles.acceleration")?, 1e-9);
        c.close(&name, "curvature profile", &profiles.curvature, &f.nums(&p["curvature"], "profiles.curvature")?, 1e-9);
        c.close(&name, "curvature_rate profile", &profiles.curvature_rate, &f.nums(&p["curvature_rate"], "profiles.curvature_rate")?, 1e-9);
        let ts = &e["tracker_steps"];
        let lateral: Vec<f64> = steps.iter().flat_map(|s| s.lateral_state).collect();
        c.close(&name, "lateral_state", &lateral, &f.rows(&ts["lateral_state"], "lateral_state")?.concat(), 1e-9);
        let reference_v: Vec<f64> = steps.iter().map(|s| s.reference_velocity).collect();
        c.close(&name, "reference_velocity", &reference_v, &f.nums(&ts["reference_velocity"], "reference_velocity")?, 1e-9);
        let window: Vec<f64> = steps.iter().flat_map(|s| s.curvature_window.clone()).collect();
        c.close(&name, "curvature_window", &window, &f.rows(&ts["curvature_window"], "curvature_window")?.concat(), 1e-9);
        let stop: Vec<bool> =
            f.list(&ts["stopping_controller"], "stopping_controller")?.iter().map(|v| v.as_bool().unwrap_or(false)).collect();
        c.exact(&name, "stopping controller", &steps.iter().map(|s| s.stopping_controller).collect::<Vec<_>>(), &stop);
        let accel: Vec<f64> = steps.iter().map(|s| s.command_accel).collect();
        c.close(&name, "command_accel_x", &accel, &f.nums(&ts["command_accel_x"], "command_accel_x")?, 1e-9);
        let steer: Vec<f64> = steps.iter().map(|s| s.command_steering_rate).collect();
        c.close(&name, "command_steering_rate", &steer, &f.nums(&ts["command_steering_rate"], "command_steering_rate")?, 1e-9);
        let simulated: Vec<f64> = states.iter().flat_map(|s| s.to_row()).collect();
        c.close(&name, "simulated_states", &simulated, &f.rows(&e["simulated_states"], "simulated_states")?.concat(), 1e-9);
    }
    Ok(())
}

fn comfort_fixture(fx: &Value, f: &Fields, c: &mut Checks) -> Result<()> {
    for case in f.list(&fx["cases"], "cases")? {
        let name = name_of(case);
        let states = f.states(&case["states"], "states")?;
        let s = comfort::signals(&states);
        let e = &case["expected"];
        let fl = &e["filtered"];
        for (key, got) in [
            ("lon_acceleration_filtered", &s.lon_acceleration_filtered),
            ("lat_acceleration_filtered", &s.lat_acceleration_filtered),
            ("acceleration_magnitude_raw", &s.acceleration_magnitude_raw),
            ("acceleration_magnitude_presmoothed_w8", &s.acceleration_magnitude_presmoothed_w8),
            ("jerk_magnitude", &s.jerk_magnitude),
            ("lon_acceleration_presmoothed_w8", &s.lon_acceleration_presmoothed_w8),
            ("lon_jerk", &s.lon_jerk),
            ("heading_unwrapped", &s.heading_unwrapped),
            ("yaw_rate", &s.yaw_rate),
            ("yaw_acceleration", &s.yaw_acceleration),
        ] {
            c.close(&name, key, got, &f.nums(&fl[key], key)?, 1e-12);
        }
        let (checks, comfort) = comfort::comfort(&states);
        for (check, ok) in checks {
            let want = e["metrics_within_bounds"][check].as_bool().with_context(|| format!("{name}: metrics_within_bounds.{check}"))?;
            c.exact(&name, check, &[ok], &[want]);
        }
        c.close(&name, "comfort", &[comfort], &[f.num(&e["comfort"], "comfort")?], 0.0);
    }
    Ok(())
}

const RESULT_KEYS: [&str; 7] = [
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "driving_direction_compliance",
    "score",
];

fn result_row(r: &PdmResult) -> [f64; 7] {
    [r.nc, r.dac, r.ep, r.ttc, r.comfort, r.ddc, r.score]
}

fn aggregate_fixture(fx: &Value, f: &Fields, c: &mut Checks) -> Result<()> {
    for case in f.list(&fx["scene_cases"], "scene_cases")? {
        let name = name_of(case);
        let props = f
            .list(&case["proposals"], "proposals")?
            .iter()
            .map(|p| {
                Ok(SubScores {
                    nc: f.num(&p["nc"], "nc")?,
                    dac: f.num(&p["dac"], "dac")?,
                    ddc: f.num(&p["ddc"], "ddc")?,
                    ttc: f.num(&p["ttc"], "ttc")?,
                    comfort: f.num(&p["comfort"], "comfort")?,
                    raw_progress_m: f.num(&p["raw_progress_m"], "raw_progress_m")?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let r = aggregate(&props);
        c.close(
            &name,
            "ep",
            &r.iter().map(|x| x.ep).collect::<Vec<_>>(),
            &f.nums(&case["expected"]["ep_per_proposal"], "ep_per_proposal")?,
            1e-15,
        );
        c.close(
            &name,
            "score",
            &r.iter().map(|x| x.score).collect::<Vec<_>>(),
            &f.nums(&case["expected"]["score_per_proposal"], "score_per_proposal")?,
            1e-15,
        );
    }
    let ex = &fx["dataset_example"];
    let rows = f
        .list(&ex["rows"], "dataset_example.rows")?
        .iter()
        .map(|r| {
            if !r["valid"].as_bool().unwrap_or(false) {
                return Ok(None);
            }
            let v = RESULT_KEYS.iter().map(|k| f.num(&r[*k], k)).collect::<Result<Vec<_>>>()?;
            Ok(Some(PdmResult { nc: v[0], dac: v[1], ep: v[2], ttc: v[3], comfort: v[4], ddc: v[5], score: v[6] }))
        })
        .collect::<Result<Vec<_>>>()?;
    let m = dataset_mean(&rows).with_context(|| format!("{}: no valid dataset rows", f.file.display()))?;
    let a = &ex["expected"]["average"];
    let want = RESULT_KEYS.iter().map(|k| f.num(&a[*k], k)).collect::<Result<Vec<_>>>()?;
    // pandas sums pairwise; a plain sum can differ in the last bit (1e-15, as the README allows).
    c.close("dataset", "means", &result_row(&m), &want, 1e-15);
    c.close("dataset", "dataset_pdms", &[m.score], &[f.num(&ex["expected"]["dataset_pdms"], "dataset_pdms")?], 1e-15);
    Ok(())
}

type CraftedScene = (ScoringScene, EgoState, i64, Vec<[f64; 3]>);

fn scoring_scene(s: &Value, f: &Fields) -> Result<CraftedScene> {
    let map = f
        .list(&s["map_polygons"], "map_polygons")?
        .iter()
        .map(|p| {
            let exterior: Vec<(f64, f64)> = f.rows(&p["exterior"], "exterior")?.iter().map(|r| (r[0], r[1])).collect();
            Ok(MapPolygon {
                token: p["token"].as_str().unwrap_or_default().into(),
                layer: serde_json::from_value(p["layer"].clone())
                    .with_context(|| format!("{}: map polygon layer {}", f.file.display(), p["layer"]))?,
                polygon: geo::Polygon::new(geo::LineString::from(exterior), vec![]),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let observation = f
        .list(&s["observation_frames"], "observation_frames")?
        .iter()
        .map(|fr| {
            serde_json::from_value::<Vec<ObservedObject>>(fr.clone()).with_context(|| format!("{}: observation frame", f.file.display()))
        })
        .collect::<Result<Vec<_>>>()?;
    let centerline = f.poses(&s["centerline_xyh"], "centerline_xyh")?.into_iter().map(|r| Pose2::new(r[0], r[1], r[2])).collect();
    let scene = ScoringScene {
        map,
        route_lane_ids: f.list(&s["route_lane_ids"], "route_lane_ids")?.iter().map(|v| v.as_str().unwrap_or_default().into()).collect(),
        centerline: GeoPath::new(centerline),
        observation,
    };
    let stand_in = f.poses(&s["pdm_closed_stand_in_waypoints_ego_frame"], "pdm_closed_stand_in_waypoints_ego_frame")?;
    let t0 = s["initial_ego_state"]["time_us"].as_i64().with_context(|| format!("{}: initial_ego_state.time_us", f.file.display()))?;
    Ok((scene, f.ego(&s["initial_ego_state"])?, t0, stand_in))
}

fn scorer(fx: &Value, f: &Fields, c: &mut Checks) -> Result<()> {
    let top = scoring_scene(&fx["scene"], f)?;
    for case in f.list(&fx["cases"], "cases")? {
        let name = name_of(case);
        let own = case.get("scene").map(|s| scoring_scene(s, f)).transpose()?;
        let (scene, init, t0, stand_in) = own.as_ref().unwrap_or(&top);
        let wps = f.poses(&case["model_waypoints_ego_frame"], "model_waypoints_ego_frame")?;
        let s = score_waypoints(scene, init, *t0, stand_in, &wps);
        let e = &case["expected"];
        let p = &e["proposals"];
        for i in 0..2 {
            let m = &s.metrics[i];
            let tag = format!("{name} proposal {i}");
            let simulated: Vec<f64> = s.simulated[i].iter().flat_map(|x| x.to_row()).collect();
            c.close(&tag, "simulated_states", &simulated, &f.rows(&p["simulated_states"][i], "simulated_states")?.concat(), 1e-9);
            let corners: Vec<f64> = m.corners_and_center.iter().flatten().flatten().copied().collect();
            let want_corners: Vec<f64> = f
                .list(&p["ego_corners_and_center"][i], "ego_corners_and_center")?
                .iter()
                .map(|r| f.rows(r, "ego_corners_and_center"))
                .collect::<Result<Vec<_>>>()?
                .concat()
                .concat();
            c.close(&tag, "corners", &corners, &want_corners, 1e-9);
            let flags = |v: &Vec<bool>| v.iter().map(|&b| b as u8 as f64).collect::<Vec<_>>();
            c.close(
                &tag,
                "multiple_lanes",
                &flags(&m.multiple_lanes),
                &f.nums(&p["ego_area_multiple_lanes"][i], "ego_area_multiple_lanes")?,
                0.0,
            );
            c.close(&tag, "non_drivable", &flags(&m.non_drivable), &f.nums(&p["ego_area_non_drivable"][i], "ego_area_non_drivable")?, 0.0);
            c.close(
                &tag,
                "oncoming",
                &flags(&m.oncoming_traffic),
                &f.nums(&p["ego_area_oncoming_traffic"][i], "ego_area_oncoming_traffic")?,
                0.0,
            );
            let r = &s.results[i];
            let want = ["nc", "dac", "ep", "ttc", "comfort", "ddc"].iter().map(|k| f.num(&p[*k][i], k)).collect::<Result<Vec<_>>>()?;
            c.close(&tag, "nc dac ep ttc comfort ddc", &[r.nc, r.dac, r.ep, r.ttc, r.comfort, r.ddc], &want, 1e-9);
            c.close(&tag, "raw progress", &[m.scores.raw_progress_m], &[f.num(&p["raw_progress_m"][i], "raw_progress_m")?], 1e-9);
            c.exact(
                &tag,
                "first at-fault step",
                &[m.first_at_fault_collision_step.map(|v| v as i64)],
                &[p["first_at_fault_collision_step"][i].as_i64()],
            );
            c.exact(&tag, "first TTC step", &[m.first_ttc_violation_step.map(|v| v as i64)], &[p["first_ttc_violation_step"][i].as_i64()]);
        }
        let want = RESULT_KEYS.iter().map(|k| f.num(&e["pdm_results"][*k], k)).collect::<Result<Vec<_>>>()?;
        c.close(&name, "pdm_results", &result_row(s.model()), &want, 1e-12);
    }
    Ok(())
}
