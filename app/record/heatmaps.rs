//! Heat overlays over the images, one cell per token: where the action query and the frame pass
//! look (their attention on each image's token grid, transparent where they do not look, hot
//! where they do; scaled to the map's own maximum), the raw probabilities beside them as Rerun
//! tensors (`attention/where/{action_query,frame_pass}/*`), the action query's whole attention
//! as a (layer x head x key) tensor (`attention/action_query/heads`), the frame pass's
//! head-averaged as (layer x key) (`attention/frame_pass/layers`), and how unsure
//! the model is of each predicted code (`prediction/frame/uncertainty`).

use super::common::{at, jpeg, png};
use anyhow::Result;
use image::{RgbImage, RgbaImage};
use rerun::RecordingStream;
use uniworld_model::pipeline::attention_maps::ImageAttention;
use uniworld_model::pipeline::runner::StepRecord;
use uniworld_model::vla::captured::QueryAttention;
use uniworld_model::vla::sequence::SegmentKind;

/// Logs `cells` (one pixel per token) at `path`, stretched over the image of `size` (w, h) it
/// lies on, drawn above it with sharp cells.
fn log_cell_overlay(rec: &RecordingStream, path: &str, cells: rerun::EncodedImage, grid: (usize, usize), size: (u32, u32)) -> Result<()> {
    let (rows, cols) = grid;
    let scale = [size.0 as f32 / cols as f32, size.1 as f32 / rows as f32, 1.0];
    rec.log_static(path, &rerun::Transform3D::from_scale(scale))?;
    rec.log(
        path,
        &cells
            .with_media_type(rerun::MediaType::PNG)
            // Above the image (images draw at -10 by default).
            .with_draw_order(-5.0)
            .with_magnification_filter(rerun::components::MagnificationFilter::Nearest),
    )?;
    Ok(())
}

/// The map as an RGBA grid: alpha and heat grow with the value over the map's maximum.
fn overlay(m: &ImageAttention) -> RgbaImage {
    let max = m.values.iter().copied().fold(0.0f32, f32::max).max(1e-12);
    let (rows, cols) = m.grid;
    RgbaImage::from_fn(cols as u32, rows as u32, |x, y| {
        let v = (m.values[y as usize * cols + x as usize] / max).clamp(0.0, 1.0);
        let (r, g) = ((255.0 * (v * 2.0).min(1.0)) as u8, (255.0 * (v * 2.0 - 1.0).max(0.0)) as u8);
        image::Rgba([r, g, 30, (190.0 * v) as u8])
    })
}

/// Logs `m` as an overlay at `path` over an image of `size` (w, h), and its probabilities as a
/// tensor at `attention/where/<name>`.
fn log_map(rec: &RecordingStream, root: &str, path: &str, name: &str, m: &ImageAttention, size: (u32, u32)) -> Result<()> {
    log_cell_overlay(rec, &at(root, path), rerun::EncodedImage::from_file_contents(png(&overlay(m))?), m.grid, size)?;
    let (rows, cols) = m.grid;
    let t = rerun::TensorData::new(vec![rows as u64, cols as u64], rerun::TensorBuffer::F32(m.values.clone().into()));
    rec.log(at(root, &format!("attention/where/{name}")), &rerun::Tensor::new(t).with_dim_names(["row", "col"]))?;
    Ok(())
}

/// Probabilities as a tensor of `shape` named `dims`, in half precision (relative error
/// < 1e-3): the action query's (layer x head x key) is 16 rows of ~1.6 k keys per step at the
/// small preset, which in f32 would be a third of the demo recording.
fn log_probabilities<const N: usize>(rec: &RecordingStream, path: &str, probs: &[f32], shape: [usize; N], dims: [&str; N]) -> Result<()> {
    let halves: Vec<half::f16> = probs.iter().map(|&p| half::f16::from_f32(p)).collect();
    let t = rerun::TensorData::new(shape.map(|d| d as u64).to_vec(), rerun::TensorBuffer::F16(halves.into()));
    rec.log(path, &rerun::Tensor::new(t).with_dim_names(dims))?;
    Ok(())
}

/// The action query's attention per layer and head; the frame pass's per layer (head-averaged:
/// its heads would double the recording again, and its maps show where it looks).
fn log_query_tensors(rec: &RecordingStream, root: &str, action: Option<&QueryAttention>, frame: Option<&QueryAttention>) -> Result<()> {
    if let Some(a) = action {
        log_probabilities(rec, &at(root, "attention/action_query/heads"), &a.probs, [a.layers, a.heads, a.keys], ["layer", "head", "key"])?;
    }
    if let Some(f) = frame {
        let rows: Vec<f32> = f.layer_rows().concat();
        log_probabilities(rec, &at(root, "attention/frame_pass/layers"), &rows, [f.layers, f.keys], ["layer", "key"])?;
    }
    Ok(())
}

/// The latest visible block of `kind` whose time passes `pick`.
fn latest(maps: &[ImageAttention], kind: SegmentKind, pick: impl Fn(f64) -> bool) -> Option<&ImageAttention> {
    maps.iter().filter(|m| m.kind == kind && m.time.is_some_and(&pick)).max_by(|a, b| a.time.partial_cmp(&b.time).expect("finite times"))
}

/// The step's attention over the images and the queries' attention tensors.
/// `slot_frame` is the frame in the latest frame slot the step's queries see: the current frame
/// at step 1, then the frame fed at the previous step (imagined, or the ground truth when
/// teacher-forced); it is shown again at `attention/slot_frame` under both queries' maps.
pub fn log_attention_maps(
    rec: &RecordingStream,
    root: &str,
    s: &StepRecord,
    context_size: (u32, u32),
    slot_frame: &RgbImage,
) -> Result<()> {
    let dynamic_size = s.predicted.dimensions();
    let (action, frame) = (&s.image_attention, &s.frame_image_attention);
    if !action.is_empty() || !frame.is_empty() {
        rec.log(
            at(root, "attention/slot_frame"),
            &rerun::EncodedImage::from_file_contents(jpeg(slot_frame)?).with_media_type(rerun::MediaType::JPEG),
        )?;
    }
    if let Some(m) = latest(action, SegmentKind::ContextFrame, |_| true) {
        log_map(rec, root, "camera/context/image/attention", "action_query/context_frame", m, context_size)?;
    }
    if let Some(m) = latest(action, SegmentKind::FrameSlot, |t| t.abs() < 1e-6) {
        log_map(rec, root, "camera/dynamic/image/attention", "action_query/current_frame", m, dynamic_size)?;
    }
    if let Some(m) = latest(action, SegmentKind::FrameSlot, |_| true) {
        log_map(rec, root, "attention/slot_frame/action_query", "action_query/slot_frame", m, dynamic_size)?;
    }
    if let Some(m) = latest(frame, SegmentKind::ContextFrame, |_| true) {
        log_map(rec, root, "camera/context/image/frame_pass_attention", "frame_pass/context_frame", m, context_size)?;
    }
    if let Some(m) = latest(frame, SegmentKind::FrameSlot, |_| true) {
        log_map(rec, root, "attention/slot_frame/frame_pass", "frame_pass/slot_frame", m, dynamic_size)?;
    }
    log_query_tensors(rec, root, s.out.attention.as_ref(), s.out.frame_attention.as_ref())
}

/// `prediction/frame/uncertainty`: 1 - the top-1 probability of each predicted code, one cell
/// per code over the predicted frame (blue sure … red unsure).
pub fn log_uncertainty(rec: &RecordingStream, root: &str, s: &StepRecord, grid: (usize, usize)) -> Result<()> {
    let (rows, cols) = grid;
    let top = &s.out.logits.top_k;
    if top.len() != rows * cols || cols == 0 {
        return Ok(());
    }
    let ramp = |u: f32| -> [u8; 3] {
        let lerp = |a: [u8; 3], b: [u8; 3], t: f32| [0, 1, 2].map(|i| (a[i] as f32 + (b[i] as f32 - a[i] as f32) * t) as u8);
        if u < 0.5 {
            lerp([20, 40, 120], [240, 200, 60], u * 2.0)
        } else {
            lerp([240, 200, 60], [220, 40, 30], (u - 0.5) * 2.0)
        }
    };
    let img = RgbImage::from_fn(cols as u32, rows as u32, |x, y| {
        let p1 = top[y as usize * cols + x as usize].first().map_or(0.0, |t| t.1);
        image::Rgb(ramp((1.0 - p1).clamp(0.0, 1.0)))
    });
    let cells = rerun::EncodedImage::from_file_contents(png(&img)?).with_opacity(0.45);
    log_cell_overlay(rec, &at(root, "prediction/frame/uncertainty"), cells, grid, s.predicted.dimensions())
}
