//! A synthetic driving scene: what the model consumes (frames, depth, ego status) and the
//! ground truth the metrics need (trajectory, agents, map), deterministic from a seed.

use super::camera::CameraModel;
use super::geometry::Pose2;
use super::render::{render_frame, RenderedFrame, SolidBox, MAX_RANGE};
use super::road::{LaneLine, Maneuver, MapPolygon, RoadMap, SIDEWALK};
use super::traffic::{self, AgentTrack, EgoState, CURRENT, N_STATES};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Version of the on-disk scene format (`scene.json`) this build writes. v2 adds agent kinds
/// beyond vehicles, per-state `valid` flags, car-park polygons, NAVSIM's cached PDM-Closed
/// trajectory, `provenance.json` and native dynamic frames; every v1 file is a valid v2 file
/// but for its version number, so both are read.
pub const FORMAT_VERSION: u32 = 2;
/// The scene format versions the reader accepts.
pub const READ_VERSIONS: [u32; 2] = [1, 2];
/// Poses of a PDM-Closed trajectory: t+0.0 … t+4.0 at 10 Hz.
pub const PDM_CLOSED_POSES: usize = 41;
/// History frames t-1.9 ... t (10 Hz); the last is the current frame.
pub const HISTORY_FRAMES: usize = 20;
/// Future frames t+0.1 ... t+4.0 (10 Hz), ground truth only.
pub const FUTURE_FRAMES: usize = 40;
pub const FRAME_COUNT: usize = HISTORY_FRAMES + FUTURE_FRAMES;
/// Waypoints at 2 Hz, t+0.5 ... t+4.0.
pub const WAYPOINTS: usize = 8;
pub const CONTEXT_SIZE: (u32, u32) = (448, 256);
pub const DYNAMIC_SIZE: (u32, u32) = (224, 128);

/// Driving command, NAVSIM one-hot order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Command {
    Left,
    Straight,
    Right,
    Unknown,
}

impl Command {
    pub fn one_hot(self) -> [f32; 4] {
        let mut v = [0.0; 4];
        v[self as usize] = 1.0;
        v
    }
    pub fn from_index(i: usize) -> Option<Command> {
        [Command::Left, Command::Straight, Command::Right, Command::Unknown].get(i).copied()
    }
    pub fn name(self) -> &'static str {
        match self {
            Command::Left => "left",
            Command::Straight => "straight",
            Command::Right => "right",
            Command::Unknown => "unknown",
        }
    }
}

/// Ego status at t, as NAVSIM's EgoStatus: body-frame velocity and acceleration, command.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EgoStatus {
    pub velocity: [f64; 2],
    pub acceleration: [f64; 2],
    pub driving_command: Command,
}

impl EgoStatus {
    /// Where `feature` holds the kinematics (velocity, then acceleration).
    pub const KINEMATICS: std::ops::Range<usize> = 0..4;

    /// `feature` with the kinematics read as 0 and the command kept: the ego status a model
    /// sees under ego-status dropout and the `no-kinematics` counterfactual.
    pub fn without_kinematics(mut feature: [f32; 8]) -> [f32; 8] {
        feature[Self::KINEMATICS].fill(0.0);
        feature
    }

    /// The upstream ego feature [vx, vy, ax, ay, cmd0..cmd3].
    pub fn feature(&self) -> [f32; 8] {
        let c = self.driving_command.one_hot();
        [self.velocity[0] as f32, self.velocity[1] as f32, self.acceleration[0] as f32, self.acceleration[1] as f32, c[0], c[1], c[2], c[3]]
    }
}

/// Map data in the scene frame (the ego rear axle at t is the origin, heading 0).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct MapData {
    pub polygons: Vec<MapPolygon>,
    pub lane_lines: Vec<LaneLine>,
    pub route_centerline: Vec<Pose2>,
    pub route_lane_ids: Vec<String>,
    pub speed_limit: f64,
}

/// Everything of a scene but its images: the content of `scene.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SceneMeta {
    pub format_version: u32,
    pub name: String,
    pub seed: Option<u64>,
    pub frame_rate_hz: f64,
    /// Time of each stored frame relative to t (s): -1.9 ... +4.0.
    pub frame_times: Vec<f64>,
    pub current_frame: usize,
    /// Intrinsics at the stored (contextual) resolution and the mount on the ego.
    pub camera: CameraModel,
    /// Ego rear-axle states at 10 Hz from t-1.9 to t+5.0 (70), scene frame.
    pub ego_states: Vec<EgoState>,
    pub ego_status: EgoStatus,
    /// Ground-truth future poses t+0.1 ... t+4.0 (40), rear-axle frame at t.
    pub future_trajectory: Vec<Pose2>,
    /// The 8 NAVSIM waypoints t+0.5 ... t+4.0 (x forward, y left, heading), rear-axle frame at t.
    pub waypoints: Vec<Pose2>,
    /// What the route does (generator's own label; the command follows NAVSIM's rule).
    pub maneuver: Maneuver,
    /// Agent boxes at the times of `ego_states`.
    pub agents: Vec<AgentTrack>,
    pub map: MapData,
    /// NAVSIM's cached PDM-Closed trajectory (v2, optional): 41 rear-axle poses t+0.0 … t+4.0
    /// at 10 Hz in the scene frame. When present, the scorer normalises EP against it instead
    /// of running its own PDM-Closed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pdm_closed_trajectory: Option<Vec<Pose2>>,
}

impl SceneMeta {
    /// The agent kinds present, in order of first appearance.
    pub fn agent_kinds(&self) -> Vec<super::traffic::AgentKind> {
        let mut kinds = Vec::new();
        for a in &self.agents {
            if !kinds.contains(&a.kind) {
                kinds.push(a.kind);
            }
        }
        kinds
    }
    pub fn current_ego(&self) -> &EgoState {
        &self.ego_states[self.current_frame]
    }
    pub fn dynamic_camera(&self) -> CameraModel {
        self.camera.scaled(DYNAMIC_SIZE.0, DYNAMIC_SIZE.1)
    }
}

/// A scene with its frames in memory.
#[derive(Debug, Clone)]
pub struct Scene {
    pub meta: SceneMeta,
    /// Contextual-resolution frames (256x448) with depth, one per `frame_times` entry.
    pub frames: Vec<RenderedFrame>,
    /// Native dynamic-resolution frames (224x128), one per frame or none: an exporter that
    /// resized the camera image straight to 224x128 (as upstream does) stores them, so they are
    /// not resampled a second time from the 448x256 frame.
    pub native_dynamic: Vec<RgbImage>,
    /// `provenance.json`, when the scene has one: where each frame came from.
    pub provenance: Option<super::provenance::Provenance>,
}

impl Scene {
    /// A scene of frames only (no native dynamic frames, no provenance).
    pub fn new(meta: SceneMeta, frames: Vec<RenderedFrame>) -> Scene {
        Scene { meta, frames, native_dynamic: Vec::new(), provenance: None }
    }

    /// Frame `i` at the dynamic resolution: the native frame when stored, else a bicubic resize
    /// (as upstream preprocessing does). Depth, when present, is always resized.
    pub fn dynamic_frame(&self, i: usize) -> RenderedFrame {
        match self.native_dynamic.get(i) {
            Some(rgb) => {
                let depth = if self.frames[i].depth.is_empty() {
                    Vec::new()
                } else {
                    resize_frame(&self.frames[i], DYNAMIC_SIZE.0, DYNAMIC_SIZE.1).depth
                };
                RenderedFrame { rgb: rgb.clone(), depth }
            }
            None => resize_frame(&self.frames[i], DYNAMIC_SIZE.0, DYNAMIC_SIZE.1),
        }
    }
}

/// Bicubic resize of RGB and depth (sky is treated as MAX_RANGE while filtering, then restored).
pub fn resize_frame(f: &RenderedFrame, w: u32, h: u32) -> RenderedFrame {
    use image::imageops::{resize, FilterType};
    let rgb = resize(&f.rgb, w, h, FilterType::CatmullRom);
    let (sw, sh) = f.rgb.dimensions();
    if f.depth.is_empty() {
        return RenderedFrame { rgb, depth: Vec::new() };
    }
    // `image` clamps float pixels to [0, 1] while filtering: resize depth / MAX_RANGE.
    let range = MAX_RANGE as f32;
    let d: image::ImageBuffer<image::Luma<f32>, Vec<f32>> =
        image::ImageBuffer::from_fn(sw, sh, |x, y| image::Luma([f.depth[(y * sw + x) as usize].min(range) / range]));
    let dr = resize(&d, w, h, FilterType::CatmullRom);
    let depth = dr.pixels().map(|p| if p.0[0] >= 1.0 - 1e-5 { f32::INFINITY } else { (p.0[0] * range).max(0.01) }).collect();
    RenderedFrame { rgb, depth }
}

/// The generator's full state for one seed: map, traffic and renderable objects.
pub struct SyntheticScene {
    pub meta: SceneMeta,
    pub map: RoadMap,
    /// Scene-frame transform: map frame -> scene frame is `origin⁻¹`.
    pub origin: Pose2,
    ego_map_frame: Vec<EgoState>,
    agents_map_frame: Vec<AgentTrack>,
    buildings: Vec<SolidBox>,
}

const VEHICLE_COLORS: [[u8; 3]; 8] =
    [[200, 40, 40], [230, 230, 235], [30, 60, 160], [40, 40, 45], [150, 150, 155], [200, 160, 30], [40, 120, 70], [120, 30, 90]];

impl SyntheticScene {
    pub fn new(seed: u64) -> SyntheticScene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let map = RoadMap::generate(&mut rng);
        let traffic = traffic::simulate(&map, &mut rng);
        let buildings = place_buildings(&map, &mut rng);
        let origin = traffic.ego[CURRENT].pose();
        let to_scene = |p: &Pose2| origin.relative(p);

        let ego_states: Vec<EgoState> = traffic
            .ego
            .iter()
            .map(|e| {
                let p = to_scene(&e.pose());
                EgoState { x: p.x, y: p.y, heading: p.heading, ..*e }
            })
            .collect();
        let agents: Vec<AgentTrack> = traffic
            .agents
            .iter()
            .map(|a| AgentTrack {
                states: a
                    .states
                    .iter()
                    .map(|s| {
                        let p = to_scene(&Pose2::new(s.x, s.y, s.heading));
                        let (sn, cs) = origin.heading.sin_cos();
                        traffic::AgentState {
                            x: p.x,
                            y: p.y,
                            heading: p.heading,
                            vx: cs * s.vx + sn * s.vy,
                            vy: -sn * s.vx + cs * s.vy,
                            ..*s
                        }
                    })
                    .collect(),
                ..a.clone()
            })
            .collect();
        let now = ego_states[CURRENT];
        let future_trajectory: Vec<Pose2> = (1..=FUTURE_FRAMES).map(|k| ego_states[CURRENT + k].pose()).collect();
        let waypoints: Vec<Pose2> = (1..=WAYPOINTS).map(|k| future_trajectory[5 * k - 1]).collect();

        let route: Vec<Pose2> = map.route.points.iter().map(to_scene).collect();
        let command = navsim_command(&route);
        let (polygons, route_lane_ids) = map.polygons();
        let polygons = polygons
            .into_iter()
            .map(|p| MapPolygon { points: p.points.iter().map(|q| xy(to_scene(&Pose2::new(q[0], q[1], 0.0)))).collect(), ..p })
            .collect();
        let lane_lines = map
            .lane_lines()
            .into_iter()
            .map(|l| LaneLine { points: l.points.iter().map(|q| xy(to_scene(&Pose2::new(q[0], q[1], 0.0)))).collect(), ..l })
            .collect();
        let frame_times = (0..FRAME_COUNT).map(|i| round3((i as f64 - CURRENT as f64) * traffic::DT)).collect();
        let meta = SceneMeta {
            format_version: FORMAT_VERSION,
            name: format!("synth_{seed:06}"),
            seed: Some(seed),
            frame_rate_hz: 10.0,
            frame_times,
            current_frame: CURRENT,
            camera: CameraModel::front(CONTEXT_SIZE.0, CONTEXT_SIZE.1),
            ego_status: EgoStatus { velocity: [now.vx, now.vy], acceleration: [now.ax, now.ay], driving_command: command },
            ego_states,
            future_trajectory,
            waypoints,
            maneuver: map.maneuver,
            agents,
            map: MapData { polygons, lane_lines, route_centerline: route, route_lane_ids, speed_limit: 15.0 },
            pdm_closed_trajectory: None,
        };
        debug_assert_eq!(meta.ego_states.len(), N_STATES);
        SyntheticScene { meta, map, origin, ego_map_frame: traffic.ego, agents_map_frame: traffic.agents, buildings }
    }

    /// Boxes to draw at simulated state `i`: agents then buildings (map frame).
    pub fn boxes_at(&self, i: usize) -> Vec<SolidBox> {
        let mut out: Vec<SolidBox> = self
            .agents_map_frame
            .iter()
            .enumerate()
            .map(|(k, a)| {
                let s = &a.states[i];
                SolidBox {
                    center: Pose2::new(s.x, s.y, s.heading),
                    length: a.length,
                    width: a.width,
                    height: a.height,
                    color: VEHICLE_COLORS[k % VEHICLE_COLORS.len()],
                }
            })
            .collect();
        out.extend_from_slice(&self.buildings);
        out
    }

    /// Renders stored frame `i` (0 = t-1.9) at the contextual resolution.
    pub fn render(&self, i: usize) -> RenderedFrame {
        render_frame(&self.map, &self.boxes_at(i), &self.meta.camera, &self.ego_map_frame[i].pose())
    }

    pub fn render_with(&self, i: usize, camera: &CameraModel) -> RenderedFrame {
        render_frame(&self.map, &self.boxes_at(i), camera, &self.ego_map_frame[i].pose())
    }

    /// All frames rendered, as a [`Scene`].
    pub fn into_scene(self) -> Scene {
        let frames = (0..FRAME_COUNT).map(|i| self.render(i)).collect();
        Scene::new(self.meta, frames)
    }
}

/// Generates and renders the scene of `seed`.
pub fn generate(seed: u64) -> Scene {
    SyntheticScene::new(seed).into_scene()
}

fn xy(p: Pose2) -> [f64; 2] {
    [p.x, p.y]
}

fn round3(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0
}

/// NAVSIM/OpenScene's command rule: project the ego (origin) onto the route, look 20 m further,
/// and read the lateral offset of that point in the local route frame: >= 2 m left, <= -2 m right.
pub fn navsim_command(route: &[Pose2]) -> Command {
    if route.len() < 2 {
        return Command::Unknown;
    }
    let path = super::geometry::Path::new(route.to_vec());
    let here = path.project(0.0, 0.0);
    let at = path.sample(here.s);
    let target = path.sample(here.s + 20.0);
    let lateral = at.relative(&target).y;
    if lateral >= 2.0 {
        Command::Left
    } else if lateral <= -2.0 {
        Command::Right
    } else {
        Command::Straight
    }
}

/// Buildings beyond the sidewalks of the main road, clear of every paved surface.
fn place_buildings(map: &RoadMap, rng: &mut impl Rng) -> Vec<SolidBox> {
    let main = &map.strips[0];
    let (r, l) = main.half_widths();
    let mut out = Vec::new();
    let palette = [[176u8, 160, 140], [150, 140, 135], [190, 180, 160], [120, 110, 105], [160, 120, 100]];
    for side in [-1.0f64, 1.0] {
        let mut s = rng.random_range(0.0..20.0);
        while s < main.centerline.length() {
            let length = rng.random_range(8.0..22.0);
            let depth = rng.random_range(8.0..16.0);
            let height = rng.random_range(5.0..18.0);
            let setback = rng.random_range(2.0..8.0);
            let lateral = side * ((if side < 0.0 { r } else { l }) + SIDEWALK + setback + depth / 2.0);
            let p = main.centerline.sample(s + length / 2.0);
            let center = p.compose(&Pose2::new(0.0, lateral, 0.0));
            let clear = center
                .box_corners(0.0, length + 4.0, depth + 4.0)
                .iter()
                .chain(std::iter::once(&(center.x, center.y)))
                .all(|&(x, y)| !map.is_drivable(x, y))
                && map.junction_frame.is_none_or(|f| ((f.x - center.x).powi(2) + (f.y - center.y).powi(2)).sqrt() > 25.0 + length);
            if clear && rng.random_bool(0.75) {
                out.push(SolidBox { center, length, width: depth, height, color: palette[rng.random_range(0..palette.len())] });
            }
            s += length + rng.random_range(2.0..12.0);
        }
    }
    out
}

/// An RGB image of a depth map (turbo-like ramp, near = warm), for contact sheets.
pub fn colorize_depth(depth: &[f32], w: u32, h: u32, max_m: f32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let d = depth[(y * w + x) as usize];
        if !d.is_finite() {
            return image::Rgb([20, 20, 30]);
        }
        let t = (d / max_m).clamp(0.0, 1.0).sqrt();
        let r = (255.0 * (1.0 - t).powf(0.8)) as u8;
        let g = (255.0 * (1.0 - (2.0 * t - 1.0).abs())) as u8;
        let b = (255.0 * t) as u8;
        image::Rgb([r, g, b])
    })
}
