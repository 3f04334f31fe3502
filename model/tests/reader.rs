//! The scene reader rejects bad folders with an error that names the file and field.

use std::path::Path;
use uniworld_model::world::io::{read_scene, write_scene};

fn scene_dir() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    write_scene(&uniworld_model::world::generate(21), d.path()).unwrap();
    d
}

fn expect_err(dir: &Path, needles: &[&str]) {
    let e = read_scene(dir).expect_err("must be rejected").to_string();
    for n in needles {
        assert!(e.contains(n), "error `{e}` should mention `{n}`");
    }
}

fn edit_json(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("scene.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
}

#[test]
fn rejects_bad_scenes_naming_file_and_field() {
    let d = scene_dir();
    let p = d.path();
    assert!(read_scene(p).is_ok());

    std::fs::remove_file(p.join("frames/rgb_05.png")).unwrap();
    expect_err(p, &["rgb_05.png", "missing"]);

    let d = scene_dir();
    let p = d.path();
    image::RgbImage::new(100, 50).save(p.join("frames/rgb_03.png")).unwrap();
    expect_err(p, &["rgb_03.png", "100x50", "448x256"]);

    let d = scene_dir();
    let p = d.path();
    image::GrayImage::new(448, 256).save(p.join("frames/rgb_02.png")).unwrap();
    expect_err(p, &["rgb_02.png", "RGB"]);

    let d = scene_dir();
    let p = d.path();
    let bytes = std::fs::read(p.join("frames/depth_07.png")).unwrap();
    std::fs::write(p.join("frames/depth_07.png"), &bytes[..bytes.len() / 2]).unwrap();
    expect_err(p, &["depth_07.png", "decode"]);

    let d = scene_dir();
    let p = d.path();
    edit_json(p, |v| v["format_version"] = 99.into());
    expect_err(p, &["scene.json", "format_version", "99"]);

    let d = scene_dir();
    let p = d.path();
    edit_json(p, |v| {
        v["waypoints"].as_array_mut().unwrap().pop();
    });
    expect_err(p, &["scene.json", "waypoints", "7", "8"]);

    let d = scene_dir();
    let p = d.path();
    // NaN cannot be written as JSON: a writer that tried produces null, which must be caught.
    edit_json(p, |v| v["waypoints"][2]["x"] = serde_json::Value::Null);
    expect_err(p, &["scene.json", "waypoints[2].x"]);

    let d = scene_dir();
    let p = d.path();
    let text = std::fs::read_to_string(p.join("scene.json")).unwrap().replacen("\"fx\": ", "\"fx\": 1e999, \"_was\": ", 1);
    std::fs::write(p.join("scene.json"), text).unwrap();
    expect_err(p, &["scene.json"]);

    let d = scene_dir();
    let p = d.path();
    std::fs::remove_file(p.join("scene.json")).unwrap();
    expect_err(p, &["scene.json"]);
}
