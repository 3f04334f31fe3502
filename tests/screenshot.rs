//! The demo recording in the real Rerun viewer, rendered headless (software Vulkan): the
//! screenshot is produced, not blank, the camera panel shows an image, not an empty view, and
//! the ego-centred BEV shows predicted and ground-truth waypoints around its centre.
//! Opt-in: needs the `rerun` CLI (pip rerun-sdk==0.36.3) and Mesa's Vulkan driver; run with
//! UNIWORLD_SCREENSHOT=1 (`.ci/run` does).

use std::process::Command;
use std::time::Duration;

mod support;
use support::Watched;

#[test]
fn demo_screenshot_in_the_headless_viewer_is_not_blank() {
    if std::env::var_os("UNIWORLD_SCREENSHOT").is_none() {
        eprintln!("skipped: set UNIWORLD_SCREENSHOT=1 to render the viewer headless");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("demo.rrd");
    let png = dir.path().join("shot.png");
    assert!(Command::new(env!("CARGO_BIN_EXE_uniworld")).args(["demo", "--out"]).arg(&rrd).status().unwrap().success());
    let port = (29000 + std::process::id() % 1000).to_string();
    // A viewer that never exits must fail the test, not stall the run.
    let st = Watched::spawn(
        Command::new("rerun")
            .args(["--headless", "--bind", "127.0.0.1", "--port", &port, "--window-size", "1600x1000", "--screenshot-to"])
            .arg(&png)
            .arg(&rrd),
        Duration::from_secs(600),
    )
    .wait();
    assert!(st.success());
    let img = image::open(&png).expect("screenshot decodes").into_rgb8();
    let (w, h) = img.dimensions();
    assert!(w >= 1600 && h >= 1000, "{w}x{h}");
    let colours: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    assert!(colours.len() > 500, "screenshot looks blank: {} colours", colours.len());
    // The camera-history view (top left of the viewport, right of the side panel) must show
    // the rendered frame: many colours there, not an empty dark view.
    let (x0, y0, x1, y1) = (w * 13 / 100, h * 13 / 100, w * 29 / 100, h * 30 / 100);
    let mut panel = std::collections::HashSet::new();
    for y in y0..y1 {
        for x in x0..x1 {
            panel.insert(img.get_pixel(x, y).0);
        }
    }
    assert!(panel.len() > 200, "camera panel is empty ({} colours)", panel.len());

    // The ego-centred BEV (below the camera, left): at the default view, the predicted (red
    // #DE7061) and ground-truth (green #59a14f) waypoints are on screen around the ego at its
    // centre — counted in the middle of the panel, above the legend along its bottom edge.
    let near = |p: [u8; 3], c: [u8; 3]| p.iter().zip(c).all(|(a, b)| (*a as i32 - b as i32).abs() <= 28);
    let (mut red, mut green) = (0, 0);
    for y in h * 40 / 100..h * 66 / 100 {
        for x in w * 16 / 100..w * 36 / 100 {
            let p = img.get_pixel(x, y).0;
            red += usize::from(near(p, [0xDE, 0x70, 0x61]));
            green += usize::from(near(p, [0x59, 0xa1, 0x4f]));
        }
    }
    assert!(red > 50 && green > 50, "BEV centre: {red} red and {green} green waypoint pixels");
}
