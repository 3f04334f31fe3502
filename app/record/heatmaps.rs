//! Where the action query looks, drawn over the images it looks at: its attention on the
//! latest context frame, the current frame and the imagined frame it sees, each on its token
//! grid, as a heat overlay (transparent where it does not look, hot where it does; scaled to
//! the map's own maximum, which the view's name says), beside the raw probabilities as Rerun
//! tensors (`attention/where/*`) and the whole (layer x key) attention row of the query
//! (`attention/action_query/layers`).

use super::common::{at, png};
use anyhow::Result;
use image::RgbaImage;
use rerun::RecordingStream;
use uniworld_model::pipeline::attention_maps::ImageAttention;
use uniworld_model::pipeline::runner::StepRecord;
use uniworld_model::vla::sequence::SegmentKind;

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
    let (rows, cols) = m.grid;
    let scale = [size.0 as f32 / cols as f32, size.1 as f32 / rows as f32, 1.0];
    rec.log_static(at(root, path), &rerun::Transform3D::from_scale(scale))?;
    rec.log(
        at(root, path),
        &rerun::EncodedImage::from_file_contents(png(&overlay(m))?)
            .with_media_type(rerun::MediaType::PNG)
            .with_draw_order(-5.0)
            .with_magnification_filter(rerun::components::MagnificationFilter::Nearest),
    )?;
    let t = rerun::TensorData::new(vec![rows as u64, cols as u64], rerun::TensorBuffer::F32(m.values.clone().into()));
    rec.log(at(root, &format!("attention/where/{name}")), &rerun::Tensor::new(t).with_dim_names(["row", "col"]))?;
    Ok(())
}

/// The step's maps over the images, and the query's whole attention row per layer.
pub fn log_attention_maps(
    rec: &RecordingStream,
    root: &str,
    s: &StepRecord,
    context_size: (u32, u32),
    previous_prediction: Option<&image::RgbImage>,
) -> Result<()> {
    let maps = &s.image_attention;
    let latest = |kind: SegmentKind, pick: &dyn Fn(f64) -> bool| {
        maps.iter().filter(|m| m.kind == kind && m.time.is_some_and(pick)).max_by(|a, b| a.time.partial_cmp(&b.time).expect("finite times"))
    };
    if let Some(m) = latest(SegmentKind::ContextFrame, &|_| true) {
        log_map(rec, root, "camera/context/image/attention", "latest_context_frame", m, context_size)?;
    }
    let dynamic_size = s.predicted.dimensions();
    if let Some(m) = latest(SegmentKind::FrameSlot, &|t| t.abs() < 1e-6) {
        log_map(rec, root, "camera/dynamic/image/attention", "current_frame", m, dynamic_size)?;
    }
    // The query of step k sees frame slot k: the frame imagined at the previous step, which is
    // shown again here (`attention/imagined_frame`) under its map.
    if let (Some(m), Some(seen)) = (latest(SegmentKind::FrameSlot, &|t| t > 1e-6), previous_prediction) {
        rec.log(
            at(root, "attention/imagined_frame"),
            &rerun::EncodedImage::from_file_contents(super::common::jpeg(seen)?).with_media_type(rerun::MediaType::JPEG),
        )?;
        log_map(rec, root, "attention/imagined_frame/attention", "latest_imagined_frame", m, dynamic_size)?;
    }
    if let Some(rows) = &s.out.attention {
        let keys = rows.first().map_or(0, |r| r.len());
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        let t = rerun::TensorData::new(vec![rows.len() as u64, keys as u64], rerun::TensorBuffer::F32(flat.into()));
        rec.log(at(root, "attention/action_query/layers"), &rerun::Tensor::new(t).with_dim_names(["layer", "key"]))?;
    }
    Ok(())
}
