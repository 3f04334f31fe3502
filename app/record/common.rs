//! What the recorder's parts share: entity paths under a branch root, the `sim_time`
//! timeline, image encodings and the colours every view uses.

use anyhow::Result;
use image::RgbImage;
use rerun::RecordingStream;
use uniworld_model::world::traffic::AgentKind;

pub const GT_COLOR: [u8; 3] = [0x59, 0xa1, 0x4f];
pub const PRED_COLOR: [u8; 3] = [0xDE, 0x70, 0x61];

/// The predicted-waypoint colour of branch `i` in the ego BEV: the first is the usual red, so a
/// single rollout looks the same; `compare` tells its branches apart in one picture.
pub fn branch_color(i: usize) -> [u8; 3] {
    [PRED_COLOR, [0x76, 0x6F, 0xE0], [0xE0, 0xB0, 0x40], [0x40, 0xC0, 0xD0]][i % 4]
}

/// `p` under a branch's entity root ("" = top level).
pub fn at(root: &str, p: &str) -> String {
    if root.is_empty() {
        p.to_string()
    } else {
        format!("{root}/{p}")
    }
}

/// `sim_time`: seconds relative to t (history is negative, which Rerun durations allow).
pub fn set_sim_time(rec: &RecordingStream, secs: f64) {
    rec.set_time("sim_time", rerun::TimeCell::from_duration_nanos((secs * 1e9).round() as i64));
}

/// Baseline JPEG at quality 85, 4:2:0 (jpeg-encoder: its AVX2 path encodes a 448x256 frame ~4x
/// faster than `image`'s encoder, and the recorder thread shares the cores with the model).
pub fn jpeg(img: &RgbImage) -> Result<Vec<u8>> {
    let (w, h) = (u16::try_from(img.width())?, u16::try_from(img.height())?);
    let mut buf = Vec::new();
    jpeg_encoder::Encoder::new(&mut buf, 85).encode(img.as_raw(), w, h, jpeg_encoder::ColorType::Rgb)?;
    Ok(buf)
}

pub fn png<P>(img: &image::ImageBuffer<P, Vec<P::Subpixel>>) -> Result<Vec<u8>>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
{
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)?;
    Ok(buf.into_inner())
}

/// BEV colour of an agent kind: vehicles blue, vulnerable road users orange and yellow, static
/// objects grey-violet.
pub fn agent_color(kind: AgentKind) -> [u8; 3] {
    match kind {
        AgentKind::Vehicle => [80, 160, 255],
        AgentKind::ParkedVehicle => [60, 110, 180],
        AgentKind::Pedestrian => [255, 150, 40],
        AgentKind::Bicycle => [240, 210, 60],
        AgentKind::TrafficCone | AgentKind::Barrier | AgentKind::CzoneSign | AgentKind::GenericObject => [170, 140, 200],
    }
}
