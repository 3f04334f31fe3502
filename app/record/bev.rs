//! The ego-centred BEV (`bev_ego/*`): forward up, a square of `EGO_VIEW_M` around the rear
//! axle that follows the ego along `sim_time`, everything clipped to it so the viewer's fit is
//! that square; predicted (red) and ground-truth (green) waypoints, agents by kind, the two
//! scorer trajectories as their own entities, and a legend instead of labels on the lines.
//! The whole-map overview stays under `bev/*`.

use super::common::{agent_color, at, branch_color, set_sim_time, GT_COLOR, PRED_COLOR};
use anyhow::Result;
use rerun::RecordingStream;
use std::collections::BTreeMap;
use uniworld_model::world::geometry::Pose2;
use uniworld_model::world::scene::SceneMeta;
use uniworld_model::world::traffic::{ego_dims, CURRENT};

/// Side of the ego-centred square (m): about NAVSIM's 64 m x 64 m.
pub const EGO_VIEW_M: f64 = 64.0;
const PDM_MODEL_COLOR: [u8; 3] = [255, 150, 130];
const PDM_CLOSED_COLOR: [u8; 3] = [200, 200, 90];

/// Scene-frame (x, y) in the ego frame at `ego`, as view coordinates (x right, y down:
/// forward is up, left is left).
fn ego_point(ego: &Pose2, x: f64, y: f64) -> [f32; 2] {
    let q = ego.relative(&Pose2::new(x, y, 0.0));
    [-q.y as f32, -q.x as f32]
}

/// Liang–Barsky: the parts of a polyline inside the square |x|, |y| <= h.
pub fn clip(points: &[[f32; 2]], h: f32) -> Vec<Vec<[f32; 2]>> {
    let mut out: Vec<Vec<[f32; 2]>> = Vec::new();
    let mut open = false;
    for w in points.windows(2) {
        let (p, q) = (w[0], w[1]);
        let d = [q[0] - p[0], q[1] - p[1]];
        let (mut t0, mut t1) = (0.0f32, 1.0f32);
        let mut inside = true;
        for (pk, qk) in [(-d[0], p[0] + h), (d[0], h - p[0]), (-d[1], p[1] + h), (d[1], h - p[1])] {
            if pk == 0.0 {
                if qk < 0.0 {
                    inside = false;
                    break;
                }
            } else {
                let t = qk / pk;
                if pk < 0.0 {
                    t0 = t0.max(t);
                } else {
                    t1 = t1.min(t);
                }
            }
        }
        if !inside || t0 > t1 {
            open = false;
            continue;
        }
        // The end points themselves where they are inside (no rounding through p + 1·d).
        let a = if t0 == 0.0 { p } else { [p[0] + t0 * d[0], p[1] + t0 * d[1]] };
        let b = if t1 == 1.0 { q } else { [p[0] + t1 * d[0], p[1] + t1 * d[1]] };
        if !(open && t0 == 0.0) {
            out.push(vec![a]);
        }
        out.last_mut().expect("a strip was started").push(b);
        open = t1 == 1.0;
    }
    out
}

fn half() -> f32 {
    (EGO_VIEW_M / 2.0) as f32
}

fn strips(ego: &Pose2, lines: impl Iterator<Item = Vec<[f64; 2]>>) -> Vec<Vec<[f32; 2]>> {
    lines.flat_map(|l| clip(&l.iter().map(|p| ego_point(ego, p[0], p[1])).collect::<Vec<_>>(), half())).collect()
}

fn inside(p: &[f32; 2]) -> bool {
    p[0].abs() <= half() && p[1].abs() <= half()
}

/// How far a simplified map line may stray from the original (m): a tenth of a pixel of the
/// 64 m view at 1600x1000.
const SIMPLIFY_M: f64 = 0.01;

/// `line` with the points it does not need at the view's scale dropped (Ramer–Douglas–Peucker):
/// map lines are sampled densely along straight stretches, and the view redraws them at every
/// frame time.
fn simplified(line: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    use geo::Simplify;
    let ls: geo::LineString<f64> = line.into_iter().map(|p| geo::coord! { x: p[0], y: p[1] }).collect();
    ls.simplify(SIMPLIFY_M).0.into_iter().map(|c| [c.x, c.y]).collect()
}

fn box_outline(center: &Pose2, length: f64, width: f64) -> Vec<[f64; 2]> {
    let c = center.box_corners(0.0, length, width);
    c.iter().chain(std::iter::once(&c[0])).map(|p| [p.0, p.1]).collect()
}

/// The static part (frame, ego box, legend) and, per frame time, the map, agents and
/// ground-truth waypoints in the ego frame at that time.
pub fn log_ego_view(rec: &RecordingStream, root: &str, meta: &SceneMeta) -> Result<()> {
    let h = half();
    let frame = vec![[-h, -h], [h, -h], [h, h], [-h, h], [-h, -h]];
    rec.log_static(at(root, "bev_ego/frame"), &rerun::LineStrips2D::new([frame]).with_colors([[70, 70, 80]]).with_radii([0.05]))?;
    let origin = Pose2::new(0.0, 0.0, 0.0);
    let ego_box = box_outline(&Pose2::new(ego_dims::REAR_AXLE_TO_CENTER, 0.0, 0.0), ego_dims::LENGTH, ego_dims::WIDTH);
    rec.log_static(
        at(root, "bev_ego/ego"),
        &rerun::LineStrips2D::new(strips(&origin, std::iter::once(ego_box))).with_colors([[255, 255, 255]]).with_radii([0.1]),
    )?;
    let entries: [(&str, [u8; 3]); 4] = [
        ("predicted waypoints", PRED_COLOR),
        ("ground truth", GT_COLOR),
        ("model, tracked (LQR + bicycle)", PDM_MODEL_COLOR),
        ("PDM-Closed reference", PDM_CLOSED_COLOR),
    ];
    rec.log_static(
        at(root, "bev_ego/legend"),
        // Rerun centres a point's label on it: the legend runs down the middle of the bottom
        // edge, behind the ego, where the plan is not drawn.
        &rerun::Points2D::new((0..entries.len()).map(|j| [0.0, h - 4.0 - 2.8 * (entries.len() - 1 - j) as f32]))
            .with_colors(entries.iter().map(|e| e.1))
            .with_labels(entries.iter().map(|e| e.0))
            .with_radii([0.6])
            .with_show_labels(true),
    )?;
    let drivable: Vec<Vec<[f64; 2]>> = meta
        .map
        .polygons
        .iter()
        .filter(|p| p.kind.is_drivable_area())
        .map(|p| simplified(p.points.iter().chain(p.points.first()).copied().collect()))
        .collect();
    let lane_lines: Vec<Vec<[f64; 2]>> = meta.map.lane_lines.iter().map(|l| simplified(l.points.clone())).collect();
    let route = simplified(meta.map.route_centerline.iter().map(|p| [p.x, p.y]).collect());
    let kinds = meta.agent_kinds();
    for i in 0..meta.frame_times.len() {
        set_sim_time(rec, meta.frame_times[i]);
        let ego = meta.ego_states[i].pose();
        rec.log(
            at(root, "bev_ego/map/drivable_area"),
            &rerun::LineStrips2D::new(strips(&ego, drivable.iter().cloned())).with_colors([[150, 150, 160]]),
        )?;
        let lines = strips(&ego, lane_lines.iter().cloned());
        rec.log(at(root, "bev_ego/map/lane_lines"), &rerun::LineStrips2D::new(lines).with_colors([[230, 230, 200]]).with_radii([0.08]))?;
        let route = strips(&ego, std::iter::once(route.clone()));
        rec.log(at(root, "bev_ego/map/route"), &rerun::LineStrips2D::new(route).with_colors([[90, 140, 220]]).with_radii([0.1]))?;
        for &kind in &kinds {
            let boxes = meta.agents.iter().filter(|a| a.kind == kind && a.states[i].valid).map(|a| {
                let s = &a.states[i];
                box_outline(&Pose2::new(s.x, s.y, s.heading), a.length, a.width)
            });
            rec.log(
                at(root, &format!("bev_ego/agents/{}", kind.name())),
                &rerun::LineStrips2D::new(strips(&ego, boxes)).with_colors([agent_color(kind)]).with_radii([0.1]),
            )?;
        }
        let gt: Vec<[f32; 2]> = meta.waypoints.iter().map(|w| ego_point(&ego, w.x, w.y)).filter(inside).collect();
        rec.log(at(root, "bev_ego/waypoints/ground_truth"), &rerun::Points2D::new(gt).with_colors([GT_COLOR]).with_radii([0.6]))?;
    }
    Ok(())
}

/// The predicted waypoints so far (scene frame, by time in tenths) in the ego frame of each
/// frame time from `from_tenths` up to (not including) `until_tenths`.
pub fn log_ego_predicted(
    rec: &RecordingStream,
    (root, branch): (&str, usize),
    meta: &SceneMeta,
    predicted: &BTreeMap<u32, [f64; 2]>,
    from_tenths: u32,
    until_tenths: u32,
) -> Result<()> {
    for tenths in from_tenths..until_tenths {
        let i = CURRENT + tenths as usize;
        let Some(e) = meta.ego_states.get(i).filter(|_| i < meta.frame_times.len()) else { break };
        set_sim_time(rec, meta.frame_times[i]);
        let pts: Vec<[f32; 2]> = predicted.values().map(|p| ego_point(&e.pose(), p[0], p[1])).filter(inside).collect();
        rec.log(at(root, "bev_ego/waypoints/predicted"), &rerun::Points2D::new(pts).with_colors([branch_color(branch)]).with_radii([0.6]))?;
    }
    Ok(())
}

/// `compare`'s legend for the one BEV that shows every branch: this branch's colour and name
/// (and, for the first branch, the ground truth), one row per branch at the top edge.
pub fn log_compare_legend(rec: &RecordingStream, root: &str, branch: usize) -> Result<()> {
    let row = |j: usize| [0.0, -half() + 2.0 + 2.8 * j as f32];
    rec.log_static(
        format!("compare/legend/{branch}"),
        &rerun::Points2D::new([row(branch + 1)])
            .with_colors([branch_color(branch)])
            .with_radii([0.6])
            .with_labels([format!("{root}: predicted")])
            .with_show_labels(true),
    )?;
    if branch == 0 {
        rec.log_static(
            "compare/legend/ground_truth",
            &rerun::Points2D::new([row(0)]).with_colors([GT_COLOR]).with_radii([0.6]).with_labels(["ground truth"]).with_show_labels(true),
        )?;
    }
    Ok(())
}

/// The scorer's two simulated trajectories (scene frame) in the ego frame of every frame time
/// from t on.
pub fn log_ego_pdm(rec: &RecordingStream, root: &str, meta: &SceneMeta, model: &[[f64; 2]], closed: &[[f64; 2]]) -> Result<()> {
    for i in CURRENT..meta.frame_times.len() {
        set_sim_time(rec, meta.frame_times[i]);
        let ego = meta.ego_states[i].pose();
        for (name, path, color, r) in [("simulated_model", model, PDM_MODEL_COLOR, 0.12), ("pdm_closed", closed, PDM_CLOSED_COLOR, 0.08)] {
            rec.log(
                at(root, &format!("bev_ego/pdm/{name}")),
                &rerun::LineStrips2D::new(strips(&ego, std::iter::once(path.to_vec()))).with_colors([color]).with_radii([r]),
            )?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clip_keeps_what_is_inside_and_cuts_at_the_edge() {
        // In, out through the right edge, back in through it: two strips, cut at x = 1.
        let line = [[0.0, 0.0], [2.0, 0.0], [2.0, 0.5], [0.0, 0.5]];
        let parts = clip(&line, 1.0);
        assert_eq!(parts, vec![vec![[0.0, 0.0], [1.0, 0.0]], vec![[1.0, 0.5], [0.0, 0.5]]]);
        // Wholly outside: nothing; wholly inside: unchanged and in one piece.
        assert!(clip(&[[5.0, 5.0], [6.0, 5.0]], 1.0).is_empty());
        let inside = [[0.0, 0.0], [0.5, 0.5], [-0.5, 0.2]];
        assert_eq!(clip(&inside, 1.0), vec![inside.to_vec()]);
        // A diagonal through the square from corner to corner.
        assert_eq!(clip(&[[-2.0, -2.0], [2.0, 2.0]], 1.0), vec![vec![[-1.0, -1.0], [1.0, 1.0]]]);
    }

    #[test]
    fn simplified_lines_drop_straight_run_points_and_keep_corners() {
        // A densely sampled L: 0..10 m along x, then 0..5 m up, every 10 cm, with 2 mm of wobble.
        let mut line: Vec<[f64; 2]> = (0..=100).map(|i| [i as f64 * 0.1, if i % 2 == 0 { 0.002 } else { -0.002 }]).collect();
        line.extend((1..=50).map(|i| [10.0, i as f64 * 0.1]));
        let s = simplified(line.clone());
        assert!(s.len() <= 4, "{} points left: {s:?}", s.len());
        assert_eq!((s[0], *s.last().unwrap()), (line[0], *line.last().unwrap()), "ends kept");
        assert!(s.iter().any(|p| (p[0] - 10.0).abs() < 0.11 && p[1].abs() < 0.11), "the corner is kept: {s:?}");
        // A bend wider than the tolerance stays.
        let bend = vec![[0.0, 0.0], [5.0, 0.05], [10.0, 0.0]];
        assert_eq!(simplified(bend.clone()), bend);
    }

    #[test]
    fn ego_frame_puts_forward_up_and_left_left() {
        let ego = Pose2::new(10.0, 5.0, std::f64::consts::FRAC_PI_2);
        // 3 m ahead of an ego facing +y, and 2 m to its left (-x).
        let ahead = ego_point(&ego, 10.0, 8.0);
        let left = ego_point(&ego, 8.0, 5.0);
        assert!((ahead[0] - 0.0).abs() < 1e-6 && (ahead[1] + 3.0).abs() < 1e-6, "{ahead:?}");
        assert!((left[0] + 2.0).abs() < 1e-6 && left[1].abs() < 1e-6, "{left:?}");
    }
}
