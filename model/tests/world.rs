//! The synthetic world: determinism, geometry, expert safety, and the scene reader's errors.

use geo::Intersects;
use std::path::Path;
use uniworld_model::world::geometry::{point_in_polygon, Pose2};
use uniworld_model::world::io::{read_scene, write_scene};
use uniworld_model::world::render::{render_frame, SolidBox};
use uniworld_model::world::road::RoadMap;
use uniworld_model::world::scene::{SyntheticScene, WAYPOINTS};
use uniworld_model::world::traffic::{box_polygon, ego_dims, ego_polygon};
use uniworld_model::world::{generate, CameraModel};

fn drivable(meta: &uniworld_model::world::SceneMeta, x: f64, y: f64) -> bool {
    meta.map.polygons.iter().filter(|p| p.kind.is_drivable_area()).any(|p| {
        let pts: Vec<(f64, f64)> = p.points.iter().map(|q| (q[0], q[1])).collect();
        point_in_polygon(x, y, &pts)
    })
}

#[test]
fn expert_stays_on_drivable_area_and_never_touches_an_agent_over_200_scenes() {
    let mut turns = [0usize; 3];
    for seed in 0..200u64 {
        let s = SyntheticScene::new(seed);
        let m = &s.meta;
        turns[m.maneuver as usize] += 1;
        for (i, e) in m.ego_states.iter().enumerate() {
            let pose = e.pose();
            for (k, c) in pose.box_corners(ego_dims::REAR_AXLE_TO_CENTER, ego_dims::LENGTH, ego_dims::WIDTH).iter().enumerate() {
                assert!(
                    drivable(m, c.0, c.1),
                    "seed {seed}: ego corner {k} off the drivable area at state {i} ({:?}, {:?})",
                    c,
                    m.maneuver
                );
            }
            let ego = ego_polygon(&pose, 0.0);
            for a in &m.agents {
                let st = &a.states[i];
                let poly = box_polygon(&Pose2::new(st.x, st.y, st.heading), a.length, a.width);
                assert!(!ego.intersects(&poly), "seed {seed}: ego overlaps {} at state {i}", a.id);
            }
        }
        assert_eq!(m.waypoints.len(), WAYPOINTS);
    }
    // The generator really produces all three maneuvers.
    assert!(turns.iter().all(|&n| n >= 20), "maneuver counts {turns:?}");
}

#[test]
fn different_seeds_give_different_roads_and_traffic() {
    let a = SyntheticScene::new(1);
    let b = SyntheticScene::new(2);
    assert_ne!(a.meta.map.polygons, b.meta.map.polygons);
    assert_ne!(a.meta.agents, b.meta.agents);
    assert_ne!(a.meta.waypoints, b.meta.waypoints);
}

#[test]
fn same_seed_gives_byte_identical_scene_files() {
    let dirs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
    for d in &dirs {
        write_scene(&generate(7), d.path()).unwrap();
    }
    let files = |p: &Path| {
        let mut v: Vec<_> = walk(p).into_iter().map(|f| (f.strip_prefix(p).unwrap().to_path_buf(), std::fs::read(&f).unwrap())).collect();
        v.sort();
        v
    };
    let (a, b) = (files(dirs[0].path()), files(dirs[1].path()));
    assert_eq!(a.len(), 121, "scene.json + 60 RGB + 60 depth");
    assert!(a == b, "scene files differ between two runs of the same seed");
    // And they read back to the same scene.
    let back = read_scene(dirs[0].path()).unwrap();
    assert!(back.meta == generate(7).meta, "scene.json does not read back to the same scene");
}

fn walk(p: &Path) -> Vec<std::path::PathBuf> {
    let mut out = vec![];
    for e in std::fs::read_dir(p).unwrap() {
        let e = e.unwrap().path();
        if e.is_dir() {
            out.extend(walk(&e));
        } else {
            out.push(e);
        }
    }
    out
}

#[test]
fn flat_ground_depth_per_row_and_a_box_at_known_distance() {
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
    let map = RoadMap::generate(&mut rng);
    let cam = CameraModel::front(448, 256);
    // Ego on the main road at s = 10 looking along it.
    let ego = map.strips[0].centerline.sample(10.0);
    let f = render_frame(&map, &[], &cam, &ego);
    let h = cam.position[2];
    for v in [140usize, 160, 200, 255] {
        let want = h * cam.fy / (v as f64 + 0.5 - cam.cy);
        let got = f.depth[v * 448 + 224] as f64;
        assert!((got - want).abs() < 1e-3 * want, "row {v}: depth {got}, expected {want}");
    }
    assert!(f.depth[10 * 448 + 224].is_infinite(), "sky has no depth");
    // A 2 m tall box whose rear face is 20 m ahead of the camera.
    let cam_x = cam.position[0];
    let b = SolidBox {
        center: ego.compose(&Pose2::new(cam_x + 20.0 + 2.0, 0.0, 0.0)),
        length: 4.0,
        width: 2.0,
        height: 2.0,
        color: [200, 0, 0],
    };
    let f = render_frame(&map, &[b], &cam, &ego);
    let got = f.depth[120 * 448 + 224];
    assert!((got - 20.0).abs() < 1e-3, "box face depth {got}");
    let px = f.rgb.get_pixel(224, 120).0;
    assert!(px[0] > px[1] + 40, "box pixel is red-ish: {px:?}");
}

#[test]
fn projected_future_path_lands_on_the_rendered_road() {
    for seed in [11u64, 12, 13, 14] {
        let s = SyntheticScene::new(seed);
        let cam = s.meta.camera;
        let f = s.render(s.meta.current_frame);
        let ego = s.meta.current_ego().pose();
        let mut checked = 0;
        for p in &s.meta.future_trajectory {
            let Some((u, v, d)) = cam.project_world_point(&ego, p.x, p.y, 0.0) else { continue };
            if !(4.0..=40.0).contains(&d) || u < 0.0 || v < 0.0 || u >= cam.width as f64 || v >= cam.height as f64 {
                continue;
            }
            let idx = v as usize * cam.width as usize + u as usize;
            let got = f.depth[idx] as f64;
            if got < d - 1.0 {
                continue; // occluded by a vehicle ahead
            }
            assert!((got - d).abs() < 0.06 * d, "seed {seed}: path point at depth {d:.2} but the pixel shows {got:.2}");
            let [r, g, b] = f.rgb.get_pixel(u as u32, v as u32).0;
            let grayish = (r as i32 - g as i32).abs() < 40 && (g as i32 - b as i32).abs() < 40;
            assert!(grayish, "seed {seed}: path pixel {:?} is not road-coloured", [r, g, b]);
            checked += 1;
        }
        assert!(checked >= 3, "seed {seed}: too few visible path points ({checked})");
    }
}

#[test]
fn dynamic_frames_keep_metric_depth() {
    let s = SyntheticScene::new(4);
    let scene = s.into_scene();
    let full = &scene.frames[19];
    let small = scene.dynamic_frame(19);
    assert_eq!(small.rgb.dimensions(), (224, 128));
    // Bottom-centre ground pixel: the 2x resize keeps the metric depth of the same ray region.
    let want = (full.depth[254 * 448 + 224] + full.depth[255 * 448 + 224]) / 2.0;
    let got = small.depth[127 * 224 + 112];
    assert!(got > 1.0 && (got - want).abs() < 0.1 * want, "dynamic depth {got} vs full-res {want}");
    assert!(small.depth[5 * 224 + 112].is_infinite(), "sky stays without depth");
}
