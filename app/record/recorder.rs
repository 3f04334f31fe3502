//! The recorder thread: turns rollout events into Rerun logs under one entity hierarchy.
//!
//! ```text
//! camera/context            256x448 history frames (JPEG) on sim_time, t-1.9 .. t
//! camera/dynamic            128x224 history frames (JPEG)
//! camera/depth              metric depth (DepthImage, metres) of the dynamic frames
//! camera/context/waypoints  GT (green) and predicted (red) waypoints projected into frame t
//! prediction/frame          decoded predicted frame t+0.5k        (step k, sim_time 0.5k)
//! prediction/ground_truth   ground-truth frame at the same time
//! prediction/codes          the predicted code grid; changed cells outlined
//! attention/mask            the whole sequence's attention mask, segments labelled (static)
//! attention/action_query/*  share of the action query's attention per segment group; /heads its
//!                           (layer x head x key) attention; attention/frame_pass/layers the frame pass's
//! attention/slot_frame      the frame in the latest slot, under both queries' maps (heatmaps.rs)
//! bev/map/*, bev/agents/<kind>, bev/ego, bev/waypoints/{ground_truth,predicted}
//! timing/phase              phase lanes on the wall_time timeline (prefill, frame/action passes, decode)
//! metrics/*, timing/*       per-step scalars; metrics/pdm/* the rollout's PDM sub-scores
//! bev/pdm/*                 the tracked (LQR + bicycle) model trajectory and PDM-Closed
//! log                       one text line per step
//! ```

use super::common::{agent_color, at, jpeg, png, set_sim_time, GT_COLOR, PRED_COLOR};
use anyhow::Result;
use crossbeam_channel::Receiver;
use image::RgbImage;
use rerun::RecordingStream;
use std::sync::Arc;
use uniworld_model::pipeline::runner::StepRecord;
use uniworld_model::vla::sequence::Segment;
use uniworld_model::world::geometry::Pose2;
use uniworld_model::world::io::encode_depth;
use uniworld_model::world::scene::Scene;
use uniworld_model::world::traffic::AgentKind;
use uniworld_model::world::traffic::{ego_dims, CURRENT};

/// Static material sent once per branch before the first step.
pub struct Setup {
    /// Index of the branch in the session.
    pub branch: usize,
    /// Entity root of the branch ("" for a single rollout).
    pub root: String,
    pub scene: Arc<Scene>,
    pub segments: Vec<Segment>,
    pub prefix_len: usize,
    pub properties: Vec<(String, String)>,
    pub dynamic_grid: (usize, usize),
    pub current_codes: Vec<u32>,
    /// The scene's frames at the dynamic size, resized once by the pipeline.
    pub dynamic_frames: Arc<Vec<uniworld_model::world::render::RenderedFrame>>,
}

/// How far two branches are apart after one pair (`compare`).
pub struct Divergence {
    pub step: usize,
    /// Time of the frame both branches predicted (tenths after t).
    pub tenths: u32,
    /// Distance between the branches' waypoints (m).
    pub waypoint_distance: f64,
    /// Fraction of the predicted frame's codes that differ.
    pub codes_differ: f64,
}

impl Divergence {
    pub fn between(a: &StepRecord, b: &StepRecord) -> Divergence {
        let (wa, wb) = (a.out.waypoint_at_frame(0), b.out.waypoint_at_frame(0));
        let differ = a.codes.iter().zip(&b.codes).filter(|(x, y)| x != y).count();
        Divergence {
            step: a.out.step,
            tenths: a.out.frame_tenths,
            waypoint_distance: ((wa[0] - wb[0]) as f64).hypot((wa[1] - wb[1]) as f64),
            codes_differ: differ as f64 / a.codes.len().max(1) as f64,
        }
    }
}

pub enum RecordMsg {
    Setup(Box<Setup>),
    /// Wall-clock phase changes of a branch: (state, seconds since the rollout started).
    Phases {
        branch: usize,
        phases: Vec<(String, f64)>,
    },
    /// The PDM score of a branch's whole trajectory (after the last pair).
    Pdm {
        branch: usize,
        score: Box<uniworld_model::metrics::pdm::SceneScore>,
    },
    Divergence(Divergence),
    Step {
        branch: usize,
        record: Box<StepRecord>,
    },
    Finished {
        note: String,
    },
}

/// BEV coordinates: forward is up, left is left.
fn bev(x: f64, y: f64) -> [f32; 2] {
    [-y as f32, -x as f32]
}

fn box_strip(center: &Pose2, length: f64, width: f64) -> Vec<[f32; 2]> {
    let c = center.box_corners(0.0, length, width);
    c.iter().chain(std::iter::once(&c[0])).map(|p| bev(p.0, p.1)).collect()
}

/// Colours each code cell by its code, outlining cells that changed from the previous frame.
pub fn code_grid_image(codes: &[u32], changed: &[bool], rows: usize, cols: usize, cell: u32) -> RgbImage {
    RgbImage::from_fn(cols as u32 * cell, rows as u32 * cell, |x, y| {
        let (r, c) = ((y / cell) as usize, (x / cell) as usize);
        let i = r * cols + c;
        let edge = x % cell < 2 || y % cell < 2 || x % cell >= cell - 2 || y % cell >= cell - 2;
        if edge && changed[i] {
            return image::Rgb([255, 60, 40]);
        }
        let h = codes[i].wrapping_mul(2654435761);
        image::Rgb([(h >> 24) as u8 / 2 + 64, (h >> 16) as u8 / 2 + 64, (h >> 8) as u8 / 2 + 64])
    })
}

fn log_setup(rec: &RecordingStream, s: &Setup) -> Result<()> {
    let root = s.root.as_str();
    let meta = &s.scene.meta;
    for (k, v) in &s.properties {
        rec.send_property(k.as_str(), &rerun::TextDocument::new(v.clone()))?;
    }
    // History frames at their real times.
    let cam = meta.camera;
    let dcam = meta.dynamic_camera();
    rec.log_static(
        at(root, "camera/context"),
        &rerun::Pinhole::from_focal_length_and_resolution([cam.fx as f32, cam.fy as f32], [cam.width as f32, cam.height as f32]),
    )?;
    rec.log_static(
        at(root, "camera/dynamic"),
        &rerun::Pinhole::from_focal_length_and_resolution([dcam.fx as f32, dcam.fy as f32], [dcam.width as f32, dcam.height as f32]),
    )?;
    for i in 0..=meta.current_frame {
        set_sim_time(rec, meta.frame_times[i]);
        rec.log(
            at(root, "camera/context/image"),
            &rerun::EncodedImage::from_file_contents(jpeg(&s.scene.frames[i].rgb)?).with_media_type(rerun::MediaType::JPEG),
        )?;
        let d = &s.dynamic_frames[i];
        rec.log(
            at(root, "camera/dynamic/image"),
            &rerun::EncodedImage::from_file_contents(jpeg(&d.rgb)?).with_media_type(rerun::MediaType::JPEG),
        )?;
        if d.depth.is_empty() {
            continue;
        }
        let depth: Vec<u8> =
            encode_depth(&d.depth).iter().map(|&v| if v == u16::MAX { 0 } else { v }).flat_map(|v| v.to_le_bytes()).collect();
        rec.log(
            at(root, "camera/dynamic/depth"),
            &rerun::DepthImage::from_gray16(depth, [dcam.width, dcam.height])
                .with_meter(uniworld_model::world::io::DEPTH_SCALE)
                .with_colormap(rerun::components::Colormap::Turbo),
        )?;
    }
    // GT waypoints projected into the current frame.
    let ego_now = meta.current_ego().pose();
    let proj: Vec<[f32; 2]> = meta
        .waypoints
        .iter()
        .filter_map(|w| cam.project_world_point(&ego_now, w.x, w.y, 0.0).map(|(u, v, _)| [u as f32, v as f32]))
        .collect();
    rec.log_static(
        at(root, "camera/context/image/waypoints/ground_truth"),
        &rerun::Points2D::new(proj).with_colors([GT_COLOR]).with_radii([3.0]),
    )?;

    // BEV map.
    let drivable: Vec<Vec<[f32; 2]>> = meta
        .map
        .polygons
        .iter()
        .filter(|p| p.kind.is_drivable_area())
        .map(|p| p.points.iter().chain(p.points.first()).map(|q| bev(q[0], q[1])).collect())
        .collect();
    rec.log_static(at(root, "bev/map/drivable_area"), &rerun::LineStrips2D::new(drivable).with_colors([[150, 150, 160]]))?;
    let lines: Vec<Vec<[f32; 2]>> = meta.map.lane_lines.iter().map(|l| l.points.iter().map(|q| bev(q[0], q[1])).collect()).collect();
    rec.log_static(at(root, "bev/map/lane_lines"), &rerun::LineStrips2D::new(lines).with_colors([[230, 230, 200]]).with_radii([0.08]))?;
    let route: Vec<[f32; 2]> = meta.map.route_centerline.iter().map(|p| bev(p.x, p.y)).collect();
    rec.log_static(at(root, "bev/map/route"), &rerun::LineStrips2D::new([route]).with_colors([[90, 140, 220]]).with_radii([0.1]))?;
    let gt: Vec<[f32; 2]> = meta.waypoints.iter().map(|w| bev(w.x, w.y)).collect();
    rec.log_static(at(root, "bev/waypoints/ground_truth"), &rerun::Points2D::new(gt).with_colors([GT_COLOR]).with_radii([0.5]))?;
    // Agents and ego over time (10 Hz, t-1.9 .. t+4.0).
    let kinds = meta.agent_kinds();
    for i in 0..meta.frame_times.len() {
        set_sim_time(rec, meta.frame_times[i]);
        // One entity per kind present (toggleable); states where an agent is not observed are
        // not drawn, and a kind with none observed logs an empty set so its boxes disappear.
        for &kind in &kinds {
            let strips: Vec<Vec<[f32; 2]>> = meta
                .agents
                .iter()
                .filter(|a| a.kind == kind && a.states[i].valid)
                .map(|a| {
                    let st = &a.states[i];
                    box_strip(&Pose2::new(st.x, st.y, st.heading), a.length, a.width)
                })
                .collect();
            let mut boxes = rerun::LineStrips2D::new(strips).with_colors([agent_color(kind)]);
            if !matches!(kind, AgentKind::Vehicle | AgentKind::ParkedVehicle) {
                boxes = boxes.with_labels([kind.name()]).with_show_labels(false);
            }
            rec.log(at(root, &format!("bev/agents/{}", kind.name())), &boxes)?;
        }
        let e = meta.ego_states[i].pose().compose(&Pose2::new(ego_dims::REAR_AXLE_TO_CENTER, 0.0, 0.0));
        rec.log(
            at(root, "bev/ego"),
            &rerun::LineStrips2D::new([box_strip(&e, ego_dims::LENGTH, ego_dims::WIDTH)]).with_colors([[255, 255, 255]]),
        )?;
    }
    super::mask::log_mask(rec, root, &s.segments, s.prefix_len)?;
    super::bev::log_ego_view(rec, root, &s.scene.meta)?;
    if !root.is_empty() {
        super::bev::log_compare_legend(rec, root, s.branch)?;
    }
    rec.log_static(at(root, "metrics/waypoint_l2"), &rerun::SeriesLines::new().with_names(["waypoint L2 to GT (m)"]))?;
    rec.log_static(at(root, "metrics/frame_psnr"), &rerun::SeriesLines::new().with_names(["predicted frame PSNR vs GT (dB)"]))?;
    rec.log_static(at(root, "metrics/codes_changed"), &rerun::SeriesLines::new().with_names(["fraction of codes changed"]))?;
    rec.set_time_sequence("step", 0);
    set_sim_time(rec, 0.0);
    let (rows, cols) = s.dynamic_grid;
    rec.log(
        at(root, "prediction/codes"),
        &rerun::EncodedImage::from_file_contents(png(&code_grid_image(&s.current_codes, &vec![false; rows * cols], rows, cols, 24))?)
            .with_media_type(rerun::MediaType::PNG),
    )?;
    rec.log(
        at(root, "log"),
        &rerun::TextLog::new("step 0: prefill over the prompt, history and the current frame").with_level(rerun::TextLogLevel::INFO),
    )?;
    Ok(())
}

fn log_step(rec: &RecordingStream, s: &StepRecord, branch: &mut BranchState) -> Result<()> {
    let root = branch.setup.root.as_str();
    let dynamic_grid = branch.setup.dynamic_grid;
    let scene = &branch.setup.scene;
    let (pred_path, pred_px) = (&mut branch.pred_path, &mut branch.pred_px);
    let k = s.out.step;
    rec.set_time_sequence("step", k as i64);
    set_sim_time(rec, s.out.frame_tenths as f64 / 10.0);
    rec.log(
        at(root, "prediction/frame"),
        &rerun::EncodedImage::from_file_contents(jpeg(&s.predicted)?).with_media_type(rerun::MediaType::JPEG),
    )?;
    rec.log(
        at(root, "prediction/ground_truth"),
        &rerun::EncodedImage::from_file_contents(jpeg(&s.ground_truth)?).with_media_type(rerun::MediaType::JPEG),
    )?;
    let (rows, cols) = dynamic_grid;
    super::heatmaps::log_uncertainty(rec, root, s, dynamic_grid)?;
    super::heatmaps::log_attention_maps(rec, root, s, (scene.meta.camera.width, scene.meta.camera.height), &branch.slot_frame)?;
    rec.log(
        at(root, "prediction/codes"),
        &rerun::EncodedImage::from_file_contents(png(&code_grid_image(&s.codes, &s.changed, rows, cols, 24))?)
            .with_media_type(rerun::MediaType::PNG),
    )?;
    // Each time's latest prediction (scheme D predicts every time twice).
    let meta = &scene.meta;
    for (&t, w) in s.out.waypoint_tenths.iter().zip(&s.out.waypoints[0]) {
        pred_path.insert(t, bev(w[0] as f64, w[1] as f64));
        branch.pred_scene.insert(t, [w[0] as f64, w[1] as f64]);
        match meta.camera.project_world_point(&meta.ego_states[CURRENT].pose(), w[0] as f64, w[1] as f64, 0.0) {
            Some((u, v, _)) => pred_px.insert(t, [u as f32, v as f32]),
            None => pred_px.remove(&t),
        };
    }
    rec.log(
        at(root, "bev/waypoints/predicted"),
        &rerun::Points2D::new(pred_path.values().copied()).with_colors([PRED_COLOR]).with_radii([0.5]),
    )?;
    // The ego-centred view until the next step's frame time.
    let now = s.out.frame_tenths;
    super::bev::log_ego_predicted(
        rec,
        (root, branch.setup.branch),
        meta,
        &branch.pred_scene,
        now,
        if now >= 40 { now + 1 } else { now + 5 },
    )?;
    set_sim_time(rec, now as f64 / 10.0);
    rec.log(
        at(root, "camera/context/image/waypoints/predicted"),
        &rerun::Points2D::new(pred_px.values().copied()).with_colors([PRED_COLOR]).with_radii([3.0]),
    )?;
    let w = s.out.waypoint_at_frame(0);
    rec.log(at(root, "metrics/waypoint_l2"), &rerun::Scalars::single(s.l2))?;
    rec.log(at(root, "metrics/frame_psnr"), &rerun::Scalars::single(s.psnr))?;
    let frac = s.changed.iter().filter(|&&c| c).count() as f64 / s.changed.len().max(1) as f64;
    rec.log(at(root, "metrics/codes_changed"), &rerun::Scalars::single(frac))?;
    rec.log(at(root, "timing/frame_pass_ms"), &rerun::Scalars::single(s.out.frame_pass.as_secs_f64() * 1e3))?;
    rec.log(at(root, "timing/action_pass_ms"), &rerun::Scalars::single(s.out.action_pass.as_secs_f64() * 1e3))?;
    rec.log(at(root, "timing/decode_ms"), &rerun::Scalars::single(s.decode_time.as_secs_f64() * 1e3))?;
    let mean_entropy = s.out.logits.entropy.iter().sum::<f32>() / s.out.logits.entropy.len().max(1) as f32;
    rec.log(at(root, "metrics/code_entropy"), &rerun::Scalars::single(mean_entropy as f64))?;
    for (g, share) in &s.attention_groups {
        rec.log(at(root, &format!("attention/action_query/{}", g.replace(' ', "_"))), &rerun::Scalars::single(*share as f64))?;
    }
    let line = format!(
        "step {k} (t+{:.1} s): waypoint ({:.2}, {:.2}, {:.3}) vs GT ({:.2}, {:.2}), L2 {:.2} m; frame PSNR {:.1} dB, {:.0}% codes changed, entropy {:.2}; frame pass {:.1} ms, action pass {:.1} ms",
        s.out.frame_tenths as f64 / 10.0, w[0], w[1], w[2], s.gt_waypoint.x, s.gt_waypoint.y, s.l2, s.psnr, frac * 100.0, mean_entropy,
        s.out.frame_pass.as_secs_f64() * 1e3, s.out.action_pass.as_secs_f64() * 1e3
    );
    rec.log(at(root, "log"), &rerun::TextLog::new(line).with_level(rerun::TextLogLevel::INFO))?;
    Ok(())
}

/// Where the model was unsure of its predicted frame: 1 - top-1 probability of each code cell,
/// one pixel per cell (blue sure … red unsure), scaled onto the predicted frame and laid over
/// it half transparent (`prediction/frame/uncertainty`).
/// What the recorder keeps per branch between steps.
struct BranchState {
    setup: Box<Setup>,
    /// Predicted waypoints by time (tenths), BEV and projected into the camera.
    pred_path: std::collections::BTreeMap<u32, [f32; 2]>,
    pred_px: std::collections::BTreeMap<u32, [f32; 2]>,
    /// The same predictions in the scene frame (the ego-centred view is redrawn from them).
    pred_scene: std::collections::BTreeMap<u32, [f64; 2]>,
    /// The frame in the latest frame slot, which the next step's queries see: the current
    /// frame, then each step's fed frame (its prediction, or the ground truth when teacher-forced).
    slot_frame: RgbImage,
    /// The last step logged (the PDM score lands there).
    last_step: usize,
}

/// Sub-scores at the last step, and the tracker's simulated paths (model and PDM-Closed) in BEV.
fn log_pdm(
    rec: &RecordingStream,
    root: &str,
    meta: &uniworld_model::world::SceneMeta,
    last_step: usize,
    s: &uniworld_model::metrics::pdm::SceneScore,
) -> Result<()> {
    let r = s.model();
    rec.set_time_sequence("step", last_step as i64);
    set_sim_time(rec, 4.0);
    for (name, v) in [("pdms", r.score), ("nc", r.nc), ("dac", r.dac), ("ep", r.ep), ("ttc", r.ttc), ("comfort", r.comfort), ("ddc", r.ddc)]
    {
        rec.log(at(root, &format!("metrics/pdm/{name}")), &rerun::Scalars::single(v))?;
    }
    let path = |states: &[uniworld_model::metrics::pdm::state::EgoState]| states.iter().map(|e| bev(e.x, e.y)).collect::<Vec<_>>();
    rec.log(
        at(root, "bev/pdm/simulated_model"),
        &rerun::LineStrips2D::new([path(&s.simulated[1])]).with_colors([[255, 150, 130]]).with_radii([0.12]),
    )?;
    rec.log(
        at(root, "bev/pdm/pdm_closed"),
        &rerun::LineStrips2D::new([path(&s.simulated[0])]).with_colors([[200, 200, 90]]).with_radii([0.08]),
    )?;
    let scene_path = |states: &[uniworld_model::metrics::pdm::state::EgoState]| states.iter().map(|e| [e.x, e.y]).collect::<Vec<_>>();
    super::bev::log_ego_pdm(rec, root, meta, &scene_path(&s.simulated[1]), &scene_path(&s.simulated[0]))?;
    let m = &s.metrics[1];
    let step = |v: Option<usize>| v.map(|t| format!("t+{:.1} s", t as f64 * 0.1)).unwrap_or_else(|| "never".into());
    let line = format!(
        "PDM score (NAVSIM v1.1) {:.3} = NC {} x DAC {} x (5 EP {:.3} + 5 TTC {} + 2 C {}) / 12; first at-fault collision {}, first TTC violation {}; progress {:.1} m vs PDM-Closed {:.1} m",
        r.score, r.nc, r.dac, r.ep, r.ttc, r.comfort, step(m.first_at_fault_collision_step), step(m.first_ttc_violation_step), m.scores.raw_progress_m, s.metrics[0].scores.raw_progress_m
    );
    rec.log(at(root, "log"), &rerun::TextLog::new(line).with_level(rerun::TextLogLevel::INFO))?;
    Ok(())
}

fn log_divergence(rec: &RecordingStream, d: &Divergence) -> Result<()> {
    rec.set_time_sequence("step", d.step as i64);
    set_sim_time(rec, d.tenths as f64 / 10.0);
    rec.log("compare/waypoint_distance", &rerun::Scalars::single(d.waypoint_distance))?;
    rec.log("compare/codes_differ", &rerun::Scalars::single(d.codes_differ))?;
    Ok(())
}

/// Consumes messages until `Finished` or the sender hangs up. Returns steps recorded.
pub fn run(rec: &RecordingStream, rx: Receiver<RecordMsg>) -> Result<usize> {
    let mut branches: Vec<BranchState> = Vec::new();
    let mut steps = 0;
    for msg in rx {
        match msg {
            RecordMsg::Setup(s) => {
                log_setup(rec, &s)?;
                if s.branch == 1 {
                    rec.log_static(
                        "compare/waypoint_distance",
                        &rerun::SeriesLines::new().with_names(["distance between the branches' waypoints (m)"]),
                    )?;
                    rec.log_static(
                        "compare/codes_differ",
                        &rerun::SeriesLines::new().with_names(["fraction of predicted codes that differ"]),
                    )?;
                }
                let current = s.dynamic_frames.get(s.scene.meta.current_frame).map(|f| f.rgb.clone());
                let slot_frame = current.ok_or_else(|| anyhow::anyhow!("branch {}: no dynamic frame at the current time", s.branch))?;
                branches.push(BranchState {
                    setup: s,
                    pred_path: Default::default(),
                    pred_px: Default::default(),
                    pred_scene: Default::default(),
                    slot_frame,
                    last_step: 0,
                });
            }
            RecordMsg::Step { branch, record } => {
                let st = branches.get_mut(branch).ok_or_else(|| anyhow::anyhow!("step for branch {branch} before its setup"))?;
                log_step(rec, &record, st)?;
                st.last_step = record.out.step;
                st.slot_frame =
                    if record.out.fed_frame_ids.as_ref() == Some(&record.out.frame_ids) { record.predicted } else { record.ground_truth };
                steps += 1;
            }
            RecordMsg::Divergence(d) => log_divergence(rec, &d)?,
            RecordMsg::Phases { branch, phases } => {
                let st = branches.get(branch).ok_or_else(|| anyhow::anyhow!("phases for branch {branch} before its setup"))?;
                for (state, t) in phases {
                    rec.set_duration_secs("wall_time", t);
                    rec.log(at(&st.setup.root, "timing/phase"), &rerun::StateChange::single(state))?;
                }
                rec.disable_timeline("wall_time");
            }
            RecordMsg::Pdm { branch, score } => {
                let st = branches.get(branch).ok_or_else(|| anyhow::anyhow!("PDM score for branch {branch} before its setup"))?;
                log_pdm(rec, &st.setup.root, &st.setup.scene.meta, st.last_step, &score)?;
            }
            RecordMsg::Finished { note } => {
                for b in &branches {
                    rec.log(at(&b.setup.root, "log"), &rerun::TextLog::new(note.clone()).with_level(rerun::TextLogLevel::INFO))?;
                }
                break;
            }
        }
    }
    Ok(steps)
}
