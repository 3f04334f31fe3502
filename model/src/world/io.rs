//! On-disk scene format: a folder per scene.
//!
//! ```text
//! SCENE/scene.json            SceneMeta (format_version, camera, ego states, waypoints, agents, map)
//! SCENE/frames/rgb_NN.png     RGB8, 448x256, NN = 00 (t-1.9) ... 59 (t+4.0)
//! SCENE/frames/depth_NN.png   16-bit gray, same size: metres = value / 256; 65535 = no surface (sky).
//!                              Optional: the synthetic world's exact depth, or maps computed
//!                              offline (e.g. Depth Anything 3); needed only with depth on.
//! SCENE/frames/dyn_NN.png     v2, optional (all 60 or none): RGB8 224x128, the dynamic-branch
//!                              frame resized straight from the camera image.
//! SCENE/provenance.json       v2, optional: `world::provenance::Provenance`.
//! ```
//! The reader validates everything and names the file and field of the first problem.

use super::provenance::Provenance;
use super::render::RenderedFrame;
use super::scene::{
    Scene, SceneMeta, DYNAMIC_SIZE, FORMAT_VERSION, FRAME_COUNT, FUTURE_FRAMES, PDM_CLOSED_POSES, READ_VERSIONS, WAYPOINTS,
};
use super::traffic::{AgentKind, CURRENT, N_STATES};

/// The contextual frame size every scene is stored at (width x height).
pub const CAMERA_WIDTH: u32 = 448;
pub const CAMERA_HEIGHT: u32 = 256;
use image::{ImageBuffer, Luma};
use std::path::{Path, PathBuf};

/// Depth PNG scale: stored value = round(metres * DEPTH_SCALE).
pub const DEPTH_SCALE: f32 = 256.0;
/// The largest frame file read (a 448x256 RGB PNG stored uncompressed is ~350 KB).
const MAX_FRAME_BYTES: u64 = 16 << 20;

/// Stored value meaning "no surface within range".
pub const DEPTH_NONE: u16 = u16::MAX;

#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: field `{field}`: {message}")]
    Field { path: PathBuf, field: String, message: String },
    #[error("{path}: {message}")]
    Image { path: PathBuf, message: String },
    #[error(transparent)]
    File(#[from] crate::files::FileError),
}

fn field(path: &Path, field: impl Into<String>, message: impl Into<String>) -> SceneError {
    SceneError::Field { path: path.to_path_buf(), field: field.into(), message: message.into() }
}

pub fn rgb_path(dir: &Path, i: usize) -> PathBuf {
    dir.join("frames").join(format!("rgb_{i:02}.png"))
}
pub fn depth_path(dir: &Path, i: usize) -> PathBuf {
    dir.join("frames").join(format!("depth_{i:02}.png"))
}
pub fn dynamic_path(dir: &Path, i: usize) -> PathBuf {
    dir.join("frames").join(format!("dyn_{i:02}.png"))
}
pub fn provenance_path(dir: &Path) -> PathBuf {
    dir.join("provenance.json")
}

/// Encodes a depth map as the 16-bit PNG payload.
pub fn encode_depth(depth: &[f32]) -> Vec<u16> {
    depth
        .iter()
        .map(|&d| if d.is_finite() && d * DEPTH_SCALE < DEPTH_NONE as f32 - 0.5 { (d * DEPTH_SCALE).round() as u16 } else { DEPTH_NONE })
        .collect()
}

pub fn decode_depth(v: &[u16]) -> Vec<f32> {
    v.iter().map(|&d| if d == DEPTH_NONE { f32::INFINITY } else { d as f32 / DEPTH_SCALE }).collect()
}

/// Writes a scene folder (created if missing). Files are written whole; a crash leaves at most
/// a folder the reader rejects.
pub fn write_scene(scene: &Scene, dir: &Path) -> Result<(), SceneError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| SceneError::Io { path, source }
    };
    std::fs::create_dir_all(dir.join("frames")).map_err(io(dir))?;
    for (i, f) in scene.frames.iter().enumerate() {
        let p = rgb_path(dir, i);
        f.rgb.save(&p).map_err(|e| SceneError::Image { path: p.clone(), message: e.to_string() })?;
        if f.depth.is_empty() {
            continue;
        }
        let (w, h) = f.rgb.dimensions();
        let p = depth_path(dir, i);
        let d: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(w, h, encode_depth(&f.depth)).ok_or_else(|| SceneError::Image {
            path: p.clone(),
            message: format!("depth has {} values, expected {w}x{h}", f.depth.len()),
        })?;
        d.save(&p).map_err(|e| SceneError::Image { path: p.clone(), message: e.to_string() })?;
    }
    for (i, rgb) in scene.native_dynamic.iter().enumerate() {
        let p = dynamic_path(dir, i);
        rgb.save(&p).map_err(|e| SceneError::Image { path: p.clone(), message: e.to_string() })?;
    }
    if let Some(prov) = &scene.provenance {
        let p = provenance_path(dir);
        let text = serde_json::to_string_pretty(prov).expect("provenance serialises");
        std::fs::write(&p, text).map_err(io(&p))?;
    }
    let json_path = dir.join("scene.json");
    let text = serde_json::to_string_pretty(&scene.meta).expect("scene meta serialises");
    let tmp = dir.join("scene.json.tmp");
    std::fs::write(&tmp, text).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &json_path).map_err(io(&json_path))?;
    Ok(())
}

/// Reads and validates `scene.json` only.
pub fn read_meta(dir: &Path) -> Result<SceneMeta, SceneError> {
    let path = dir.join("scene.json");
    if !dir.is_dir() {
        return Err(SceneError::Io {
            path: dir.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "scene folder not found"),
        });
    }
    let text = crate::files::read_text(&path, crate::files::MAX_SCENE_JSON, "scene.json")?;
    // Check the version before the schema, so that an old or new file says so plainly.
    let version = serde_json::from_str::<serde_json::Value>(&text)
        .map_err(|e| field(&path, "<document>", format!("not valid JSON: {e}")))?
        .get("format_version")
        .and_then(|v| v.as_u64());
    let versions = || READ_VERSIONS.map(|v| v.to_string()).join(" or ");
    match version {
        Some(v) if READ_VERSIONS.iter().any(|&r| r as u64 == v) => {}
        Some(v) => {
            return Err(field(&path, "format_version", format!("is {v}, expected {} (this build writes {FORMAT_VERSION})", versions())))
        }
        None => return Err(field(&path, "format_version", format!("missing or not an integer, expected {}", versions()))),
    }
    let de = &mut serde_json::Deserializer::from_str(&text);
    let meta: SceneMeta = serde_path_to_error::deserialize(de).map_err(|e| field(&path, e.path().to_string(), e.inner().to_string()))?;
    validate_meta(&meta, &path)?;
    Ok(meta)
}

/// Coordinates, speeds and sizes beyond this are refused: a scene spans a few hundred metres,
/// and the scorer's fits overflow on values near f64's range.
pub const MAX_ABS_VALUE: f64 = 1e5;

fn check_finite(path: &Path, name: &str, values: &[f64]) -> Result<(), SceneError> {
    match values.iter().position(|v| !v.is_finite() || v.abs() > MAX_ABS_VALUE) {
        Some(i) => {
            Err(field(path, name, format!("value {} is {}, expected a finite number of magnitude at most {MAX_ABS_VALUE:e}", i, values[i])))
        }
        None => Ok(()),
    }
}

fn validate_meta(m: &SceneMeta, path: &Path) -> Result<(), SceneError> {
    let expect_len = |name: &str, got: usize, want: usize| {
        if got != want {
            Err(field(path, name, format!("has {got} entries, expected {want}")))
        } else {
            Ok(())
        }
    };
    expect_len("waypoints", m.waypoints.len(), WAYPOINTS)?;
    expect_len("frame_times", m.frame_times.len(), FRAME_COUNT)?;
    expect_len("future_trajectory", m.future_trajectory.len(), FUTURE_FRAMES)?;
    expect_len("ego_states", m.ego_states.len(), N_STATES)?;
    if m.current_frame != CURRENT {
        return Err(field(
            path,
            "current_frame",
            format!("is {}, expected {CURRENT} (20 history frames t-1.9 .. t, then 40 future)", m.current_frame),
        ));
    }
    if m.frame_rate_hz != 10.0 {
        return Err(field(path, "frame_rate_hz", format!("is {}, expected 10 (the 10 Hz camera upstream reads)", m.frame_rate_hz)));
    }
    let c = &m.camera;
    check_finite(path, "camera", &[c.fx, c.fy, c.cx, c.cy, c.position[0], c.position[1], c.position[2]])?;
    if (c.width, c.height) != (CAMERA_WIDTH, CAMERA_HEIGHT) {
        return Err(field(
            path,
            "camera",
            format!("is {}x{}, expected {CAMERA_WIDTH}x{CAMERA_HEIGHT} (width x height, the contextual frame size; resize the frames and scale fx, fy, cx, cy)", c.width, c.height),
        ));
    }
    if c.fx <= 0.0 || c.fy <= 0.0 {
        return Err(field(path, "camera", "fx and fy must be positive"));
    }
    check_finite(path, "frame_times", &m.frame_times)?;
    if let Some(i) = m.frame_times.windows(2).position(|w| w[1] <= w[0]) {
        return Err(field(
            path,
            format!("frame_times[{}]", i + 1),
            format!("is {}, not after frame_times[{i}] = {}", m.frame_times[i + 1], m.frame_times[i]),
        ));
    }
    for (i, p) in m.waypoints.iter().enumerate() {
        check_finite(path, &format!("waypoints[{i}]"), &[p.x, p.y, p.heading])?;
    }
    for (i, p) in m.future_trajectory.iter().enumerate() {
        check_finite(path, &format!("future_trajectory[{i}]"), &[p.x, p.y, p.heading])?;
    }
    for (i, e) in m.ego_states.iter().enumerate() {
        check_finite(path, &format!("ego_states[{i}]"), &[e.x, e.y, e.heading, e.vx, e.vy, e.ax, e.ay])?;
    }
    let s = &m.ego_status;
    check_finite(path, "ego_status", &[s.velocity[0], s.velocity[1], s.acceleration[0], s.acceleration[1]])?;
    for (ai, a) in m.agents.iter().enumerate() {
        check_finite(path, &format!("agents[{ai}]"), &[a.length, a.width, a.height])?;
        if !(a.length > 0.0 && a.width > 0.0 && a.height > 0.0) {
            return Err(field(
                path,
                format!("agents[{ai}]"),
                format!("length {}, width {}, height {}: each must be positive (metres)", a.length, a.width, a.height),
            ));
        }
        expect_len(&format!("agents[{ai}].states"), a.states.len(), m.ego_states.len())?;
        for (i, st) in a.states.iter().enumerate() {
            check_finite(path, &format!("agents[{ai}].states[{i}]"), &[st.x, st.y, st.heading, st.vx, st.vy])?;
        }
        if !a.states.iter().any(|s| s.valid) {
            return Err(field(path, format!("agents[{ai}].states"), "no state is valid: an agent must be observed at least once"));
        }
        if m.format_version < 2 && (a.states.iter().any(|s| !s.valid) || !matches!(a.kind, AgentKind::Vehicle | AgentKind::ParkedVehicle)) {
            return Err(field(
                path,
                format!("agents[{ai}]"),
                "`valid` flags and kinds other than vehicle / parked_vehicle need format_version 2",
            ));
        }
    }
    if let Some(t) = &m.pdm_closed_trajectory {
        expect_len("pdm_closed_trajectory", t.len(), PDM_CLOSED_POSES)?;
        for (i, p) in t.iter().enumerate() {
            check_finite(path, &format!("pdm_closed_trajectory[{i}]"), &[p.x, p.y, p.heading])?;
        }
    }
    for (pi, p) in m.map.polygons.iter().enumerate() {
        if p.points.len() < 3 {
            return Err(field(path, format!("map.polygons[{pi}].points"), format!("has {} points, expected at least 3", p.points.len())));
        }
        for (i, q) in p.points.iter().enumerate() {
            check_finite(path, &format!("map.polygons[{pi}].points[{i}]"), q)?;
        }
    }
    for (li, l) in m.map.lane_lines.iter().enumerate() {
        for (i, q) in l.points.iter().enumerate() {
            check_finite(path, &format!("map.lane_lines[{li}].points[{i}]"), q)?;
        }
    }
    if m.map.route_centerline.len() < 2 {
        return Err(field(
            path,
            "map.route_centerline",
            format!("has {} poses, expected at least 2 (the route the ego follows)", m.map.route_centerline.len()),
        ));
    }
    for (i, p) in m.map.route_centerline.iter().enumerate() {
        check_finite(path, &format!("map.route_centerline[{i}]"), &[p.x, p.y, p.heading])?;
    }
    if !(m.map.speed_limit.is_finite() && m.map.speed_limit > 0.0 && m.map.speed_limit < 100.0) {
        return Err(field(path, "map.speed_limit", format!("is {}, expected metres per second in (0, 100)", m.map.speed_limit)));
    }
    Ok(())
}

fn load_image(path: &Path) -> Result<image::DynamicImage, SceneError> {
    if !path.exists() {
        return Err(SceneError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "frame file missing"),
        });
    }
    // A frame is a few hundred KiB; a 448x256 PNG cannot need more than this.
    crate::files::regular_file(path)?;
    let size = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    if size > MAX_FRAME_BYTES {
        return Err(SceneError::Image {
            path: path.to_path_buf(),
            message: format!("is {size} bytes, more than a frame may have ({MAX_FRAME_BYTES})"),
        });
    }
    image::ImageReader::open(path)
        .map_err(|source| SceneError::Io { path: path.to_path_buf(), source })?
        .with_guessed_format()
        .map_err(|source| SceneError::Io { path: path.to_path_buf(), source })?
        .decode()
        .map_err(|e| SceneError::Image { path: path.to_path_buf(), message: format!("cannot decode image: {e}") })
}

/// Reads frame `i` (RGB + depth) of a scene folder and checks its size and pixel format.
pub fn read_frame(dir: &Path, meta: &SceneMeta, i: usize) -> Result<RenderedFrame, SceneError> {
    let (w, h) = (meta.camera.width, meta.camera.height);
    let p = rgb_path(dir, i);
    let img = load_image(&p)?;
    if img.color() != image::ColorType::Rgb8 {
        return Err(SceneError::Image { path: p, message: format!("pixel format is {:?}, expected 8-bit RGB", img.color()) });
    }
    if img.width() != w || img.height() != h {
        return Err(SceneError::Image {
            path: p,
            message: format!("is {}x{}, expected {w}x{h} (camera.width x camera.height)", img.width(), img.height()),
        });
    }
    let rgb = img.into_rgb8();
    let p = depth_path(dir, i);
    if !p.exists() {
        // Depth is optional: a scene without depth maps runs with depth off.
        return Ok(RenderedFrame { rgb, depth: Vec::new() });
    }
    let d = load_image(&p)?;
    if d.color() != image::ColorType::L16 {
        return Err(SceneError::Image { path: p, message: format!("pixel format is {:?}, expected 16-bit grayscale depth", d.color()) });
    }
    if d.width() != w || d.height() != h {
        return Err(SceneError::Image { path: p, message: format!("is {}x{}, expected {w}x{h}", d.width(), d.height()) });
    }
    let depth = decode_depth(d.into_luma16().as_raw());
    Ok(RenderedFrame { rgb, depth })
}

/// Reads `provenance.json` if the scene has one.
pub fn read_provenance(dir: &Path, frame_count: usize) -> Result<Option<Provenance>, SceneError> {
    let path = provenance_path(dir);
    if !path.exists() {
        return Ok(None);
    }
    let text = crate::files::read_text(&path, crate::files::MAX_SCENE_JSON, "provenance.json")?;
    let de = &mut serde_json::Deserializer::from_str(&text);
    let prov: Provenance = serde_path_to_error::deserialize(de).map_err(|e| field(&path, e.path().to_string(), e.inner().to_string()))?;
    prov.validate(frame_count).map_err(|(name, message)| field(&path, name, message))?;
    Ok(Some(prov))
}

/// Reads the native dynamic frames: all of them, or none when `dyn_00.png` is absent.
fn read_native_dynamic(dir: &Path, frame_count: usize) -> Result<Vec<image::RgbImage>, SceneError> {
    if !dynamic_path(dir, 0).exists() {
        return Ok(Vec::new());
    }
    let (w, h) = DYNAMIC_SIZE;
    (0..frame_count)
        .map(|i| {
            let p = dynamic_path(dir, i);
            let img = load_image(&p)?;
            if img.color() != image::ColorType::Rgb8 || img.width() != w || img.height() != h {
                return Err(SceneError::Image {
                    path: p,
                    message: format!(
                        "is {}x{} {:?}, expected {w}x{h} 8-bit RGB (dyn_00.png exists, so every dynamic frame must)",
                        img.width(),
                        img.height(),
                        img.color()
                    ),
                });
            }
            Ok(img.into_rgb8())
        })
        .collect()
}

/// Reads a whole scene folder, validating every file.
pub fn read_scene(dir: &Path) -> Result<Scene, SceneError> {
    let meta = read_meta(dir)?;
    let n = meta.frame_times.len();
    let frames = (0..n).map(|i| read_frame(dir, &meta, i)).collect::<Result<Vec<_>, _>>()?;
    let native_dynamic = read_native_dynamic(dir, n)?;
    let provenance = read_provenance(dir, n)?;
    Ok(Scene { meta, frames, native_dynamic, provenance })
}
