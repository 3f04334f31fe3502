//! `uniworld score`: the PDM score (NAVSIM v1.1) of one trajectory on a scene, and the
//! trajectories every evaluation row starts from (a file, the expert, constant velocity).

use crate::bail;
use crate::error::{Context, Result};
use crate::metrics::pdm::{self, scorer::PdmResult};
use crate::world::scene::SceneMeta;
use std::path::Path;

/// Waypoint coordinates beyond this are refused (4 s of driving covers at most a few hundred
/// metres; the scorer's fits overflow near f64's range).
pub const MAX_WAYPOINT_VALUE: f64 = 1e4;

/// Reads a trajectory file: `{"waypoints": [[x, y, heading] × 8]}` or the bare list, in the
/// ego rear-axle frame at t (x forward, y left, heading CCW, rad), at t+0.5 … t+4.0 s.
pub fn read_trajectory(path: &Path) -> Result<Vec<[f64; 3]>> {
    let text = crate::files::read_text(path, crate::files::MAX_SMALL_JSON, "trajectory file")?;
    let v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let list = v.get("waypoints").unwrap_or(&v).as_array().with_context(|| {
        format!("{}: expected {{\"waypoints\": [[x, y, heading], ...]}} or a list of 8 [x, y, heading]", path.display())
    })?;
    if list.len() != 8 {
        bail!("{}: {} waypoints, expected 8 (t+0.5 … t+4.0 s at 2 Hz)", path.display(), list.len());
    }
    list.iter()
        .enumerate()
        .map(|(i, w)| {
            // Every entry must be a number: a null or a string is an error, not dropped.
            let xs: Option<Vec<f64>> = w.as_array().and_then(|a| a.iter().map(|x| x.as_f64()).collect());
            match xs.as_deref() {
                Some([x, y, h]) if [x, y, h].iter().all(|v| v.is_finite() && v.abs() <= MAX_WAYPOINT_VALUE) => Ok([*x, *y, *h]),
                _ => bail!(
                    "{}: waypoints[{i}] = {w}, expected [x, y, heading] of 3 finite numbers of magnitude at most {MAX_WAYPOINT_VALUE:e} (metres, radians)",
                    path.display()
                ),
            }
        })
        .collect()
}

/// The scene's own expert waypoints.
pub fn expert_waypoints(meta: &SceneMeta) -> Vec<[f64; 3]> {
    meta.waypoints.iter().map(|w| [w.x, w.y, w.heading]).collect()
}

/// Constant velocity along the current heading, from the ego speed at t.
pub fn constant_velocity_waypoints(meta: &SceneMeta) -> Vec<[f64; 3]> {
    let e = meta.current_ego();
    let v = e.vx.hypot(e.vy);
    (1..=8).map(|k| [v * 0.5 * k as f64, 0.0, 0.0]).collect()
}

/// The sub-scores by their NAVSIM names.
pub fn result_json(r: &PdmResult) -> serde_json::Value {
    serde_json::json!({ "pdms": r.score, "nc": r.nc, "dac": r.dac, "ttc": r.ttc, "ep": r.ep, "comfort": r.comfort, "ddc": r.ddc })
}

pub fn score_report(meta: &SceneMeta, waypoints: &[[f64; 3]], json: bool) -> String {
    let scorer = pdm::ScenePdm::new(meta);
    let reference = scorer.reference_source().name();
    let s = scorer.score(waypoints);
    let r = s.model();
    if json {
        let mut v = result_json(r);
        v["reference"] = reference.into();
        return v.to_string() + "\n";
    }
    let m = &s.metrics[1];
    let step = |v: Option<usize>| v.map(|t| format!("step {t} (t+{:.1} s)", t as f64 * 0.1)).unwrap_or_else(|| "none".into());
    format!(
        "scene {}\n  PDMS {:.4}  = NC {} x DAC {} x (5 EP {:.4} + 5 TTC {} + 2 C {}) / 12\n  NC  (no at-fault collision)      {}  first at-fault collision: {}\n  DAC (drivable area compliance)   {}\n  EP  (ego progress)               {:.4}  raw {:.2} m vs {reference} {:.2} m\n  TTC (time to collision in bound) {}  first violation: {}\n  C   (comfort)                    {}\n  DDC (driving direction, weight 0) {}\n",
        meta.name, r.score, r.nc, r.dac, r.ep, r.ttc, r.comfort, r.nc, step(m.first_at_fault_collision_step), r.dac, r.ep, m.scores.raw_progress_m, s.metrics[0].scores.raw_progress_m, r.ttc, step(m.first_ttc_violation_step), r.comfort, r.ddc
    )
}
