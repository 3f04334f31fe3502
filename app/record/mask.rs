//! The attention mask as pictures: the whole sequence (overview), and the generated part from
//! the current frame slot on at a scale where every frame slot and action group shows, each
//! with a legend of segment groups instead of labels that would pile up.

use super::common::{at, png};
use anyhow::Result;
use image::RgbImage;
use rerun::RecordingStream;
use uniworld_model::pipeline::runner::{segment_group, GROUPS};
use uniworld_model::vla::mask::{AllowedMask, MaskVariant};
use uniworld_model::vla::sequence::{Segment, SegmentKind};

/// Tint of each segment group (GROUPS order) where attention is allowed.
const TINTS: [[u8; 3]; 8] =
    [[200, 200, 200], [110, 170, 230], [90, 120, 220], [240, 200, 80], [190, 190, 150], [120, 220, 160], [230, 120, 100], [220, 120, 220]];
const BLOCKED: [u8; 3] = [18, 18, 24];

/// Rows and columns `from..n` of the mask as a picture `px` wide: allowed cells tinted by the
/// row's segment group.
fn picture(mask: &AllowedMask, group_of: &[usize], from: usize, px: usize) -> RgbImage {
    let span = mask.len - from;
    RgbImage::from_fn(px as u32, px as u32, |x, y| {
        let (r, c) = (from + y as usize * span / px, from + x as usize * span / px);
        image::Rgb(if mask.allowed[r * mask.len + c] { TINTS[group_of[r]] } else { BLOCKED })
    })
}

/// The legend under a `size`-pixel picture: one labelled dot per group present, down the
/// middle (Rerun centres a point's label on it), spaced for the picture shown ~0.4x.
fn legend(present: &[usize], size: f32) -> rerun::Points2D {
    let pts: Vec<[f32; 2]> = (0..present.len()).map(|j| [size / 2.0, size + 24.0 + 0.07 * size * j as f32]).collect();
    rerun::Points2D::new(pts)
        .with_colors(present.iter().map(|&g| TINTS[g]))
        .with_radii([7.0])
        .with_labels(present.iter().map(|&g| GROUPS[g]))
        .with_show_labels(true)
}

/// Logs `attention/mask` (overview), `attention/mask_detail` (the generated part) and their
/// segment outlines and legends.
pub fn log_mask(rec: &RecordingStream, root: &str, segments: &[Segment], prefix_len: usize) -> Result<()> {
    let mask = AllowedMask::build(segments, MaskVariant::Inference { prefix_len });
    let n = mask.len;
    let mut group_of = vec![0usize; n];
    let mut present = Vec::new();
    for s in segments {
        let g = GROUPS.iter().position(|&g| g == segment_group(s, prefix_len)).unwrap_or(0);
        group_of[s.start..s.end()].iter_mut().for_each(|k| *k = g);
        if !present.contains(&g) {
            present.push(g);
        }
    }
    present.sort_unstable();

    let overview_px = n.min(512);
    let img = picture(&mask, &group_of, 0, overview_px);
    rec.log_static(
        at(root, "attention/mask"),
        &rerun::EncodedImage::from_file_contents(png(&img)?).with_media_type(rerun::MediaType::PNG),
    )?;
    rec.log_static(at(root, "attention/mask/legend"), &legend(&present, overview_px as f32))?;

    // The generated part: from the current frame slot (the last slot of the prefix) to the end.
    let from =
        segments.iter().rfind(|s| s.kind == SegmentKind::FrameSlot && s.end() <= prefix_len).map_or(prefix_len.min(n - 1), |s| s.start);
    let span = n - from;
    let scale = (640 / span.max(1)).max(1);
    let px = span * scale;
    let detail = picture(&mask, &group_of, from, px);
    rec.log_static(
        at(root, "attention/mask_detail"),
        &rerun::EncodedImage::from_file_contents(png(&detail)?).with_media_type(rerun::MediaType::PNG),
    )?;
    // Outline every generated segment on the diagonal; frame slots are labelled on one row above
    // the picture and action groups on a second, so short groups' labels do not collide.
    let generated: Vec<&Segment> = segments.iter().filter(|s| s.start >= from).collect();
    let k = |s: &Segment| (s.start - from) as f32 * scale as f32;
    let (centers, halves): (Vec<[f32; 2]>, Vec<[f32; 2]>) = generated
        .iter()
        .map(|s| {
            let (a, b) = (k(s), k(s) + (s.len * scale) as f32);
            ([(a + b) / 2.0, (a + b) / 2.0], [(b - a) / 2.0, (b - a) / 2.0])
        })
        .unzip();
    rec.log_static(
        at(root, "attention/mask_detail/segments"),
        &rerun::Boxes2D::from_centers_and_half_sizes(centers, halves).with_colors([[255, 255, 255]]).with_radii([0.5]),
    )?;
    let (mut frames, mut actions) = (0, 0);
    let (label_pts, labels): (Vec<[f32; 2]>, Vec<String>) = generated
        .iter()
        .map(|s| {
            let x = k(s) + (s.len * scale) as f32 / 2.0;
            if s.kind == SegmentKind::ActionGroup {
                actions += 1;
                ([x, -30.0], format!("a{actions}"))
            } else {
                frames += 1;
                ([x, -12.0], if s.end() <= prefix_len { "now".to_string() } else { format!("f{}", frames - 1) })
            }
        })
        .unzip();
    rec.log_static(
        at(root, "attention/mask_detail/labels"),
        &rerun::Points2D::new(label_pts).with_radii([1.0]).with_colors([[255, 255, 255]]).with_labels(labels).with_show_labels(true),
    )?;
    rec.log_static(at(root, "attention/mask_detail/legend"), &legend(&present, px as f32))?;
    Ok(())
}
