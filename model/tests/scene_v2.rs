//! Scene format v2: agent kinds, per-state `valid` flags, car-park polygons, the cached
//! PDM-Closed trajectory, provenance.json and native dynamic frames — read, scored as NAVSIM
//! scores them, and refused with the file and field named when wrong; v1 files still read.

use std::path::Path;
use uniworld_model::metrics::pdm::{ReferenceSource, ScenePdm};
use uniworld_model::world::io::{read_scene, write_scene};
use uniworld_model::world::road::{MapPolygon, PolygonKind};
use uniworld_model::world::traffic::{AgentKind, AgentState, AgentTrack, CURRENT};
use uniworld_model::world::{generate, Pose2, SceneMeta};

fn edit_json(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("scene.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
}

fn expect_err(dir: &Path, needles: &[&str]) {
    let e = read_scene(dir).expect_err("must be rejected").to_string();
    for n in needles {
        assert!(e.contains(n), "error `{e}` should mention `{n}`");
    }
}

fn expert(meta: &SceneMeta) -> Vec<[f64; 3]> {
    meta.waypoints.iter().map(|w| [w.x, w.y, w.heading]).collect()
}

/// A box of `kind` standing still on the expert's path 2 s ahead.
fn obstacle(meta: &SceneMeta, kind: AgentKind) -> AgentTrack {
    let at = meta.ego_states[CURRENT + 20].pose().compose(&Pose2::new(2.5, 0.0, 0.0));
    let s = AgentState { x: at.x, y: at.y, heading: at.heading, vx: 0.0, vy: 0.0, valid: true };
    AgentTrack {
        id: format!("obstacle_{}", kind.name()),
        kind,
        length: 1.0,
        width: 1.0,
        height: 1.0,
        states: vec![s; meta.ego_states.len()],
    }
}

#[test]
fn static_objects_halve_nc_vehicles_zero_it_and_unobserved_states_are_not_scored() {
    let base = generate(3).meta;
    let clean = ScenePdm::new(&base).score(&expert(&base)).model().nc;
    assert_eq!(clean, 1.0, "the expert of seed 3 drives without collision");
    let nc_with = |track: AgentTrack| {
        let mut m = base.clone();
        m.agents.push(track);
        ScenePdm::new(&m).score(&expert(&m)).model().nc
    };
    assert_eq!(nc_with(obstacle(&base, AgentKind::Vehicle)), 0.0, "a stopped vehicle on the path is an at-fault collision");
    assert_eq!(nc_with(obstacle(&base, AgentKind::Pedestrian)), 0.0, "pedestrians are agents");
    for kind in [AgentKind::TrafficCone, AgentKind::Barrier, AgentKind::CzoneSign, AgentKind::GenericObject] {
        assert_eq!(nc_with(obstacle(&base, kind)), 0.5, "{kind:?}: NAVSIM halves NC for static objects");
    }
    // Observed in the history only: gone before the ego gets there.
    let mut gone = obstacle(&base, AgentKind::Vehicle);
    for s in &mut gone.states[CURRENT..] {
        s.valid = false;
    }
    assert_eq!(nc_with(gone), 1.0, "an agent not observed at t.. is not an obstacle");
}

#[test]
fn carpark_areas_are_drivable() {
    let mut m = generate(3).meta;
    // Without its roadblocks and intersections nothing is drivable; a car park under the whole
    // scene makes it so again.
    m.map.polygons.retain(|p| p.kind.is_lane());
    let dac = |m: &SceneMeta| ScenePdm::new(m).score(&expert(m)).model().dac;
    assert_eq!(dac(&m), 0.0);
    let big = vec![[-500.0, -500.0], [500.0, -500.0], [500.0, 500.0], [-500.0, 500.0]];
    m.map.polygons.push(MapPolygon { id: "carpark".into(), kind: PolygonKind::CarparkArea, points: big });
    assert_eq!(dac(&m), 1.0);
}

#[test]
fn cached_pdm_closed_trajectory_is_the_ep_reference() {
    let mut m = generate(5).meta;
    assert_eq!(ScenePdm::new(&m).reference_source(), ReferenceSource::Computed);
    let computed = ScenePdm::new(&m).score(&expert(&m));
    let computed_progress = computed.metrics[0].scores.raw_progress_m;
    // A cached reference that stands still: the expert's progress is now all the progress.
    m.pdm_closed_trajectory = Some(vec![Pose2::new(0.0, 0.0, 0.0); 41]);
    let s = ScenePdm::new(&m);
    assert_eq!(s.reference_source(), ReferenceSource::Cached);
    let scored = s.score(&expert(&m));
    assert!(scored.results[1].ep >= 0.99, "expert EP against a standing reference: {}", scored.results[1].ep);
    let cached_progress = scored.metrics[0].scores.raw_progress_m;
    assert!(
        cached_progress < computed_progress - 1.0,
        "the cached reference is what was simulated: {cached_progress} vs {computed_progress} m"
    );
}

#[test]
fn v2_fields_round_trip_and_v1_still_reads() {
    let d = tempfile::tempdir().unwrap();
    let mut scene = generate(4);
    scene.meta.agents[0].kind = AgentKind::Pedestrian;
    scene.meta.agents[0].states[0].valid = false;
    scene.meta.pdm_closed_trajectory = Some(scene.meta.ego_states[CURRENT..CURRENT + 41].iter().map(|e| e.pose()).collect());
    scene.native_dynamic = (0..scene.frames.len()).map(|i| image::RgbImage::from_pixel(224, 128, image::Rgb([i as u8, 0, 0]))).collect();
    write_scene(&scene, d.path()).unwrap();
    let back = read_scene(d.path()).unwrap();
    assert_eq!(back.meta, scene.meta);
    assert_eq!(back.meta.format_version, 2);
    // The native frame is used as it is, not resampled from the 448x256 one.
    assert_eq!(back.dynamic_frame(7).rgb.get_pixel(10, 10).0, [7, 0, 0]);

    // The same scene as a v1 file (no v2 fields) reads.
    let d1 = tempfile::tempdir().unwrap();
    write_scene(&generate(4), d1.path()).unwrap();
    edit_json(d1.path(), |v| v["format_version"] = 1.into());
    let v1 = read_scene(d1.path()).unwrap();
    assert_eq!(v1.meta.format_version, 1);
    assert!(v1.native_dynamic.is_empty() && v1.provenance.is_none());
    // ... but a v1 file may not use v2's kinds.
    edit_json(d1.path(), |v| v["agents"][0]["kind"] = "pedestrian".into());
    expect_err(d1.path(), &["scene.json", "agents[0]", "format_version 2"]);
}

#[test]
fn bad_v2_fields_are_refused_naming_file_and_field() {
    let fresh = || {
        let d = tempfile::tempdir().unwrap();
        write_scene(&generate(4), d.path()).unwrap();
        d
    };
    let d = fresh();
    edit_json(d.path(), |v| v["format_version"] = 3.into());
    expect_err(d.path(), &["format_version", "is 3", "1 or 2"]);

    let d = fresh();
    edit_json(d.path(), |v| {
        v["pdm_closed_trajectory"] = serde_json::json!(vec![serde_json::json!({"x": 0.0, "y": 0.0, "heading": 0.0}); 40])
    });
    expect_err(d.path(), &["pdm_closed_trajectory", "40", "41"]);

    let d = fresh();
    edit_json(d.path(), |v| v["agents"][0]["kind"] = "unicycle".into());
    expect_err(d.path(), &["scene.json", "agents[0].kind", "unicycle"]);

    let d = fresh();
    edit_json(d.path(), |v| {
        for s in v["agents"][1]["states"].as_array_mut().unwrap() {
            s["valid"] = false.into();
        }
    });
    expect_err(d.path(), &["agents[1].states", "no state is valid"]);

    let d = fresh();
    image::RgbImage::new(224, 128).save(d.path().join("frames/dyn_00.png")).unwrap();
    expect_err(d.path(), &["dyn_01.png", "missing"]);
    image::RgbImage::new(100, 100).save(d.path().join("frames/dyn_00.png")).unwrap();
    expect_err(d.path(), &["dyn_00.png", "224x128"]);

    let d = fresh();
    std::fs::write(
        d.path().join("provenance.json"),
        r#"{"exporter": "x", "frames": [{"index": 0, "wanted_us": 0, "actual_us": 0, "offset_ms": 1e9, "source": "s"}]}"#,
    )
    .unwrap();
    expect_err(d.path(), &["provenance.json", "frames", "60"]);
    std::fs::write(d.path().join("provenance.json"), "{\"frames\": []}").unwrap();
    expect_err(d.path(), &["provenance.json", "exporter"]);
}
