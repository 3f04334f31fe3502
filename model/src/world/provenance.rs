//! `provenance.json` (scene format v2, optional): where a real scene's frames and states came
//! from — source tokens, each frame's actual timestamp and its offset from the wanted time,
//! what was interpolated, what is degraded. Written by `scripts/navsim_export.py` (and the depth
//! model by `scripts/depth_da3.py`); read so the recording can say how far to trust a frame.

use serde::{Deserialize, Serialize};

/// The largest offset between a frame's wanted and actual time the reader accepts (ms): the
/// exporter refuses more than 50 ms unless told, and a 2 Hz frame held to 10 Hz is at most
/// 450 ms old.
pub const MAX_FRAME_OFFSET_MS: f64 = 1000.0;

/// Where one stored frame came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameSource {
    /// Frame index, 0 (t-1.9) … 59 (t+4.0).
    pub index: usize,
    /// The time the frame stands for and the camera image's own timestamp (µs).
    pub wanted_us: i64,
    pub actual_us: i64,
    /// actual − wanted, in milliseconds.
    pub offset_ms: f64,
    /// The image's token (the JPEG's file stem), when known.
    #[serde(default)]
    pub image_token: Option<String>,
    /// `nuplan_10hz` (the nuPlan CAM_F0 blob nearest in time) or `navsim_2hz_held` (the
    /// latest 2 Hz keyframe image, held).
    pub source: String,
}

/// The parsed `provenance.json`. Unknown keys are kept in `extra` (and shown as they are).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// What produced the scene, e.g. `navsim_export.py 1` or `uniworld synth`.
    pub exporter: String,
    /// NAVSIM scene token (the current keyframe's lidar_pc token) and its log.
    #[serde(default)]
    pub token: Option<String>,
    #[serde(default)]
    pub log_name: Option<String>,
    #[serde(default)]
    pub map_location: Option<String>,
    /// Named degradations (e.g. `camera_2hz_held`); empty when the scene is as upstream reads it.
    #[serde(default)]
    pub degraded: Vec<String>,
    /// What was interpolated or held, in words, one entry per quantity.
    #[serde(default)]
    pub interpolated: Vec<String>,
    /// One entry per stored frame, or none.
    #[serde(default)]
    pub frames: Vec<FrameSource>,
    /// The depth model that wrote `frames/depth_NN.png`, when depth was computed offline.
    #[serde(default)]
    pub depth_model: Option<String>,
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

impl Provenance {
    /// The largest |offset| of any frame (ms), if frames are listed.
    pub fn max_frame_offset_ms(&self) -> Option<f64> {
        self.frames.iter().map(|f| f.offset_ms.abs()).reduce(f64::max)
    }

    /// Checks what the reader relies on; the message names the field.
    pub fn validate(&self, frame_count: usize) -> Result<(), (String, String)> {
        if !self.frames.is_empty() && self.frames.len() != frame_count {
            return Err((
                "frames".into(),
                format!("has {} entries, expected {frame_count} (one per stored frame) or none", self.frames.len()),
            ));
        }
        for (i, f) in self.frames.iter().enumerate() {
            if f.index != i {
                return Err((format!("frames[{i}].index"), format!("is {}, expected {i}", f.index)));
            }
            if !(f.offset_ms.is_finite() && f.offset_ms.abs() <= MAX_FRAME_OFFSET_MS) {
                return Err((
                    format!("frames[{i}].offset_ms"),
                    format!("is {}, expected a finite number of milliseconds within ±{MAX_FRAME_OFFSET_MS}", f.offset_ms),
                ));
            }
        }
        Ok(())
    }

    /// One line for the recording's properties.
    pub fn summary(&self) -> String {
        let mut parts = vec![self.exporter.clone()];
        if let Some(t) = &self.token {
            parts.push(format!("token {t}"));
        }
        if let Some(l) = &self.log_name {
            parts.push(format!("log {l}"));
        }
        if let Some(m) = self.max_frame_offset_ms() {
            parts.push(format!("max frame offset {m:.1} ms"));
        }
        parts.push(if self.degraded.is_empty() { "not degraded".into() } else { format!("DEGRADED: {}", self.degraded.join(", ")) });
        if let Some(d) = &self.depth_model {
            parts.push(format!("depth {d}"));
        }
        parts.join("; ")
    }
}
